"""Benchmarks run as commands (`swarm-companion bench NAME`): they print numbers, they are not tests."""
