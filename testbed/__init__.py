"""The test rig around the aircraft: `ecops-sitl fly` (SITLs, companions, relays, the
environment and the faults of a scenario on one machine), the demo, network namespaces and the
zenoh probe. It may import every package; only `tests/` and `bench/` import it."""
