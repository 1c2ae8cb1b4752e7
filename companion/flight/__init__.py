"""The flight core: one control tick, pure, shared by the daemon and every evaluation loop."""
