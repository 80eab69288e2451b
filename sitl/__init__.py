"""The simulated aircraft: JSBSim flight dynamics behind a pymavlink autopilot (`ecops-sitl run`).
It imports `ecops` and `shared` only; the rig that flies whole scenarios is `testbed`."""
