"""In-process flight of real simulated vehicles (JSBSim fleet + PX4-like commander) on an explicit clock."""

from __future__ import annotations

import math

import numpy as np

from companion.frames import GeoOrigin
from sim_bridge.sim.fleet import Fleet, Wind
from sim_bridge.sim.simulator import TICK_S
from sim_bridge.sim.vehicle import Result, Vehicle

GEO = GeoOrigin(47.397742, 8.545594, 488.0)
TAKEOFF_MAX_S = 16.0  # PX4 SIH settles at 5 m within 9-16 s of MAV_CMD_NAV_TAKEOFF (../shared/px4-sih/README.md)


class Rig:
    """Vehicles flown as the simulator flies them, as fast as the machine allows."""

    def __init__(self, homes: list[tuple[float, float]] | None = None, wind: Wind | None = None) -> None:
        self.vehicles = [Vehicle(h, on_event=self._record) for h in (homes or [(0.0, 0.0)])]
        self.v = self.vehicles[0]
        self.fleet = Fleet(self.vehicles, GEO, wind or Wind())
        self.t = 0.0
        self.events: list[str] = []

    def _record(self, text: str) -> None:
        self.events.append(text)

    def run(self, seconds: float, setpoint=None, yaw: float | None = None, each=None) -> float:
        """Advance; stream an ENU velocity setpoint to vehicle 0 at 20 Hz when given; `each(t)` after every tick."""
        end = self.t + seconds
        k = 0
        while self.t < end - 1e-9:
            if setpoint is not None and k % 2 == 0:
                self.v.velocity_setpoint(self.t, np.array(setpoint, dtype=float), yaw=yaw)
            k += 1
            self.t += TICK_S
            self.fleet.run_until(self.t)
            if each is not None:
                each(self.t)
        return self.t

    def airborne(self, z: float = 3.0) -> None:
        """Arm, take off to z and settle in Hold (PX4's spool-up and takeoff ramp first: as PX4 SIH, at most
        TAKEOFF_MAX_S)."""
        assert self.v.arm(self.t) == Result.ACCEPTED
        assert self.v.takeoff(self.t, z) == Result.ACCEPTED
        end = self.t + TAKEOFF_MAX_S
        while not (self.v.mode == "hold" and abs(self.v.pos[2] - z) < 0.15 and abs(self.v.vel[2]) < 0.1):
            assert self.t < end, (self.v.mode, self.v.pos)
            self.run(TICK_S)

    def offboard(self) -> None:
        """Stream zero velocity long enough for PX4's admission, then switch to Offboard."""
        self.run(1.2, (0.0, 0.0, 0.0))
        assert self.v.set_mode("offboard", self.t) == Result.ACCEPTED


def heading_error(a: float, b: float) -> float:
    return abs((a - b + math.pi) % (2 * math.pi) - math.pi)
