"""The simulator: a 2.5-D world, the vehicle, and byte-level emulators of its three devices.

Fake-device mode runs exactly the driver code that flies (docs/design.md, rule 5): each device is an
emulator behind a real pseudo-terminal (or TCP for the Ethernet Hokuyo) speaking the real
protocol, fed by a pluggable data source (:mod:`quadd.sim.sources`).
"""
