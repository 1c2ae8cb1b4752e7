"""The `swarm-companion` daemon: configuration, flight lifecycle and the control tick."""
