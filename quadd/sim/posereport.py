"""Report figures of position control against the map pose it steered on, from the flight log.

The log holds the bus's messages in the order they were published, so the control tick that
first *could* act on a pose is the first ``control.status`` after that pose in the log. Over
every tick (``control.status``) with the latest ``state.pose`` before it:

* a pose is **lost** when it is older than ``control.position.max_pose_age_s`` at the tick,
  its σ_xy exceeds ``lost_std_xy_m`` or its σ_yaw ``lost_std_yaw_rad``, or no converged pose
  came after the last lost one (an engagement must start from a converged pose);
* ``engaged_on_lost_ticks`` — ticks on which position control commanded on a lost pose
  (must be 0);
* ``unconfirmed_engaged_s`` — time position control held on a pose MCL did not claim as
  converged but that was not lost (a withdrawn claim: the program holds, a go-to pauses);
* per **loss** (the first lost pose after an engaged tick): ``release_ticks``, the ticks from
  the one that first saw the lost pose to the first one not engaged (1 = that very tick),
  and ``release_s``, from the last tick before the pose arrived to that release — at most one
  control period when released on the first tick. ``program_nick_roll`` is the program's
  largest |nick|, |roll| on the release tick: position control's part is gone, what remains
  is the push-back against the pilot (:mod:`quadd.control.pushback`).
"""

from __future__ import annotations

from typing import Any

from quadd.config.control import PositionControlConfig
from quadd.control.posegate import pose_sigmas


def _lost(pose: Any, now: float, cfg: PositionControlConfig) -> bool:
    if pose is None or not 0.0 <= now - pose.stamp <= cfg.max_pose_age_s:
        return True
    s_xy, s_yaw = pose_sigmas(pose)
    return not (s_xy <= cfg.lost_std_xy_m and s_yaw <= cfg.lost_std_yaw_rad)


def pose_loss_figures(messages: list[tuple[str, Any]], cfg: PositionControlConfig
                      ) -> dict[str, Any] | None:
    """The ``pose_loss`` section (None when position control never engaged)."""
    pose: Any = None
    was_lost = True
    prev: Any = None  # the previous tick
    engaged_lost = 0
    unconfirmed_s = 0.0
    losses: list[dict[str, Any]] = []
    open_loss: dict[str, Any] | None = None
    any_engaged = False
    for topic, m in messages:
        if topic == "state.pose":
            pose = m
            continue
        if topic != "control.status":
            continue
        lost = _lost(pose, m.stamp, cfg)
        if lost:
            was_lost = True
        elif pose is not None and pose.converged:
            was_lost = False
        lost = lost or was_lost
        any_engaged |= m.position_engaged
        if m.position_engaged and lost:
            engaged_lost += 1
        if m.position_engaged and not lost and pose is not None and not pose.converged:
            unconfirmed_s += m.period_s
        if lost and prev is not None and prev.position_engaged and open_loss is None:
            open_loss = {"pose_stamp_s": round(pose.stamp, 3) if pose is not None else None,
                         "before": prev.stamp, "ticks": 0}
        if open_loss is not None:
            open_loss["ticks"] += 1
            if not m.position_engaged:
                losses.append({
                    "at_s": round(m.stamp, 3), "pose_stamp_s": open_loss["pose_stamp_s"],
                    "release_ticks": open_loss["ticks"],
                    "release_s": round(m.stamp - open_loss["before"], 4),
                    "program_nick_roll": round(max(abs(m.program_nick),
                                                   abs(m.program_roll)), 4)})
                open_loss = None
        prev = m
    if not any_engaged:
        return None
    rel = [x["release_s"] for x in losses]
    return {"engaged_on_lost_ticks": engaged_lost,
            "unconfirmed_engaged_s": round(unconfirmed_s, 2),
            "losses": len(losses),
            "max_release_s": max(rel) if rel else None,
            "max_release_ticks": max((x["release_ticks"] for x in losses), default=None),
            "per_loss": losses,
            "lost_std_xy_m": cfg.lost_std_xy_m, "lost_std_yaw_rad": cfg.lost_std_yaw_rad,
            "max_pose_age_s": cfg.max_pose_age_s}
