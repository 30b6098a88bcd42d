"""A Foxglove layout for a flight (``foxglove-sdk``'s layout types): a 3-D view in the
``map`` frame following ``base_link`` — the map, the scan, the estimate, the truth and the
particles — beside plots of the height, the yaw and the controllers' errors.
Foxglove imports it with *Layouts → Import from file*.
"""

from __future__ import annotations

import os
from pathlib import Path

import foxglove.layouts as fl

from quadd.export.frames import BASE, MAP

#: (title, [(message path, label)]) of each plot.
PLOTS = (
    ("height [m]", [("/state/height.z_m", "estimate"), ("/sim/truth.z_m", "truth"),
                    ("/control/status.height_target_m", "target")]),
    ("yaw [°]", [("/imu/sample.yaw_rad.@degrees", "IMU"),
                 ("/state/odometry.yaw_rad.@degrees", "odometry"),
                 ("/state/pose.yaw_rad.@degrees", "MCL"),
                 ("/sim/truth.yaw_rad.@degrees", "truth")]),
    ("control", [("/control/status.height_error_m", "height error [m]"),
                 ("/control/status.yaw_error_rad", "yaw error [rad]"),
                 ("/control/status.program_fraction", "program fraction")]),
)


def layout() -> fl.Layout:
    """The layout (3-D view left, three plots stacked right)."""
    three_d = fl.ThreeDeePanel(title="flight", config=fl.ThreeDeeConfig(
        fixed_frame=MAP, follow_tf=BASE, follow_mode="follow-position",
        topics={"/map": fl.BaseRendererGridTopicSettings(visible=True),
                "/scan": fl.BaseRendererLaserScanTopicSettings(visible=True),
                "/pose": fl.BaseRendererPoseTopicSettings(visible=True),
                "/truth": fl.BaseRendererPoseTopicSettings(visible=True),
                "/particles": fl.BaseRendererPosesTopicSettings(visible=True)}))
    plots = [fl.SplitItem(proportion=1.0, content=fl.PlotPanel(title=title, config=fl.PlotConfig(
        paths=[fl.PlotSeries(value=v, label=label, enabled=True) for v, label in series],
        show_legend=True))) for title, series in PLOTS]
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=1.2, content=three_d),
        fl.SplitItem(proportion=1.0, content=fl.SplitContainer(direction="column",
                                                               items=plots))]))


def layout_path(mcap_path: str | os.PathLike[str]) -> Path:
    """``F.mcap`` → ``F.layout.json`` beside it."""
    p = Path(mcap_path)
    return p.with_name(p.stem + ".layout.json")


def write_layout(path: str | os.PathLike[str]) -> None:
    Path(path).write_text(layout().to_json() + "\n", encoding="utf-8")
