"""On-board estimation: projection (eq. 1–2), altitude filter, scan matching (eq. 3), replay.

Pure classes (no I/O, no clock reads) built by factories from the ``[estimation.*]`` sections;
:mod:`quadd.estimation.worker` is the thin asyncio shell that runs them on the bus.
"""
