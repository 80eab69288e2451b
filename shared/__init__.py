"""Edge code every program shares: one-line argparse errors and bounded input-file reading.
Standard library and `ecops` only, so the aircraft, the daemon and the ground station take
nothing of each other with it."""
