"""The MCL benchmark's Nav2 peer and the rival search's confident share."""

from __future__ import annotations

import importlib
import importlib.util
from dataclasses import replace

import numpy as np
import pytest

from quadd.benchmarks import mcl_peer
from quadd.config.estimation import MclConfig
from quadd.estimation.mcl.rivals import CONFIDENT_SHARE, SEARCH_TURNS


def _cfg(particles: int) -> MclConfig:
    return replace(MclConfig(), max_particles=particles, min_particles=particles,
                   max_beam_range_m=mcl_peer.URG_MAX_RANGE_M)


def test_missing_peer_says_how_to_build_it(monkeypatch):
    def no_amcl(name, *a, **k):
        raise ImportError(name)

    monkeypatch.setattr(importlib, "import_module", no_amcl)
    with pytest.raises(mcl_peer.PeerMissing, match=r"setup_nav2_peer\.sh"):
        mcl_peer.load_nav2()


def test_tracking_filter_is_confident_and_searches_less(monkeypatch):
    """On the tracking flight the filter converges on the true circle; once confident, the
    rival pool is drawn at 1/CONFIDENT_SHARE of its size, one slice per update."""
    cfg = _cfg(800)
    sc = mcl_peer.TrackingQuadd(cfg, 800)
    for _ in range(20):
        sc.step()
    assert sc.filter.confident
    drawn = []
    field = sc.filter.field
    real = field.sample_free_cells

    def counted(n, rng):
        drawn.append(n)
        return real(n, rng)

    monkeypatch.setattr(type(field), "sample_free_cells", lambda self, n, rng: counted(n, rng))
    for _ in range(SEARCH_TURNS):
        sc.step()
    pool = -(-cfg.recovery_pool // cfg.rival_pool_every)
    assert drawn == [-(-pool // CONFIDENT_SHARE)] * SEARCH_TURNS
    assert sc.error_m() < 0.1


@pytest.mark.skipif(importlib.util.find_spec("amcl") is None,
                    reason="the Nav2 peer is not installed (bash bench/setup_nav2_peer.sh)")
def test_nav2_peer_tracks_the_same_flight():
    res = mcl_peer.run_peer(500, 60, 1, np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.5]]),
                            repeat=5)
    tracking = res["tracking"]
    assert isinstance(tracking, dict)
    assert tracking["quadd_converged"] and tracking["quadd_error_m"] < 0.1
    assert tracking["nav2_error_m"] < 0.2
