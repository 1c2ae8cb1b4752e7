"""Operating a swarm from the ground: `swarm-ctl` and the session it uses."""
