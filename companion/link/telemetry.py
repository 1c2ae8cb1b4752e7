"""What the autopilot last told us, kept as a `VehicleState`: the backends' one place for checking it.

Both backends feed a `Telemetry` from their receive threads (pymavlink messages through
`apply`, MAVSDK's callbacks through the setters `apply` uses) and hand out its `state`, a
frozen snapshot replaced on every update, so the snapshot is consistent without a copy.
Everything is converted as it arrives: position from GLOBAL_POSITION_INT (never
LOCAL_POSITION_NED: every autopilot has its own local origin) with the swarm's geodetic
origin, NED to ENU, the heartbeat's mode through the dialect, a body-frame obstacle scan
with the heading known when it came, the estimate's horizontal accuracy from ODOMETRY's
pose covariance (PX4 streams it at 30 Hz on the onboard link) or ESTIMATOR_STATUS (1 Hz).
The position's `time_boot_ms` is the vehicle's own clock (`vehicle_time`), which a daemon on
`flight.clock = "vehicle"` ticks by; MAVSDK's position carries no timestamp, so over that
backend it stays None (the daemon then ticks on the wall clock).

A value no vehicle reports (NaN yaw, a latitude past a pole, a charge above 100 %) is
dropped and counted in `rejected`, so the last good value stays and nothing non-finite
reaches the flight core.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from companion.flight.state import VehicleState
from companion.frames import GeoOrigin, heading_ned, ned_to_enu
from companion.link.dialect import Dialect
from companion.link.obstacle_distance import obstacle_scan
from companion.link.protocol import LinkCounters

_SAFETY_ARMED = 128  # MAV_MODE_FLAG_SAFETY_ARMED in HEARTBEAT.base_mode
_LANDED_IN_AIR = 2  # MAV_LANDED_STATE_IN_AIR
_BATTERY_UNKNOWN = -1  # battery_remaining of an autopilot that does not know its charge


class Telemetry:
    def __init__(self, origin: GeoOrigin, dialect: Dialect) -> None:
        self.origin, self.dialect = origin, dialect
        self.state = VehicleState()
        self.malformed = 0  # bytes from the autopilot that did not parse
        self.unsigned = 0  # signing on: messages dropped for carrying no signature
        self.bad_signature = 0  # signing on: messages dropped for a signature not made with our key (or replayed)
        self.rejected = 0  # messages that parsed but hold values no vehicle reports

    def _set(self, **changes: Any) -> None:
        self.state = dataclasses.replace(self.state, **changes)

    def counters(self) -> LinkCounters:
        return LinkCounters(self.malformed, self.unsigned, self.bad_signature, self.rejected)

    # --- one setter per thing an autopilot reports ------------------------------------
    def heartbeat(self, base_mode: int, custom_mode: int, now: float) -> None:
        mode, name = self.dialect.decode_mode(custom_mode)
        self._set(heartbeat_at=now, mode=mode, mode_name=name, armed=bool(base_mode & _SAFETY_ARMED))

    def position(
        self, lat_deg: float, lon_deg: float, alt_amsl_m: float, home_amsl_m: float, vehicle_time: float | None = None
    ) -> bool:
        """Whether the fix was taken (False: rejected); `vehicle_time`: the autopilot's clock at the fix, s."""
        if not (-90.0 <= lat_deg <= 90.0 and -180.0 <= lon_deg <= 180.0):
            self.rejected += 1
            return False
        self._set(
            position=self.origin.to_enu(lat_deg, lon_deg, alt_amsl_m),
            home_up=home_amsl_m - self.origin.alt_m,
            vehicle_time=vehicle_time,
        )
        return True

    def velocity(self, velocity_ned: np.ndarray) -> None:
        self._set(velocity=ned_to_enu(velocity_ned))

    def heading(self, yaw_ned: float) -> None:
        """`yaw_ned` in rad clockwise from north."""
        if not math.isfinite(yaw_ned):
            self.rejected += 1
            return
        self._set(yaw=heading_ned(yaw_ned))  # the reflection between the two conventions is its own inverse

    def landed_state(self, landed_state: int) -> None:
        self._set(airborne=landed_state == _LANDED_IN_AIR)

    def battery(self, remaining_pct: float) -> None:
        """-1 or NaN: the autopilot does not know (the last value stays unknown or as it was)."""
        if remaining_pct == _BATTERY_UNKNOWN or math.isnan(remaining_pct):
            return
        if not 0.0 <= remaining_pct <= 100.0:
            self.rejected += 1
            return
        self._set(battery_pct=float(remaining_pct))

    def position_accuracy(self, var_north: float, var_east: float) -> None:
        """The estimator's horizontal position variances (m^2); `position_sigma` becomes the 1-sigma along any
        one horizontal direction (what a wall's distance is off by), sqrt of their mean."""
        if not (math.isfinite(var_north) and math.isfinite(var_east) and var_north >= 0.0 and var_east >= 0.0):
            self.rejected += 1
            return
        self._set(position_sigma=math.sqrt(0.5 * (var_north + var_east)))

    def horizontal_accuracy(self, eph_m: float) -> None:
        """PX4's eph (ESTIMATOR_STATUS.pos_horiz_accuracy): sqrt(var_north + var_east), m."""
        half = 0.5 * eph_m * eph_m if eph_m >= 0.0 else math.nan
        self.position_accuracy(half, half)

    def obstacle_distance(self, fields: Mapping[str, Any], now: float) -> None:
        self._set(obstacle=obstacle_scan(fields, self.state.yaw, now))

    # --- pymavlink's messages ------------------------------------------------------------
    def apply(self, msg: Any, now: float) -> None:
        """Take in one pymavlink message (already known to come from the autopilot) at monotonic `now`."""
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            self.heartbeat(msg.base_mode, msg.custom_mode, now)
        elif kind == "GLOBAL_POSITION_INT":
            home = (msg.alt - msg.relative_alt) * 1e-3
            if self.position(msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3, home, msg.time_boot_ms * 1e-3):
                self.velocity(np.array([msg.vx, msg.vy, msg.vz], dtype=float) * 0.01)
        elif kind == "ATTITUDE":
            self.heading(msg.yaw)
        elif kind == "EXTENDED_SYS_STATE":
            self.landed_state(msg.landed_state)
        elif kind in ("BATTERY_STATUS", "SYS_STATUS"):
            self.battery(msg.battery_remaining)
        elif kind == "ODOMETRY":
            self.position_accuracy(msg.pose_covariance[0], msg.pose_covariance[6])  # row-major upper triangle: x, y
        elif kind == "ESTIMATOR_STATUS":
            self.horizontal_accuracy(msg.pos_horiz_accuracy)
        elif kind == "OBSTACLE_DISTANCE":
            self.obstacle_distance(msg.to_dict(), now)
