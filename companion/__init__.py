"""The per-UAV daemon: agents and planner from `ecops`, MAVSDK and zenoh adapters at the edges."""
