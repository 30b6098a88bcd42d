"""Bus messages: frozen dataclasses with ``stamp`` and ``seq`` (docs/design.md, rule 3).

Every message type lives in one module of this package, by area; :mod:`quadd.topics` declares
which topic carries which type. Field names carry units (``_m``, ``_rad``, ``_mps2`` …) and the
docstrings state frames and shapes.

Conventions
-----------
* ``stamp`` — host time [s] of the *measurement* on the injected clock, device latency
  corrected; ``seq`` — the publisher's own counter, +1 per message.
* Frames: *laser* (x forward, y left, z up, at the laser's optical centre); *IMU* (the MTi-G
  body frame, x forward, y left, z up — converted from the device's own frame by the driver);
  *level* (the laser frame rotated by roll and pitch so that z is along gravity, yaw kept);
  *odom* (the scan matcher's integration frame); *map* (the grid map's frame).
* Angles in radians, right-handed; yaw counter-clockwise from x.
"""

from quadd.msg.base import Message

__all__ = ["Message"]
