"""The link: msgpack records over UDP telemetry, the authenticated inbound channel, the flight log.

See ``docs/telemetry.md`` for the wire format.
"""
