"""Benchmarks: scripts that print figures (never timed unit tests). Run from the README."""
