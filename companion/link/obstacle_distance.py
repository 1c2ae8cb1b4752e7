"""OBSTACLE_DISTANCE (PX4 collision-prevention format) -> an `ObstacleScan` in the shared ENU frame.

distances[i] is the range in cm at bearing angle_offset + i*increment, clockwise, from
north (MAV_FRAME_LOCAL_NED / GLOBAL) or from the vehicle's nose (MAV_FRAME_BODY_FRD).
UINT16_MAX means "unknown", max_distance + 1 means "nothing in range": neither is a hit;
a scan whose increment or offset is not a finite angle has no hits at all.

The fields come by their MAVLink names, as pymavlink's `to_dict()` and MAVSDK's raw-message
JSON both give them (MAVSDK writes a NaN or infinite float as null).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from companion.flight.state import ObstacleScan
from companion.frames import heading_ned

MAV_FRAME_GLOBAL = 0
MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_BODY_FRD = 12
_UINT16_MAX = 65535


def _angle(value: Any) -> float:
    return math.nan if value is None else float(value)


def obstacle_scan(fields: Mapping[str, Any], yaw_enu: float, at: float) -> ObstacleScan:
    """The hits of one OBSTACLE_DISTANCE that arrived at `at` while the vehicle headed `yaw_enu`
    (a body-frame scan turns with the vehicle, so it is placed with the heading it was taken at)."""
    distances = np.asarray(fields["distances"], dtype=float)
    increment = _angle(fields.get("increment_f", 0.0)) or float(fields.get("increment", 0))  # 0: use the uint8
    offset = _angle(fields.get("angle_offset", 0.0))
    if not (increment > 0.0 and math.isfinite(increment) and math.isfinite(offset)):
        distances = distances[:0]  # no bearing to place a hit at
    valid = (
        (distances != _UINT16_MAX)
        & (distances >= float(fields["min_distance"]))
        & (distances <= float(fields["max_distance"]))
    )
    bearing = np.radians(offset + increment * np.flatnonzero(valid))  # clockwise from north, or from the nose
    if int(fields.get("frame", MAV_FRAME_GLOBAL)) == MAV_FRAME_BODY_FRD:
        bearing = bearing + heading_ned(yaw_enu)
    bearings, ranges = math.pi / 2.0 - bearing, distances[valid] / 100.0
    bearings.flags.writeable = ranges.flags.writeable = False  # one scan is shared by every snapshot until the next
    return ObstacleScan(bearings, ranges, at)
