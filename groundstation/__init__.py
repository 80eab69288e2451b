"""The operator's CLI: mission load, activate, pop-up targets, status, plan, report."""
