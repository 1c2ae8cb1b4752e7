"""The swarm bus: how drones share state over Zenoh.

Two layers, kept apart so each can be tested and replaced alone:

- `wire`: the versioned binary layout of one drone's state (pure, no I/O;
  documented byte by byte in WIRE_FORMAT.md so other stacks can decode it).
- `zenoh_bus`: one Zenoh session per drone that publishes our state and keeps a
  thread-safe table of neighbours, dropping and counting anything it cannot trust.

Operator commands, queryables and TLS are later additions under the same
`swarm/<swarm_id>/` namespace; they add modules here rather than change these.
"""
