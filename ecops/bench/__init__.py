"""Benchmarks (`python -m ecops.bench NAME`); modules here may read the wall clock."""
