"""The rival search's history keeps each scan's beam table in its ring: built there by the
filter (no copy) or copied in (a scan with another beam count); either way the search is the
one of tables built apart, bit for bit, also once the ring has wrapped round."""

from __future__ import annotations

import math

import numpy as np

from quadd.estimation.mcl.likelihood import load_likelihood_field
from quadd.estimation.mcl.motion import compose
from quadd.estimation.mcl.rivals import RIVAL_HISTORY, Rivals

BEAMS = 60


def test_tables_built_in_the_ring_give_the_search_of_tables_built_apart() -> None:
    field = load_likelihood_field(max_range_m=5.6)
    lent, apart = Rivals(field, 500, 0.5, BEAMS), Rivals(field, 500, 0.5, BEAMS)
    rng_lent, rng_apart = np.random.default_rng(7), np.random.default_rng(7)
    scans = np.random.default_rng(8)
    pose = np.array([*field.grid.cell_to_world(np.array([480.0, 300.0])), 0.3])
    delta = np.array([0.1, 0.0, math.radians(3.0)])
    for k in range(RIVAL_HISTORY + 6):  # past one wrap of the ring
        n = BEAMS if k % 9 != 4 else BEAMS - 15  # now and then a scan with fewer beams
        ang = np.linspace(-2.0, 2.0, n)
        r = scans.uniform(0.5, 5.0, n)
        pts = np.column_stack([r * np.cos(ang), r * np.sin(ang)])
        buf = lent.table_buffer(n)
        assert (buf is None) == (n != BEAMS)
        t_lent, t_apart = field.scan_table(pts, buf), field.scan_table(pts)
        assert np.array_equal(t_lent.offsets, t_apart.offsets)
        if buf is not None:
            assert np.shares_memory(t_lent.offsets, lent._ring)
        best = float(t_apart.log_likelihood(pose[None, :])[0])
        lent.track(t_lent, pose, None, None, best, rng_lent)
        apart.track(t_apart, pose, None, None, best, rng_apart)
        for a, b in ((lent.poses, apart.poses), (lent.ll, apart.ll), (lent.odds, apart.odds),
                     (lent.age, apart.age)):
            assert a.tobytes() == b.tobytes(), k
        pose = compose(pose, delta)
        lent.move(delta)
        apart.move(delta)
