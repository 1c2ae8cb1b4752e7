"""What differs between autopilots, as data: one `Dialect` per autopilot family, each in its own module.

The daemon's lifecycle speaks of roles, not of one autopilot's modes: the mode it flies in
(`flying_mode`: PX4 offboard, ArduPilot GUIDED), the mode it leaves the vehicle in
(`hold_mode`), the mode it must see before arming (`arm_mode`, None: any). The link encodes
modes, takeoff and setpoints through the same object, so a new autopilot is one new module.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass


@dataclass(frozen=True)
class Dialect:
    name: str
    flying_mode: str  # the mode velocity setpoints are flown in
    hold_mode: str  # where the companion leaves the vehicle (goal, shutdown)
    arm_mode: str | None  # set and confirm this mode before arming (None: arm in any mode)
    velocity_type_mask: int  # SET_POSITION_TARGET_LOCAL_NED for a velocity (+ yaw, if the dialect takes it)
    mode_name: Callable[[int], str]  # HEARTBEAT.custom_mode -> mode name
    set_mode_params: Callable[[str], tuple[float, float, float]]  # MAV_CMD_DO_SET_MODE params 1..3
    takeoff_param7: Callable[[float, float], float]  # (target AMSL, home AMSL) -> MAV_CMD_NAV_TAKEOFF param7
