"""When a converged filter estimate may be reported as converged: a claim needs a history.

The filter calls its estimate converged from one update's particles (the best cluster's
weight and the honest covariance, see :mod:`quadd.estimation.mcl.filter`). A filter that has
been lost can collapse onto a wrong place in one update — a scan of a symmetric hall explained
as well from the other end, turned by 180° — and the next scan disperses it again; between the
two, the collapsed cloud is a tight, confident, wrong pose. The odometry knows nothing of the
map, so it is an independent witness: over consecutive updates, the estimate of a right
claim moves as the odometry does (the filter corrects the odometry's small errors), while a
collapse onto another place moves it by metres or turns it in one update.

:class:`ClaimCheck` therefore reports a claim only after the filter's estimate has been
converged at ``confirm_updates`` consecutive updates, each step of the estimate between two
of them (not from an unconverged one: its mean is that of a spread cloud) agreeing with the
odometry's step within ``tol_xy_m`` and ``tol_yaw_rad`` (the filter's own bounds on a
converged estimate's σ: a larger correction means that one of the two poses was not where its
σ said). A failed update restarts the count.
"""

from __future__ import annotations

import math

import numpy as np

from quadd.estimation.mcl.motion import between, wrap


class ClaimCheck:
    """The history of the filter's claims, one :meth:`update` per filter update.

    Args:
        confirm_updates: consecutive converged, consistent updates before a claim is
            reported (1: every converged estimate is reported at once).
        tol_xy_m: largest disagreement [m] between the estimate's and the odometry's step
            from one update to the next.
        tol_yaw_rad: the same for the yaw [rad].
    """

    def __init__(self, confirm_updates: int, tol_xy_m: float, tol_yaw_rad: float) -> None:
        if confirm_updates < 1 or not tol_xy_m > 0 or not tol_yaw_rad > 0:
            raise ValueError("need confirm_updates ≥ 1, tol_xy_m > 0, tol_yaw_rad > 0")
        self.confirm_updates = confirm_updates
        self.tol_xy_m = tol_xy_m
        self.tol_yaw_rad = tol_yaw_rad
        self.streak = 0  # consecutive converged updates consistent with the odometry
        self._last: tuple[np.ndarray, np.ndarray] | None = None  # (estimate, odometry) poses

    def reset(self) -> None:
        """Forget the history (a global re-initialisation)."""
        self.streak = 0
        self._last = None

    def consistent(self, estimate: np.ndarray, odom: np.ndarray) -> bool:
        """Whether the step from the last update to this one agrees with the odometry's
        (True at the first update: nothing to compare)."""
        if self._last is None:
            return True
        e0, o0 = self._last
        d = between(between(o0, odom), between(e0, estimate))  # estimate's step in odometry's
        return bool(math.hypot(d[0], d[1]) <= self.tol_xy_m
                    and abs(float(wrap(d[2]))) <= self.tol_yaw_rad)

    def update(self, estimate: np.ndarray, converged: bool, odom: np.ndarray) -> bool:
        """Record one filter update: the estimate (3,) x, y [m], yaw [rad] in the map frame,
        the filter's converged flag and the odometry pose (3,) of the weighed scan. Returns
        whether the claim may be reported."""
        # the first converged update of a streak has no converged predecessor to agree with
        ok = converged and (self.streak == 0 or self.consistent(estimate, odom))
        self.streak = self.streak + 1 if ok else 0
        self._last = (np.array(estimate, dtype=np.float64), np.array(odom, dtype=np.float64))
        return self.streak >= self.confirm_updates
