"""Bundled simulator: JSBSim flight dynamics behind a pymavlink autopilot, and `ecops-sitl fly`."""
