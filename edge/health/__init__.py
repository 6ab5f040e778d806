"""Health of the running service: named checks, the dust index, temperature states."""
