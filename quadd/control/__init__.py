"""Control: altitude PID (eq. 6), yaw P (eq. 7), the ±20 % mixer and the 50 Hz loop.

Pure controllers and mixer (:mod:`.altitude`, :mod:`.yaw`, :mod:`.mixer`) and the thin async
component around them (:mod:`.loop`). Control never imports estimation or drivers: it meets
them on the bus.

The records a tick builds and hands on (inputs, timing, demands, controller outputs, the tick's
result) are slotted dataclasses that no code mutates, but not frozen ones: a frozen dataclass's
``__init__`` sets each field by a call to ``object.__setattr__``, and a tick builds a dozen of
them (the bus's messages stay frozen).
"""

from quadd.control.altitude import AltitudeOutput, AltitudePid
from quadd.control.loop import ControlLoop, TimingStats
from quadd.control.mixer import Demand, Mixer, MixResult
from quadd.control.yaw import YawOutput, YawP, wrap_angle

__all__ = ["AltitudeOutput", "AltitudePid", "ControlLoop", "Demand", "MixResult", "Mixer",
           "TimingStats", "YawOutput", "YawP", "wrap_angle"]
