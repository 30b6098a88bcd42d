"""The off-board localization peer, ``quadd ground`` (the paper's laptop).

It receives the vehicle's telemetry over UDP, runs Monte Carlo localization against its map,
sends the pose back over the authenticated inbound link, and shows the user's view — map,
particles, best estimate, the true pose when simulated, height and yaw traces — as a web page
on localhost (the optional ``ground`` extra: aiohttp).
"""
