"""Simulated VGGT chunk predictions along real trajectories (tests, demo, benchmarks)."""
