"""Companion flight software for drone swarms (the `swarm-companion` daemon and its pure core)."""
