"""ArduPilot Copter dialect: HEARTBEAT.custom_mode is the Copter mode number, set by DO_SET_MODE param2.

The companion flies in GUIDED (velocity setpoints), arms in GUIDED (ArduPilot overwrites a
mode set while it boots, so the lifecycle confirms GUIDED in the heartbeat before arming)
and leaves the vehicle in LOITER. Everything ArduPilot-specific about modes lives here.
"""

from __future__ import annotations

from enum import IntEnum

from companion.link.dialect import Dialect

MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1  # DO_SET_MODE param1: param2 is the custom mode


class CopterMode(IntEnum):
    """ArduCopter's `Mode::Number` (4.x), the value of HEARTBEAT.custom_mode."""

    STABILIZE = 0
    ACRO = 1
    ALT_HOLD = 2
    AUTO = 3
    GUIDED = 4
    LOITER = 5
    RTL = 6
    CIRCLE = 7
    LAND = 9
    DRIFT = 11
    SPORT = 13
    FLIP = 14
    AUTOTUNE = 15
    POSHOLD = 16
    BRAKE = 17
    THROW = 18
    AVOID_ADSB = 19
    GUIDED_NOGPS = 20
    SMART_RTL = 21
    FLOWHOLD = 22
    FOLLOW = 23
    ZIGZAG = 24
    SYSTEMID = 25
    AUTOROTATE = 26
    AUTO_RTL = 27
    TURTLE = 28


def mode_name(custom_mode: int) -> str:
    """'guided', 'loiter', ... for a HEARTBEAT.custom_mode; 'unknown(N)' for a number Copter does not define."""
    try:
        return CopterMode(custom_mode).name.lower()
    except ValueError:
        return f"unknown({custom_mode})"


def custom_mode_of(name: str) -> int:
    """The Copter mode number of a name such as 'guided' (KeyError if Copter has no such mode)."""
    return int(CopterMode[name.upper()])


def set_mode_params(name: str) -> tuple[float, float, float]:
    """MAV_CMD_DO_SET_MODE params 1..3: custom-mode flag, Copter mode number, unused."""
    return float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(custom_mode_of(name)), 0.0


def _takeoff_param7(target_amsl_m: float, home_amsl_m: float) -> float:
    return target_amsl_m - home_amsl_m  # ArduPilot takes metres above home


DIALECT = Dialect(
    name="ardupilot",
    flying_mode="guided",
    # LOITER, not BRAKE: it holds position indefinitely and decelerates smoothly, the mode ArduPilot's
    # own GCS commands (NAV_LOITER_UNLIM) and failsafes fall back to; BRAKE is a hard stop meant to be left.
    hold_mode="loiter",
    arm_mode="guided",
    velocity_type_mask=0x0DC7,  # velocity only: position, acceleration, yaw and yaw rate ignored
    mode_name=mode_name,
    set_mode_params=set_mode_params,
    takeoff_param7=_takeoff_param7,
)
