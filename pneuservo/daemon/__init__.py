"""The daemon (`pneuservo run`): a 1 kHz loop process and a service process; see docs/daemon.md."""
