"""What the core knows of its vehicle: one frozen snapshot per tick, in the shared ENU frame.

The autopilot link (companion.link) builds it from MAVLink, an evaluation from its plant;
nothing autopilot-specific crosses: no NED, no raw message, modes as `FlightMode` roles
that each dialect maps its own modes to. Times are the clock of whoever drives the tick
(the daemon's monotonic clock, an evaluation's simulated time), the same clock as the
tick's `now`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np


class FlightMode(StrEnum):
    """What the autopilot is doing, as a role; the dialect keeps the autopilot's own name beside it."""

    UNKNOWN = "unknown"  # no heartbeat yet, or a mode number the dialect does not know
    MANUAL = "manual"  # a pilot flies the attitude (PX4 manual, stabilized, acro; ArduPilot stabilize, acro, ...)
    ALTITUDE = "altitude"  # a pilot flies, the autopilot holds altitude (PX4 altctl, ArduPilot alt_hold)
    POSITION = "position"  # a pilot flies, the autopilot holds position (PX4 posctl, ArduPilot poshold)
    READY = "ready"  # armed on the ground, waiting (PX4 auto.ready)
    TAKEOFF = "takeoff"
    HOLD = "hold"  # hovering in place (PX4 auto.loiter, ArduPilot loiter, brake)
    MISSION = "mission"  # the autopilot's own mission (PX4 auto.mission, ArduPilot auto)
    RTL = "rtl"
    LAND = "land"
    OFFBOARD = "offboard"  # flying an external computer's setpoints (PX4 offboard, ArduPilot guided)
    OTHER = "other"  # a mode the autopilot defines that has no role here (ArduPilot circle, flip, ...)


@dataclass(frozen=True)
class ObstacleScan:
    """A range scan: `ranges[k]` metres along the ENU bearing `bearings[k]` (rad, counter-clockwise from east);
    only hits, no "nothing in range" entries. `at` is when it arrived."""

    bearings: np.ndarray  # (M,)
    ranges: np.ndarray  # (M,)
    at: float

    def points(self, position: np.ndarray) -> np.ndarray:
        """(M, 2) ENU points the scan hit, around `position`."""
        return position[:2] + self.ranges[:, None] * np.column_stack([np.cos(self.bearings), np.sin(self.bearings)])


@dataclass(frozen=True)
class VehicleState:
    """The vehicle as its autopilot last reported it; `position` None until it has one."""

    heartbeat_at: float = -math.inf  # when the autopilot was last heard (its heartbeat)
    mode: FlightMode = FlightMode.UNKNOWN
    mode_name: str = ""  # the autopilot's own name for its mode ("offboard", "guided", "loiter"), for people
    armed: bool = False
    airborne: bool = False  # the autopilot says it is in the air (MAV_LANDED_STATE_IN_AIR)
    position: np.ndarray | None = None  # (3,) ENU of the shared origin, m
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))  # (3,) ENU, m/s
    yaw: float = 0.0  # heading, rad counter-clockwise from east
    battery_pct: float | None = None  # remaining charge; None: unknown
    home_up: float | None = None  # height of the autopilot's home in the shared frame, m
    obstacle: ObstacleScan | None = None
    position_sigma: float | None = None  # horizontal 1-sigma of the autopilot's position estimate, m; None: unknown
    vehicle_time: float | None = None  # the autopilot's own clock at the last position (its time since boot), s

    @property
    def has_position(self) -> bool:
        return self.position is not None

    @property
    def heard(self) -> bool:
        return self.heartbeat_at > -math.inf
