"""Report figures of position control, from the flight log against the ground truth.

* **hold** — over the window from the ``hands_off`` event + :data:`HOLD_SETTLE_S` to the end of
  the flight: the horizontal distance from the true position (``sim.truth``) to the position
  target the daemon held at that instant (``control.status`` ``target_x_m``/``target_y_m``,
  the latest status at or before each truth sample), its RMS and maximum, and the fraction
  of the window's control ticks in which position control was engaged. The error therefore
  includes the localization's own error: it is where the vehicle really was.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

#: Time after the pilot lets go before the hold is judged [s]: the vehicle was flying by
#: sight a moment before and the captured target must first be reached.
HOLD_SETTLE_S = 3.0


def _r(v: float, nd: int = 4) -> float | None:
    return round(float(v), nd) if math.isfinite(v) else None


def hold_figures(truth: list[Any], statuses: list[Any], events: list[tuple[float, str]]
                 ) -> dict[str, Any] | None:
    """The ``hold`` section (None when the flight has no ``hands_off`` event)."""
    starts = [t for t, e in events if e == "hands_off"]
    if not starts or not statuses or not truth:
        return None
    t0 = starts[0] + HOLD_SETTLE_S
    st_t = np.array([s.stamp for s in statuses])
    tx = np.array([s.target_x_m for s in statuses])
    ty = np.array([s.target_y_m for s in statuses])
    eng = np.array([s.position_engaged for s in statuses])
    win = st_t >= t0
    out: dict[str, Any] = {"window_s": _r(st_t[-1] - t0, 2) if win.any() else None,
                           "engaged_fraction": _r(float(eng[win].mean()), 4)
                           if win.any() else None,
                           "rms_error_m": None, "max_error_m": None}
    tr = [m for m in truth if m.stamp >= t0]
    if not tr or not win.any():
        return out
    idx = np.searchsorted(st_t, [m.stamp for m in tr], side="right") - 1
    ok = idx >= 0
    err = np.array([math.hypot(m.x_m - tx[i], m.y_m - ty[i])
                    for m, i, good in zip(tr, idx, ok, strict=True) if good])
    err = err[np.isfinite(err)]
    if err.size:
        out["rms_error_m"] = _r(float(np.sqrt(np.mean(err ** 2))))
        out["max_error_m"] = _r(float(err.max()))
    return out
