"""ArduPilot Copter dialect: HEARTBEAT.custom_mode is the Copter mode number, set by DO_SET_MODE param2.

The companion flies in GUIDED (velocity setpoints: the OFFBOARD role), arms in GUIDED (ArduPilot
overwrites a mode set while it boots, so the lifecycle confirms GUIDED in the heartbeat before
arming) and leaves the vehicle in LOITER (the HOLD role). Everything ArduPilot-specific about
modes lives here.
"""

from __future__ import annotations

from enum import IntEnum

from companion.flight.state import FlightMode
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


# The roles of Copter's modes; a mode not here has none (OTHER): circle, flip, throw, follow, ...
_ROLES = {
    CopterMode.STABILIZE: FlightMode.MANUAL,
    CopterMode.ACRO: FlightMode.MANUAL,
    CopterMode.DRIFT: FlightMode.MANUAL,
    CopterMode.ALT_HOLD: FlightMode.ALTITUDE,
    CopterMode.SPORT: FlightMode.ALTITUDE,  # rate-controlled stabilize that holds altitude
    CopterMode.POSHOLD: FlightMode.POSITION,
    CopterMode.FLOWHOLD: FlightMode.POSITION,
    CopterMode.LOITER: FlightMode.HOLD,
    CopterMode.BRAKE: FlightMode.HOLD,
    CopterMode.AUTO: FlightMode.MISSION,
    CopterMode.RTL: FlightMode.RTL,
    CopterMode.SMART_RTL: FlightMode.RTL,
    CopterMode.AUTO_RTL: FlightMode.RTL,
    CopterMode.LAND: FlightMode.LAND,
    CopterMode.GUIDED: FlightMode.OFFBOARD,  # velocity setpoints (GUIDED_NOGPS takes attitudes: OTHER)
}


def flight_mode(custom_mode: int) -> tuple[FlightMode, str]:
    """The role and name ('guided', 'loiter', ...) of a HEARTBEAT.custom_mode; UNKNOWN, 'unknown(N)' for a
    number Copter does not define."""
    try:
        mode = CopterMode(custom_mode)
    except ValueError:
        return FlightMode.UNKNOWN, f"unknown({custom_mode})"
    return _ROLES.get(mode, FlightMode.OTHER), mode.name.lower()


def mode_name(custom_mode: int) -> str:
    """Copter's name of a HEARTBEAT.custom_mode, as the simulator and its tests speak."""
    return flight_mode(custom_mode)[1]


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
    flying_mode=FlightMode.OFFBOARD,
    hold_mode=FlightMode.HOLD,
    arm_mode=FlightMode.OFFBOARD,
    velocity_type_mask=0x0DC7,  # velocity only: position, acceleration, yaw and yaw rate ignored
    decode_mode=flight_mode,
    commanded={
        FlightMode.OFFBOARD: "guided",
        # LOITER, not BRAKE: it holds position indefinitely and decelerates smoothly, the mode ArduPilot's
        # own GCS commands (NAV_LOITER_UNLIM) and failsafes fall back to; BRAKE is a hard stop meant to be left.
        FlightMode.HOLD: "loiter",
        FlightMode.LAND: "land",
        FlightMode.RTL: "rtl",
    },
    mode_params=set_mode_params,
    takeoff_param7=_takeoff_param7,
)
