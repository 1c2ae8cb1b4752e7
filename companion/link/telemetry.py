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
