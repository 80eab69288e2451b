"""Benchmarks (`python -m bench.planner NAME`); modules here may read the wall clock."""
