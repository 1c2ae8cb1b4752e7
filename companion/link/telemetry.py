"""What the autopilot last told us, and its conversion into the shared ENU frame.

The reader thread fills a `Telemetry`; the daemon takes a consistent copy each tick.
Position comes from GLOBAL_POSITION_INT (never LOCAL_POSITION_NED: every autopilot has
its own local origin), converted with the swarm's geodetic origin.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from companion.frames import GeoOrigin, ned_to_enu

_SAFETY_ARMED = 128  # MAV_MODE_FLAG_SAFETY_ARMED in HEARTBEAT.base_mode


@dataclass
class Telemetry:
    heartbeat_at: float = -math.inf  # monotonic time of the last autopilot heartbeat
    custom_mode: int = 0
    armed: bool = False
    landed_state: int = 0  # MAV_LANDED_STATE
    global_at: float = -math.inf
    lat_deg: float = math.nan
    lon_deg: float = math.nan
    alt_amsl_m: float = math.nan
    home_amsl_m: float = math.nan  # from GLOBAL_POSITION_INT: alt - relative_alt
    velocity_ned: np.ndarray = field(default_factory=lambda: np.zeros(3))
    local_ned: np.ndarray = field(
        default_factory=lambda: np.full(3, np.nan)
    )  # autopilot's own origin: diagnostics only
    yaw_ned: float = 0.0  # rad, clockwise from north
    battery_pct: float | None = None  # remaining charge, from BATTERY_STATUS / SYS_STATUS (None: unknown)
    obstacle_at: float = -math.inf
    obstacle: object | None = None  # the last OBSTACLE_DISTANCE message
    unsigned: int = 0  # signing on: messages dropped for carrying no signature
    bad_signature: int = 0  # signing on: messages dropped for a signature not made with our key (or replayed)
    malformed: int = 0  # bytes from the autopilot that did not parse
    rejected: int = 0  # messages that parsed but hold values no vehicle reports (NaN yaw, latitude past a pole)

    def apply(self, msg, now: float) -> None:
        """Take in one message from the autopilot (pymavlink's, already known to come from it) at monotonic `now`.

        A value the controller would see that no vehicle can report is dropped with its message and
        counted, so the last good value stays and nothing non-finite reaches the controller.
        """
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            self.heartbeat_at = now
            self.custom_mode = msg.custom_mode
            self.armed = bool(msg.base_mode & _SAFETY_ARMED)
        elif kind == "GLOBAL_POSITION_INT":
            lat, lon = msg.lat * 1e-7, msg.lon * 1e-7
            if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
                self.rejected += 1
                return
            self.global_at = now
            self.lat_deg, self.lon_deg, self.alt_amsl_m = lat, lon, msg.alt * 1e-3
            self.home_amsl_m = (msg.alt - msg.relative_alt) * 1e-3
            self.velocity_ned = np.array([msg.vx, msg.vy, msg.vz], dtype=float) * 0.01
        elif kind == "LOCAL_POSITION_NED":
            self.local_ned = np.array([msg.x, msg.y, msg.z], dtype=float)
        elif kind == "ATTITUDE":
            if not math.isfinite(msg.yaw):
                self.rejected += 1
                return
            self.yaw_ned = msg.yaw
        elif kind == "EXTENDED_SYS_STATE":
            self.landed_state = msg.landed_state
        elif kind in ("BATTERY_STATUS", "SYS_STATUS"):
            if 0 <= msg.battery_remaining <= 100:  # -1: the autopilot does not know
                self.battery_pct = float(msg.battery_remaining)
        elif kind == "OBSTACLE_DISTANCE":
            self.obstacle_at, self.obstacle = now, msg

    @property
    def has_position(self) -> bool:
        return math.isfinite(self.lat_deg) and math.isfinite(self.lon_deg)

    def position_enu(self, origin: GeoOrigin) -> np.ndarray:
        return origin.to_enu(self.lat_deg, self.lon_deg, self.alt_amsl_m)

    def velocity_enu(self) -> np.ndarray:
        return ned_to_enu(self.velocity_ned)

    @property
    def yaw_enu(self) -> float:
        """Heading as an ENU angle: counter-clockwise from east."""
        return math.pi / 2.0 - self.yaw_ned
