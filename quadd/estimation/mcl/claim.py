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
σ said). A failed update restarts the count. The odometry witnesses a step only where it
knows it: a step whose odometry covariance (the matches' own, summed over the step) has a σ
above those bounds — a scan match along a featureless corridor knows nothing of the motion
along it — confirms nothing, and restarts the count too (the estimate then follows the
odometry's guess, and agreeing with it proves nothing).

A consistent history is not yet an unambiguous one. In a long corridor of repeating doors a
collapse onto a place tens of metres along it, or at the other end walking the other way,
moves exactly as the odometry does, update after update: the steps cannot tell. With an
:class:`~quadd.estimation.mcl.aliases.AliasSearch`, the check therefore remembers the last
``history`` updates (each weighed scan's beams and odometry pose) and, when a streak reaches
``confirm_updates`` without a standing claim, looks for a look-alike place that explains all
of them as well as the estimate (along the corridor's axis, or turned by 180°); while there
is one, the claim is withheld (the streak goes on, and the search runs again at the next
update: the vehicle's travel past a distinctive door or junction rules it out). A claim that
stands is not searched again until its streak breaks: the search guards the moment a claim
is made, when the estimate's history starts from an ambiguous cloud.
"""

from __future__ import annotations

import collections
import math

import numpy as np

from quadd.estimation.mcl.aliases import Alias, AliasSearch
from quadd.estimation.mcl.motion import between, compose, wrap


class ClaimCheck:
    """The history of the filter's claims, one :meth:`update` per filter update.

    Args:
        confirm_updates: consecutive converged, consistent updates before a claim is
            reported (1: every converged estimate is reported at once).
        tol_xy_m: largest disagreement [m] between the estimate's and the odometry's step
            from one update to the next.
        tol_yaw_rad: the same for the yaw [rad].
        aliases: the look-alike search of the map, or None (no search).
        history: updates remembered for it.

    Attributes:
        alias: the look-alike place found at the last search that withheld the claim, or
            None.
    """

    def __init__(self, confirm_updates: int, tol_xy_m: float, tol_yaw_rad: float,
                 aliases: AliasSearch | None = None, history: int = 20) -> None:
        if confirm_updates < 1 or not tol_xy_m > 0 or not tol_yaw_rad > 0 or history < 1:
            raise ValueError("need confirm_updates ≥ 1, tol_xy_m > 0, tol_yaw_rad > 0, "
                             "history ≥ 1")
        self.confirm_updates = confirm_updates
        self.tol_xy_m = tol_xy_m
        self.tol_yaw_rad = tol_yaw_rad
        self.aliases = aliases
        self.history = history
        self.streak = 0  # consecutive converged updates consistent with the odometry
        self.claimed = False  # the verdict of the last update
        self.alias: Alias | None = None
        self._last: tuple[np.ndarray, np.ndarray] | None = None  # (estimate, odometry) poses
        # (beams (N, 2) level frame, odometry pose (3,)) of the last updates, oldest first
        self._history: collections.deque[tuple[np.ndarray, np.ndarray]] = collections.deque(
            maxlen=history)
        self._carried: np.ndarray | None = None  # (3,) the last look-alike found, moved on

    def reset(self) -> None:
        """Forget the history (a global re-initialisation)."""
        self.streak = 0
        self.claimed = False
        self.alias = None
        self._last = None
        self._carried = None
        self._history.clear()

    def consistent(self, estimate: np.ndarray, odom: np.ndarray) -> bool:
        """Whether the step from the last update to this one agrees with the odometry's
        (True at the first update: nothing to compare)."""
        if self._last is None:
            return True
        e0, o0 = self._last
        d = between(between(o0, odom), between(e0, estimate))  # estimate's step in odometry's
        return bool(math.hypot(d[0], d[1]) <= self.tol_xy_m
                    and abs(float(wrap(d[2]))) <= self.tol_yaw_rad)

    def witnessed(self, odom_cov: np.ndarray | None) -> bool:
        """Whether the odometry's step of covariance ``odom_cov`` ((3, 3) [m², m·rad, rad²],
        or None: unknown, trusted) is known within ``tol_xy_m`` and ``tol_yaw_rad`` (its
        largest x-y σ and its yaw σ)."""
        if odom_cov is None:
            return True
        c = np.asarray(odom_cov, dtype=np.float64)
        return bool(np.linalg.eigvalsh(c[:2, :2])[-1] <= self.tol_xy_m ** 2
                    and c[2, 2] <= self.tol_yaw_rad ** 2)

    def lookalike(self, estimate: np.ndarray, odom: np.ndarray, beams: np.ndarray
                  ) -> Alias | None:
        """The look-alike place of ``estimate`` (3,) over the remembered updates and this one
        (its odometry pose ``odom`` (3,) and weighed ``beams`` (N, 2), level frame), the last
        one found carried along; None without an alias search or when there is none. Changes
        nothing: :meth:`update` records the update."""
        if self.aliases is None:
            return None
        o = np.asarray(odom, dtype=np.float64)
        history = [*self._history, (np.asarray(beams, dtype=np.float64).reshape(-1, 2), o)]
        carried = None
        if self._carried is not None and self._history:
            carried = compose(self._carried, between(self._history[-1][1], o))[None, :]
        return self.aliases.best(np.asarray(estimate, dtype=np.float64),
                                 history[-self.history:], carried)

    def update(self, estimate: np.ndarray, converged: bool, odom: np.ndarray,
               beams: np.ndarray | None = None, odom_cov: np.ndarray | None = None) -> bool:
        """Record one filter update: the estimate (3,) x, y [m], yaw [rad] in the map frame,
        the filter's converged flag, the odometry pose (3,) of the weighed scan, its
        beams (N, 2) [m] in the level frame (those the filter weighed; None: no alias
        search) and the odometry's covariance (3, 3) of the step since the last update
        (None: trusted). Returns whether the claim may be reported."""
        est = np.array(estimate, dtype=np.float64)
        o = np.array(odom, dtype=np.float64)
        # the first converged update of a streak has no converged predecessor to agree with
        ok = converged and (self.streak == 0 or (self.consistent(est, o)
                                                 and self.witnessed(odom_cov)))
        self.streak = self.streak + 1 if ok else 0
        self._last = (est, o)
        if beams is not None:
            if self._carried is not None and self._history:
                # the look-alike last found moves with the vehicle, as a hypothesis does
                self._carried = compose(self._carried, between(self._history[-1][1], o))
            self._history.append((np.asarray(beams, dtype=np.float64).reshape(-1, 2), o))
        if self.streak < self.confirm_updates:
            self.claimed = False
            self.alias = None
        elif not self.claimed:
            # a claim is about to be made: not while a look-alike place explains the
            # remembered scans as well (the one found last, carried by the odometry, is
            # judged again: a fresh search may miss what an earlier one found)
            if self.aliases is not None and beams is not None:
                carried = None if self._carried is None else self._carried[None, :]
                self.alias = self.aliases.best(est, list(self._history), carried)
                self._carried = None if self.alias is None else self.alias.pose
            self.claimed = self.alias is None
        return self.claimed
