"""Readers and writers of the ecosystem's dataset formats (CARMEN logs, TUM trajectories)."""
