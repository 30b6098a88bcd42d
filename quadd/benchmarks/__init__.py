"""Benchmarks run by hand (``quadd bench NAME``), never as timed tests.

Each module here has ``register(subparsers)``; the numbers are medians with a baseline measured
in the same run, because the machine is shared and noisy.
"""
