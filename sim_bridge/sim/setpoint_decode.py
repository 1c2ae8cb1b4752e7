"""SET_POSITION_TARGET_LOCAL_NED / _GLOBAL_INT -> `Target`, as PX4's MAVLink receiver builds its trajectory setpoint.

One path for both messages: the type_mask says which of position, velocity, acceleration
(per axis), yaw and yaw rate are set; the unset ones become NaN. The mask must be one
PX4's position controller can fly (every axis has some setpoint, x and y come in pairs,
as in PX4's `PositionControl::_inputValid`); the force bit (a force setpoint) is not
supported. Frames, all returned in the shared ENU frame:

- MAV_FRAME_LOCAL_NED: positions relative to the vehicle's own origin (its home).
- MAV_FRAME_LOCAL_OFFSET_NED: positions relative to the current position.
- MAV_FRAME_BODY_NED / BODY_OFFSET_NED: x forward, y right, z down, turned by the current
  heading; positions relative to the current position. Yaw stays a NED heading.
- (GLOBAL_INT message) MAV_FRAME_GLOBAL[_INT]: lat/lon, altitude AMSL;
  MAV_FRAME_GLOBAL_RELATIVE_ALT[_INT]: altitude above home. Velocities are NED.

A set field that is NaN or infinite drops the setpoint; absurd magnitudes are clamped
(speed, acceleration, yaw rate) or drop it (a position too far from home).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from companion.frames import GeoOrigin, ned_to_enu
from sim_bridge.sim.setpoint import Target
from sim_bridge.sim.vehicle import Vehicle

MAV = mavlink
FORCE_SET = MAV.POSITION_TARGET_TYPEMASK_FORCE_SET
YAW_IGNORE = MAV.POSITION_TARGET_TYPEMASK_YAW_IGNORE
YAW_RATE_IGNORE = MAV.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
MAX_SPEED = 20.0  # m/s, above any multirotor's MPC_XY_VEL_MAX
MAX_ACCEL = 20.0  # m/s^2
MAX_YAW_RATE = math.radians(360.0)  # rad/s
MAX_RANGE = 10_000.0  # m from home; farther is a wrong frame or a garbage value, not a goal

_LOCAL_FRAMES = {
    MAV.MAV_FRAME_LOCAL_NED: "home",
    MAV.MAV_FRAME_LOCAL_OFFSET_NED: "here",
    MAV.MAV_FRAME_BODY_NED: "body",
    MAV.MAV_FRAME_BODY_OFFSET_NED: "body",
}
_GLOBAL_FRAMES = {
    MAV.MAV_FRAME_GLOBAL: "amsl",
    MAV.MAV_FRAME_GLOBAL_INT: "amsl",
    MAV.MAV_FRAME_GLOBAL_RELATIVE_ALT: "relative",
    MAV.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT: "relative",
}


@dataclass(frozen=True)
class Decoded:
    """A setpoint to fly (`target`), or None and why not (`dropped`: a counter suffix)."""

    target: Target | None
    dropped: str = ""
    clamped: bool = False


def _used(mask: int, shift: int) -> np.ndarray:
    return np.array([not mask & (1 << (shift + i)) for i in range(3)])


def _flyable(pos: np.ndarray, vel: np.ndarray, acc: np.ndarray) -> bool:
    every_axis = bool(np.all(pos | vel | acc))
    return every_axis and all(v[0] == v[1] for v in (pos, vel, acc))


def _turn(v: np.ndarray, heading: float) -> np.ndarray:
    """Rotate the horizontal pair only, so an unset (NaN) pair leaves z alone."""
    c, s = math.cos(heading), math.sin(heading)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]])


def _clamp(v: np.ndarray, limit: float) -> tuple[np.ndarray, bool]:
    norm = float(np.linalg.norm(np.nan_to_num(v)))
    return (v * (limit / norm), True) if norm > limit else (v, False)


def decode(msg: mavlink.MAVLink_message, vehicle: Vehicle, geo: GeoOrigin) -> Decoded:
    """Decode a SET_POSITION_TARGET_LOCAL_NED or SET_POSITION_TARGET_GLOBAL_INT for `vehicle`."""
    is_global = msg.get_type() == "SET_POSITION_TARGET_GLOBAL_INT"
    frame = (_GLOBAL_FRAMES if is_global else _LOCAL_FRAMES).get(msg.coordinate_frame)
    if frame is None:
        return Decoded(None, "frame")
    mask = int(msg.type_mask)
    if mask & FORCE_SET:
        return Decoded(None, "force")
    used_p, used_v, used_a = _used(mask, 0), _used(mask, 3), _used(mask, 6)
    if not _flyable(used_p, used_v, used_a):
        return Decoded(None, "mask")
    raw_p = [msg.lat_int * 1e-7, msg.lon_int * 1e-7, msg.alt] if is_global else [msg.x, msg.y, msg.z]
    p = np.where(used_p, np.array(raw_p, dtype=float), math.nan)
    v = np.where(used_v, np.array([msg.vx, msg.vy, msg.vz], dtype=float), math.nan)
    a = np.where(used_a, np.array([msg.afx, msg.afy, msg.afz], dtype=float), math.nan)
    yaw = float(msg.yaw) if not mask & YAW_IGNORE else math.nan
    yaw_rate = float(msg.yaw_rate) if not mask & YAW_RATE_IGNORE else math.nan
    used = np.concatenate([p[used_p], v[used_v], a[used_a]])
    angles = [x for x, ignore in ((yaw, YAW_IGNORE), (yaw_rate, YAW_RATE_IGNORE)) if not mask & ignore]
    if not (np.all(np.isfinite(used)) and all(math.isfinite(x) for x in angles)):
        return Decoded(None, "nonfinite")

    if frame == "body":  # forward/right/down -> north/east/down by the current heading
        p, v, a = (_turn(x, vehicle.heading) for x in (p, v, a))
    if is_global:
        pos = np.full(3, math.nan)
        if used_p[0]:
            pos[:2] = geo.to_enu(p[0], p[1], geo.alt_m)[:2]
        if used_p[2]:
            pos[2] = p[2] - geo.alt_m if frame == "amsl" else vehicle.home[2] + p[2]
    else:
        pos = ned_to_enu(p) + (vehicle.home if frame == "home" else vehicle.pos)
    if np.linalg.norm(np.nan_to_num(pos - vehicle.home)) > MAX_RANGE:
        return Decoded(None, "far")

    vel, v_clamped = _clamp(ned_to_enu(v), MAX_SPEED)
    acc, a_clamped = _clamp(ned_to_enu(a), MAX_ACCEL)
    r_clamped = abs(yaw_rate) > MAX_YAW_RATE
    if r_clamped:
        yaw_rate = math.copysign(MAX_YAW_RATE, yaw_rate)
    if math.isfinite(yaw):
        yaw = (yaw + math.pi) % (2.0 * math.pi) - math.pi
    target = Target(pos=pos, vel=vel, acc=acc, yaw=yaw, yaw_rate=yaw_rate)
    return Decoded(target, clamped=v_clamped or a_clamped or r_clamped)
