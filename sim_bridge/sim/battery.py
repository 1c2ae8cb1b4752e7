"""A simple flight battery: charge drains with thrust, voltage sags as it empties.

Enough for BATTERY_STATUS and PX4's low-battery failsafe (BAT_LOW_THR, BAT_CRIT_THR,
COM_LOW_BAT_ACT) to be exercised: the default pack (3S, 2100 mAh, the size a 0.7 kg
quadrotor carries) hovers for about 20 minutes.
"""

from __future__ import annotations

from dataclasses import dataclass

IDLE_A = 0.4  # avionics, motors stopped
FULL_THRUST_A = 35.0  # all motors at full thrust; current grows with thrust^1.5 (momentum theory)
CELL_FULL_V, CELL_EMPTY_V = 4.2, 3.5
INTERNAL_OHM = 0.02


@dataclass
class Battery:
    capacity_mah: float = 2100.0
    cells: int = 3
    remaining: float = 1.0  # fraction of capacity
    current_a: float = IDLE_A

    def step(self, dt: float, thrust: float, armed: bool, drain_s: float = 0.0, min_pct: float = 0.0) -> None:
        """Drain for dt seconds at collective thrust (0..1 of the motors' maximum); with drain_s > 0
        instead as PX4 SITL does (SIM_BAT_DRAIN, SIM_BAT_MIN_PCT): linearly while armed, down to min_pct."""
        t = min(max(thrust, 0.0), 1.0) if armed else 0.0
        self.current_a = IDLE_A + FULL_THRUST_A * t**1.5
        if drain_s > 0.0:
            if armed:
                self.remaining = max(min(self.remaining, min_pct / 100.0), self.remaining - dt / drain_s)
            return
        self.remaining = max(0.0, self.remaining - self.current_a * dt / 3.6 / self.capacity_mah)

    @property
    def voltage_v(self) -> float:
        cell = CELL_EMPTY_V + (CELL_FULL_V - CELL_EMPTY_V) * self.remaining
        return self.cells * cell - INTERNAL_OHM * self.current_a
