"""Pure formation controllers: Observation -> Decision. No sockets, clocks or files here."""
