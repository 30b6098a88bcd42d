"""Figures like the paper's, from a flight log alone (the ``plots`` extra: matplotlib).

* ``fig3_localization.png`` — Fig. 3: the map, the particles, the best estimate and the true
  pose at the start, the middle and the end of the flight (three panels).
* ``fig4_yaw.png`` — Fig. 4 left: true (and estimated) yaw over time, the pilot's
  disturbances shaded.
* ``fig4_height.png`` — Fig. 4 right: true and estimated height over time with the target
  band (±:data:`quadd.sim.report.ALT_BAND_M`).
* ``nav_paths.png``, ``hold_error.png`` — planned and flown paths, the hold error
  (:mod:`quadd.sim.navplots`), when the flight has them.

Each figure function draws; :func:`_figure` and :func:`_time_plot` own the figure's size,
labels, legend and saving. matplotlib is imported lazily; without it :func:`write_plots`
raises :class:`PlotsUnavailable` naming the extra to install.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from quadd import config as cfg
from quadd.sim.report import ALT_BAND_M, load_messages

#: Margin around the flown path in the Fig. 3 panels [m].
VIEW_MARGIN_M = 3.0
#: Resolution of every PNG [dots per inch]: ≈ 1000 px wide for a 9-inch time plot.
DPI = 110
#: Size of a time plot (Fig. 4) [in]: wide and low, time runs along x.
TIME_PLOT_SIZE_IN = (9, 3.6)
#: Size of the three Fig. 3 panels together [in].
MAP_PANELS_SIZE_IN = (15, 4.2)
#: When the Fig. 3 panels are drawn, as fractions of the flight: just after the start (the
#: first particle cloud is published a moment after take-off), the middle, the end.
SNAPSHOTS = ((0.02, "start"), (0.5, "middle"), (1.0, "end"))
#: Pose arrows in Fig. 3: length and shaft width [m].
ARROW_LEN_M, ARROW_WIDTH_M = 0.5, 0.06
#: Map cell values (ROS map convention) → grey level: occupied 100 black, free 0 white,
#: anything else (unknown) light grey.
OCCUPIED, FREE, UNKNOWN_GREY = 100, 0, 0.8


class PlotsUnavailable(RuntimeError):
    """matplotlib is not installed."""


def _mpl() -> Any:  # matplotlib.pyplot: untyped (no stubs installed)
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise PlotsUnavailable("plots need matplotlib: pip install 'quadd[plots]'") from None
    return plt


# -- figure boilerplate --------------------------------------------------------------------------
@contextmanager
def _figure(path: Path, ncols: int = 1, figsize: tuple[float, float] = TIME_PLOT_SIZE_IN,
            title: str = "") -> Iterator[Any]:
    """A figure of ``ncols`` axes in one row, saved to ``path`` and closed on exit.

    Yields the axes (one ``Axes`` for ``ncols == 1``, else an array). One axes: the layout is
    tightened before saving; several: a constrained layout under the suptitle ``title``.
    """
    plt = _mpl()
    if ncols == 1:
        fig, axes = plt.subplots(figsize=figsize)
    else:
        fig, axes = plt.subplots(1, ncols, figsize=figsize, layout="constrained")
    try:
        yield axes
        if ncols == 1:
            fig.tight_layout()
            fig.savefig(path, dpi=DPI)
        else:
            fig.suptitle(title)
            fig.savefig(path, dpi=DPI, bbox_inches="tight")
    finally:
        plt.close(fig)


@contextmanager
def _time_plot(path: Path, ylabel: str, title: str) -> Iterator[Any]:
    """One axes with time [s] along x; labels and the legend (of what was drawn) on exit."""
    with _figure(path) as ax:
        yield ax
        ax.set_xlabel("time [s]")
        ax.set_ylabel(ylabel)
        ax.set_title(title)
        ax.legend(fontsize=8)


def _series(ax: Any, msgs: list[Any], value: Callable[[Any], float], **style: Any) -> None:
    """Plot ``value(m)`` against ``m.stamp`` for the messages ``msgs`` (nothing if empty)."""
    if msgs:
        ax.plot([m.stamp for m in msgs], [value(m) for m in msgs], **style)


def _pose_arrow(ax: Any, x_m: float, y_m: float, yaw_rad: float, color: str,
                label: str) -> None:
    """An arrow at (x, y) [m] pointing along ``yaw_rad`` (map frame)."""
    ax.arrow(x_m, y_m, ARROW_LEN_M * math.cos(yaw_rad), ARROW_LEN_M * math.sin(yaw_rad),
             width=ARROW_WIDTH_M, color=color, label=label)


# -- log helpers ---------------------------------------------------------------------------------
def _by_topic(messages: list[tuple[str, Any]]) -> dict[str, list[Any]]:
    by: dict[str, list[Any]] = {}
    for t, m in messages:
        by.setdefault(t, []).append(m)
    return by


def _nearest(msgs: list[Any], t: float) -> Any:
    if not msgs:
        return None
    stamps = np.array([m.stamp for m in msgs])
    return msgs[int(np.argmin(np.abs(stamps - t)))]


def _disturbances(truth: list[Any]) -> list[tuple[float, float]]:
    """(start, end) stamps [s] of each pilot yaw disturbance, from the truth events."""
    out, start = [], None
    for m in truth:
        if m.event == "yaw_disturbance":
            start = m.stamp
        elif m.event == "release" and start is not None:
            out.append((start, m.stamp))
            start = None
    return out


# -- the figures ---------------------------------------------------------------------------------
def fig3(by: dict[str, list[Any]], config: dict[str, Any], path: Path) -> Path:
    """Fig. 3: map, particles, true and estimated pose at the :data:`SNAPSHOTS`."""
    from quadd.gridmap import load_map

    truth = by.get("sim.truth", [])
    poses = by.get("state.pose", [])
    parts = by.get("mcl.particles", [])
    grid = load_map(config.get("sim", {}).get("map_yaml") or None)
    h, w = grid.shape
    ox, oy, _ = grid.origin
    r = grid.resolution_m
    extent = (ox, ox + w * r, oy, oy + h * r)
    img = np.where(grid.occupancy == OCCUPIED, 0.0,
                   np.where(grid.occupancy == FREE, 1.0, UNKNOWN_GREY))
    tx = np.array([m.x_m for m in truth])
    ty = np.array([m.y_m for m in truth])
    t0 = truth[0].stamp if truth else 0.0
    t1 = truth[-1].stamp if truth else 1.0
    with _figure(path, ncols=len(SNAPSHOTS), figsize=MAP_PANELS_SIZE_IN,
                 title="Global localization (cf. Fig. 3)") as axes:
        for ax, (frac, label) in zip(axes, SNAPSHOTS, strict=True):
            t = t0 + frac * (t1 - t0)
            ax.imshow(img, origin="lower", extent=extent, cmap="gray", vmin=0, vmax=1)
            if truth:
                ax.plot(tx, ty, color="tab:green", lw=0.8, alpha=0.6, label="true path")
            p = _nearest(parts, t)
            if p is not None and len(p.poses):
                ax.scatter(p.poses[:, 0], p.poses[:, 1], s=2, color="tab:red", alpha=0.5,
                           label=f"particles ({len(p.poses)} shown)")
            tr = _nearest(truth, t)
            if tr is not None:
                _pose_arrow(ax, tr.x_m, tr.y_m, tr.yaw_rad, "tab:green", "true pose")
            est = _nearest(poses, t)
            if est is not None:
                _pose_arrow(ax, est.x_m, est.y_m, est.yaw_rad, "tab:blue",
                            "best estimate" + (" (converged)" if est.converged else ""))
            if truth:
                ax.set_xlim(tx.min() - VIEW_MARGIN_M, tx.max() + VIEW_MARGIN_M)
                ax.set_ylim(ty.min() - VIEW_MARGIN_M, ty.max() + VIEW_MARGIN_M)
            ax.set_title(f"{label}: t = {t - t0:.1f} s")
            ax.set_xlabel("x [m]")
            ax.set_aspect("equal")
            ax.legend(loc="lower right", fontsize=7)
        axes[0].set_ylabel("y [m]")
    return path


def fig4_yaw(by: dict[str, list[Any]], config: dict[str, Any], path: Path) -> Path:
    """Fig. 4 left: true and scan-matcher yaw [deg], the target, the disturbances shaded."""
    truth = by.get("sim.truth", [])
    target = cfg.from_table(config).control.yaw.target_deg
    with _time_plot(path, "yaw [deg]", "Yaw hold with pilot disturbances (cf. Fig. 4 left)") as ax:
        for a, b in _disturbances(truth):
            ax.axvspan(a, b, color="tab:orange", alpha=0.25, lw=0)
        _series(ax, truth, lambda m: math.degrees(m.yaw_rad), color="tab:green", lw=1.2,
                label="true yaw")
        _series(ax, by.get("state.odometry", []), lambda m: math.degrees(m.yaw_rad),
                color="tab:blue", lw=0.8, ls="--", label="scan-matcher yaw")
        ax.axhline(target, color="k", lw=0.6)
        ax.plot([], [], color="tab:orange", alpha=0.4, lw=6, label="pilot disturbance")
    return path


def fig4_height(by: dict[str, list[Any]], config: dict[str, Any], path: Path) -> Path:
    """Fig. 4 right: true and estimated height [m], the target band, the surface below."""
    truth = by.get("sim.truth", [])
    target = cfg.from_table(config).control.altitude.target_m
    with _time_plot(path, "height [m]",
                    "Climb to and hold the target height (cf. Fig. 4 right)") as ax:
        if truth:
            ax.axhspan(target - ALT_BAND_M, target + ALT_BAND_M, color="tab:gray", alpha=0.25,
                       lw=0, label=f"target ± {ALT_BAND_M * 100:.0f} cm")
            _series(ax, truth, lambda m: m.z_m, color="tab:green", lw=1.2, label="true height")
            if any(m.surface_z_m for m in truth):
                _series(ax, truth, lambda m: m.surface_z_m, color="tab:brown", lw=0.8,
                        label="surface below")
        _series(ax, by.get("state.height", []), lambda m: m.z_m, color="tab:blue", lw=0.8,
                ls="--", label="estimated height")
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
    from quadd.sim.navplots import fig_hold_error, fig_nav_paths

    figs = [fig3(by, config, out / "fig3_localization.png"),
            fig4_yaw(by, config, out / "fig4_yaw.png"),
            fig4_height(by, config, out / "fig4_height.png"),
            fig_nav_paths(by, config, out / "nav_paths.png"),
            fig_hold_error(by, config, out / "hold_error.png")]
    return [f for f in figs if f is not None]
