"""Speed benchmarks: scripts run as `python -m bench.<name>` (Makefile targets), never timed tests."""
