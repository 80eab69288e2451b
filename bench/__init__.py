"""Benchmarks against the best (issue 9): `python -m bench`; see docs/benchmarks.md."""
