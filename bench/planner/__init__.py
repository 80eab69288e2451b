"""The planner and market benchmarks (`python -m bench.planner NAME`), and the mission and
instance generators the tests use too; modules here may read the wall clock."""
