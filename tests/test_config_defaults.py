"""One declaration per parameter: the algorithm classes' defaults are their configuration's, and
etc/quadd.toml writes out every key with the value the daemon builds without it."""

from __future__ import annotations

import dataclasses
import inspect
import tomllib
from pathlib import Path
from typing import Any

import pytest

from quadd import config as cfg
from quadd.config.control import (
    AltitudeControlConfig,
    MixerConfig,
    PositionControlConfig,
    YawControlConfig,
)
from quadd.config.devices import FcConfig
from quadd.config.estimation import (
    AltitudeConfig,
    MclConfig,
    ProjectionConfig,
    ScanMatchConfig,
    VelocityConfig,
)
from quadd.config.navigation import NavigationConfig
from quadd.config.sim import SensorSimConfig, SimConfig
from quadd.control.altitude import AltitudePid
from quadd.control.mixer import Mixer
from quadd.control.position import PositionController
from quadd.control.yaw import YawFusion, YawP
from quadd.estimation.altitude import AltitudeFilter
from quadd.estimation.mcl.motion import MotionNoise
from quadd.estimation.mcl.params import FilterParams
from quadd.estimation.projection import Projector
from quadd.estimation.velocity import VelocityFilter
from quadd.estimation.worker import EstimationCore
from quadd.navigation.follower import PathFollower
from quadd.navigation.planner import GridPlanner
from quadd.sim.emulators.hokuyo import HokuyoEmulator
from quadd.sim.emulators.mikrokopter import MikroKopterEmulator
from quadd.sim.sensors import LaserModel
from quadd.sim.world import World

REPO = Path(__file__).resolve().parents[1]

#: (class, its config sections, {parameter: config field} where the names differ). Every
#: parameter with a default that names a field of a section (directly or through the map) must
#: default to that field's default.
CLASSES: list[tuple[type, tuple[type, ...], dict[str, str]]] = [
    (AltitudePid, (AltitudeControlConfig,), {}),
    (YawP, (YawControlConfig,), {}),
    (YawFusion, (YawControlConfig,), {"tau_s": "fusion_tau_s"}),
    (Mixer, (MixerConfig, FcConfig), {}),
    (AltitudeFilter, (AltitudeConfig,), {}),
    (Projector, (ProjectionConfig,), {}),
    (EstimationCore, (ScanMatchConfig,), {}),
    (FilterParams, (MclConfig,), {}),
    (MotionNoise, (MclConfig,), {}),
    (VelocityFilter, (VelocityConfig,), {}),
    (PositionController, (PositionControlConfig,), {}),
    (GridPlanner, (NavigationConfig,), {}),
    (PathFollower, (NavigationConfig,), {}),
    (World, (SensorSimConfig,), {}),
    (LaserModel, (SensorSimConfig,), {}),
    (HokuyoEmulator, (SimConfig,), {"model": "laser_model"}),
    (MikroKopterEmulator, (FcConfig,), {"layout": "extern_layout"}),
]


def _field_defaults(section: type) -> dict[str, Any]:
    out = {}
    for f in dataclasses.fields(section):
        if f.default is not dataclasses.MISSING:
            out[f.name] = f.default
        elif f.default_factory is not dataclasses.MISSING:
            out[f.name] = f.default_factory()
    return out


def _compared(cls: type, sections: tuple[type, ...], names: dict[str, str]
              ) -> list[tuple[str, Any, Any]]:
    """(parameter, the class's default, the config's default) of every shared parameter."""
    defaults: dict[str, Any] = {}
    for section in sections:
        defaults.update(_field_defaults(section))
    out = []
    for p in inspect.signature(cls.__init__).parameters.values():
        key = names.get(p.name, p.name)
        if p.default is not inspect.Parameter.empty and key in defaults:
            out.append((p.name, p.default, defaults[key]))
    return out


@pytest.mark.parametrize(("cls", "sections", "names"), CLASSES,
                         ids=[c.__name__ for c, _, _ in CLASSES])
def test_no_default_differs_from_the_config(cls, sections, names):
    for name, ours, theirs in _compared(cls, sections, names):
        assert ours == theirs, (f"{cls.__name__}({name}={ours!r}) but "
                                f"{'/'.join(s.__name__ for s in sections)} says {theirs!r}")


def test_the_comparison_sees_the_shared_parameters():
    # the table is not vacuous: the classes with defaults compare them
    assert {n for n, _, _ in _compared(Mixer, (MixerConfig, FcConfig), {})} >= {
        "max_fraction", "gas_mode", "engage_ramp_s", "stick_full_scale"}
    assert {n for n, _, _ in _compared(AltitudePid, (AltitudeControlConfig,), {})} >= {
        "hover_from_pilot", "target_rate_mps"}
    assert _compared(MikroKopterEmulator, (FcConfig,), {"layout": "extern_layout"})


def test_etc_quadd_toml_writes_out_every_default():
    """Every key of the configuration is in etc/quadd.toml, with the default the daemon builds
    when the key is absent (the file is the documentation of every key)."""
    with open(REPO / "etc" / "quadd.toml", "rb") as f:
        table = tomllib.load(f)
    assert table == cfg.as_table(cfg.Config())
