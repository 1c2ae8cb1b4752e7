"""What differs between autopilots, as data: one `Dialect` per autopilot family, each in its own module.

The flight core speaks of `FlightMode` roles, not of one autopilot's modes: the role it flies
in (`flying_mode`: PX4 offboard, ArduPilot GUIDED), the one it leaves the vehicle in
(`hold_mode`), the one it must see before arming (`arm_mode`, None: any). The dialect turns a
HEARTBEAT's custom_mode into a role and the autopilot's own name for the mode, and a role
into the mode the link asks for; modes, takeoff and setpoints all go through this one object,
so a new autopilot is one new module.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

from companion.flight.state import FlightMode


@dataclass(frozen=True)
class Dialect:
    name: str
    flying_mode: FlightMode  # the role velocity setpoints are flown in
    hold_mode: FlightMode  # where the companion leaves the vehicle (goal, shutdown)
    arm_mode: FlightMode | None  # set and confirm this role before arming (None: arm in any mode)
    velocity_type_mask: int  # SET_POSITION_TARGET_LOCAL_NED for a velocity (+ yaw, if the dialect takes it)
    decode_mode: Callable[[int], tuple[FlightMode, str]]  # HEARTBEAT.custom_mode -> (role, the autopilot's name)
    commanded: Mapping[FlightMode, str]  # role -> the mode entered for it (a role not here cannot be asked for)
    mode_params: Callable[[str], tuple[float, float, float]]  # a mode name -> MAV_CMD_DO_SET_MODE params 1..3
    takeoff_param7: Callable[[float, float], float]  # (target AMSL, home AMSL) -> MAV_CMD_NAV_TAKEOFF param7

    def mode_command(self, mode: FlightMode) -> tuple[str, tuple[float, float, float]]:
        """The mode name and DO_SET_MODE params 1..3 that enter `mode`; ValueError for a role this
        autopilot has no mode to enter for (asking for one is the caller's mistake, not the vehicle's)."""
        name = self.commanded.get(mode)
        if name is None:
            can = ", ".join(m.value for m in self.commanded)
            raise ValueError(f"{self.name} has no mode to enter for {mode.value!r} (it has: {can})")
        return name, self.mode_params(name)
