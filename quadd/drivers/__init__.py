"""Device drivers: pure codecs over bytes plus a thin async loop (docs/design.md, rule 4).

Each driver takes a pyserial URL (a device path, a pty path, ``socket://host:port``), so the
vehicle, the simulator's emulators and the tests run the same code.
"""
