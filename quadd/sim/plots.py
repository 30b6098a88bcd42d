"""Figures like the paper's, from a flight log alone (the ``plots`` extra: matplotlib).

* ``fig3_localization.png`` — Fig. 3: the map, the particles, the best estimate and the true
  pose at the start, the middle and the end of the flight (three panels).
* ``fig4_yaw.png`` — Fig. 4 left: true (and estimated) yaw over time, the pilot's
  disturbances shaded.
* ``fig4_height.png`` — Fig. 4 right: true and estimated height over time with the target
  band (±:data:`quadd.sim.report.ALT_BAND_M`).

matplotlib is imported lazily; without it :func:`write_plots` raises :class:`PlotsUnavailable`
naming the extra to install.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from quadd.sim.report import ALT_BAND_M, load_messages

#: Margin around the flown path in the Fig. 3 panels [m].
VIEW_MARGIN_M = 3.0


class PlotsUnavailable(RuntimeError):
    """matplotlib is not installed."""


def _mpl():
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise PlotsUnavailable("plots need matplotlib: pip install 'quadd[plots]'") from None
    return plt


def _by_topic(messages: list[tuple[str, Any]]) -> dict[str, list]:
    by: dict[str, list] = {}
    for t, m in messages:
        by.setdefault(t, []).append(m)
    return by


def _nearest(msgs: list, t: float):
    if not msgs:
        return None
    stamps = np.array([m.stamp for m in msgs])
    return msgs[int(np.argmin(np.abs(stamps - t)))]


def _disturbances(truth: list) -> list[tuple[float, float]]:
    out, start = [], None
    for m in truth:
        if m.event == "yaw_disturbance":
            start = m.stamp
        elif m.event == "release" and start is not None:
            out.append((start, m.stamp))
            start = None
    return out


def fig3(by: dict[str, list], config: dict[str, Any], path: Path) -> Path:
    from quadd.gridmap import load_map

    plt = _mpl()
    truth = by.get("sim.truth", [])
    poses = by.get("state.pose", [])
    parts = by.get("mcl.particles", [])
    grid = load_map(config.get("sim", {}).get("map_yaml") or None)
    h, w = grid.shape
    ox, oy, _ = grid.origin
    r = grid.resolution_m
    extent = (ox, ox + w * r, oy, oy + h * r)
    tx = np.array([m.x_m for m in truth])
    ty = np.array([m.y_m for m in truth])
    t0 = truth[0].stamp if truth else 0.0
    t1 = truth[-1].stamp if truth else 1.0
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2), layout="constrained")
    for ax, frac, label in zip(axes, (0.02, 0.5, 1.0), ("start", "middle", "end"), strict=True):
        t = t0 + frac * (t1 - t0)
        img = np.where(grid.occupancy == 100, 0.0, np.where(grid.occupancy == 0, 1.0, 0.8))
        ax.imshow(img, origin="lower", extent=extent, cmap="gray", vmin=0, vmax=1)
        if truth:
            ax.plot(tx, ty, color="tab:green", lw=0.8, alpha=0.6, label="true path")
        p = _nearest(parts, t)
        if p is not None and len(p.poses):
            ax.scatter(p.poses[:, 0], p.poses[:, 1], s=2, color="tab:red", alpha=0.5,
                       label=f"particles ({len(p.poses)} shown)")
        tr = _nearest(truth, t)
        if tr is not None:
            ax.arrow(tr.x_m, tr.y_m, 0.5 * math.cos(tr.yaw_rad), 0.5 * math.sin(tr.yaw_rad),
                     width=0.06, color="tab:green", label="true pose")
        est = _nearest(poses, t)
        if est is not None:
            ax.arrow(est.x_m, est.y_m, 0.5 * math.cos(est.yaw_rad), 0.5 * math.sin(est.yaw_rad),
                     width=0.06, color="tab:blue",
                     label="best estimate" + (" (converged)" if est.converged else ""))
        if truth:
            ax.set_xlim(tx.min() - VIEW_MARGIN_M, tx.max() + VIEW_MARGIN_M)
            ax.set_ylim(ty.min() - VIEW_MARGIN_M, ty.max() + VIEW_MARGIN_M)
        ax.set_title(f"{label}: t = {t - t0:.1f} s")
        ax.set_xlabel("x [m]")
        ax.set_aspect("equal")
        ax.legend(loc="lower right", fontsize=7)
    axes[0].set_ylabel("y [m]")
    fig.suptitle("Global localization (cf. Fig. 3)")
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def fig4_yaw(by: dict[str, list], config: dict[str, Any], path: Path) -> Path:
    plt = _mpl()
    truth = by.get("sim.truth", [])
    odom = by.get("state.odometry", [])
    target = float(config.get("control", {}).get("yaw", {}).get("target_deg", 0.0))
    fig, ax = plt.subplots(figsize=(9, 3.6))
    for a, b in _disturbances(truth):
        ax.axvspan(a, b, color="tab:orange", alpha=0.25, lw=0)
    if truth:
        ax.plot([m.stamp for m in truth], [math.degrees(m.yaw_rad) for m in truth],
                color="tab:green", lw=1.2, label="true yaw")
    if odom:
        ax.plot([m.stamp for m in odom], [math.degrees(m.yaw_rad) for m in odom],
                color="tab:blue", lw=0.8, ls="--", label="scan-matcher yaw")
    ax.axhline(target, color="k", lw=0.6)
    ax.plot([], [], color="tab:orange", alpha=0.4, lw=6, label="pilot disturbance")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("yaw [deg]")
    ax.set_title("Yaw hold with pilot disturbances (cf. Fig. 4 left)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def fig4_height(by: dict[str, list], config: dict[str, Any], path: Path) -> Path:
    plt = _mpl()
    truth = by.get("sim.truth", [])
    height = by.get("state.height", [])
    target = float(config.get("control", {}).get("altitude", {}).get("target_m", 0.6))
    fig, ax = plt.subplots(figsize=(9, 3.6))
    if truth:
        t = [m.stamp for m in truth]
        ax.axhspan(target - ALT_BAND_M, target + ALT_BAND_M, color="tab:gray", alpha=0.25,
                   lw=0, label=f"target ± {ALT_BAND_M * 100:.0f} cm")
        ax.plot(t, [m.z_m for m in truth], color="tab:green", lw=1.2, label="true height")
        if any(m.surface_z_m for m in truth):
            ax.plot(t, [m.surface_z_m for m in truth], color="tab:brown", lw=0.8,
                    label="surface below")
    if height:
        ax.plot([m.stamp for m in height], [m.z_m for m in height], color="tab:blue", lw=0.8,
                ls="--", label="estimated height")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("height [m]")
    ax.set_title("Climb to and hold the target height (cf. Fig. 4 right)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_plots(log_path: str | Path, out_dir: str | Path) -> list[Path]:
    """Fig. 3 and Fig. 4 PNGs of the flight log at ``log_path``; returns their paths.

    Raises:
        PlotsUnavailable: matplotlib is not installed.
    """
    _mpl()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    messages, config = load_messages(log_path)
    by = _by_topic(messages)
    return [fig3(by, config, out / "fig3_localization.png"),
            fig4_yaw(by, config, out / "fig4_yaw.png"),
            fig4_height(by, config, out / "fig4_height.png")]
