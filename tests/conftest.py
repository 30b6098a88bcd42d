"""Shared test habits: lingering tasks fail the test; real data comes from $QUADD_DATA;
property tests draw the same examples on every run unless asked to explore."""

from __future__ import annotations

import asyncio
import os
from pathlib import Path

import pytest
from hypothesis import settings

REPO = Path(__file__).resolve().parent.parent
DATA = Path(os.environ.get("QUADD_DATA", REPO.parent / "shared" / "data"))

# "repeatable" (the default, and CI's): each property test's examples are seeded from the test
# itself, so a run fails or passes the same way on every machine with the same Hypothesis;
# HYPOTHESIS_PROFILE=explore draws fresh examples each run (and keeps the failures found in
# .hypothesis/), to look for new counterexamples by hand.
settings.register_profile("repeatable", derandomize=True)
settings.register_profile("explore", derandomize=False)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "repeatable"))


def data_file(relpath: str) -> Path:
    """A file of the real datasets, or skip the test saying where it was looked for."""
    p = DATA / relpath
    if not p.exists():
        pytest.skip(f"real dataset {relpath} not found under $QUADD_DATA={DATA}")
    return p


@pytest.fixture(autouse=True)
async def _no_lingering_tasks():
    """Fail a test that leaves asyncio tasks behind (aioesphomeapi's habit)."""
    before = set(asyncio.all_tasks())
    yield
    # give cancelled tasks one tick to finish their cleanup
    for _ in range(3):
        left = {t for t in asyncio.all_tasks() - before if not t.done()}
        left.discard(asyncio.current_task())
        if not left:
            return
        await asyncio.sleep(0)
    names = sorted(t.get_name() + ":" + repr(t.get_coro()) for t in left)
    for t in left:
        t.cancel()
    pytest.fail(f"test left {len(left)} task(s) running: {names}")
