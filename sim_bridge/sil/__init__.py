"""Software-in-the-loop: the simulator and one companion process per drone, launched and scored."""
