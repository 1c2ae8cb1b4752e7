"""OBSTACLE_DISTANCE (PX4 collision-prevention format) -> obstacle points in the shared ENU frame.

distances[i] is the range in cm at bearing angle_offset + i*increment, clockwise, from
north (MAV_FRAME_LOCAL_NED / GLOBAL) or from the vehicle's nose (MAV_FRAME_BODY_FRD).
UINT16_MAX means "unknown", max_distance + 1 means "nothing in range": both give no point;
nor does a scan whose increment or offset is not a finite angle.
"""

from __future__ import annotations

import math

import numpy as np

MAV_FRAME_GLOBAL = 0
MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_BODY_FRD = 12
_UINT16_MAX = 65535


def obstacle_points(msg: object, position_enu: np.ndarray, yaw_enu: float) -> np.ndarray:
    """(M, 2) ENU points the sensor hit, placed around the drone's current position."""
    distances = np.asarray(msg.distances, dtype=float)
    increment = float(getattr(msg, "increment_f", 0.0) or getattr(msg, "increment", 0))
    offset = float(getattr(msg, "angle_offset", 0.0))
    if not (increment > 0.0 and math.isfinite(increment) and math.isfinite(offset)) or len(distances) == 0:
        return np.zeros((0, 2))  # NaN or infinite angles: no bearing to place a point at
    min_cm, max_cm = float(msg.min_distance), float(msg.max_distance)  # type: ignore[attr-defined]
    valid = (distances != _UINT16_MAX) & (distances >= min_cm) & (distances <= max_cm)
    bearing = np.radians(offset + increment * np.arange(len(distances)))
    frame = int(getattr(msg, "frame", MAV_FRAME_GLOBAL))
    if frame == MAV_FRAME_BODY_FRD:
        bearing = bearing + (math.pi / 2.0 - yaw_enu)  # nose bearing (clockwise from north) + offset
    angle_enu = math.pi / 2.0 - bearing[valid]
    rng = distances[valid] / 100.0
    return position_enu[:2] + np.column_stack([rng * np.cos(angle_enu), rng * np.sin(angle_enu)])
