"""PX4 dialect: flight-mode encoding in HEARTBEAT.custom_mode and the commands that set them.

custom_mode = main_mode << 16 | sub_mode << 24. Everything PX4-specific about modes (their
numbers, names and roles) lives here, so a second autopilot dialect is one more file like this one.
"""

from __future__ import annotations

from enum import IntEnum

from companion.flight.state import FlightMode
from companion.link.dialect import Dialect


class MainMode(IntEnum):
    MANUAL = 1
    ALTCTL = 2
    POSCTL = 3
    AUTO = 4
    ACRO = 5
    OFFBOARD = 6
    STABILIZED = 7


class AutoSubMode(IntEnum):
    READY = 1
    TAKEOFF = 2
    LOITER = 3  # "Hold"
    MISSION = 4
    RTL = 5
    LAND = 6


def encode_custom_mode(main: int, sub: int = 0) -> int:
    return (int(main) << 16) | (int(sub) << 24)


def decode_custom_mode(custom_mode: int) -> tuple[int, int]:
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


# (main, sub) -> (role, PX4's name); a sub mode only under AUTO
_MODES: dict[tuple[int, int], tuple[FlightMode, str]] = {
    (MainMode.MANUAL, 0): (FlightMode.MANUAL, "manual"),
    (MainMode.ALTCTL, 0): (FlightMode.ALTITUDE, "altctl"),
    (MainMode.POSCTL, 0): (FlightMode.POSITION, "posctl"),
    (MainMode.OFFBOARD, 0): (FlightMode.OFFBOARD, "offboard"),
    (MainMode.ACRO, 0): (FlightMode.MANUAL, "acro"),
    (MainMode.STABILIZED, 0): (FlightMode.MANUAL, "stabilized"),
    (MainMode.AUTO, AutoSubMode.READY): (FlightMode.READY, "ready"),
    (MainMode.AUTO, AutoSubMode.TAKEOFF): (FlightMode.TAKEOFF, "takeoff"),
    (MainMode.AUTO, AutoSubMode.LOITER): (FlightMode.HOLD, "hold"),
    (MainMode.AUTO, AutoSubMode.MISSION): (FlightMode.MISSION, "mission"),
    (MainMode.AUTO, AutoSubMode.RTL): (FlightMode.RTL, "rtl"),
    (MainMode.AUTO, AutoSubMode.LAND): (FlightMode.LAND, "land"),
}
_BY_NAME = {name: key for key, (_role, name) in _MODES.items()}


def flight_mode(custom_mode: int) -> tuple[FlightMode, str]:
    """The role and PX4's name of a HEARTBEAT.custom_mode; UNKNOWN, 'unknown(main,sub)' for one PX4 does not define."""
    main, sub = decode_custom_mode(custom_mode)
    if main != MainMode.AUTO:
        sub = 0
    return _MODES.get((main, sub), (FlightMode.UNKNOWN, f"unknown({main},{sub})"))


def mode_name(custom_mode: int) -> str:
    """PX4's name of a HEARTBEAT.custom_mode ('offboard', 'hold', ...), as the simulator and its tests speak."""
    return flight_mode(custom_mode)[1]


def custom_mode_of(name: str) -> int:
    """custom_mode for a mode name such as 'offboard' or 'hold'."""
    main, sub = _BY_NAME[name]
    return encode_custom_mode(main, sub)


def set_mode_params(name: str) -> tuple[float, float, float]:
    """MAV_CMD_DO_SET_MODE params 1..3: custom-mode flag, main mode, sub mode."""
    main, sub = _BY_NAME[name]
    return 1.0, float(main), float(sub)


def _takeoff_param7(target_amsl_m: float, _home_amsl_m: float) -> float:
    return target_amsl_m  # PX4 takes the target altitude above mean sea level


DIALECT = Dialect(
    name="px4",
    flying_mode=FlightMode.OFFBOARD,
    hold_mode=FlightMode.HOLD,
    arm_mode=None,
    velocity_type_mask=0x09C7,  # velocity + yaw; position, acceleration and yaw rate ignored
    decode_mode=flight_mode,
    commanded={
        FlightMode.OFFBOARD: "offboard",
        FlightMode.HOLD: "hold",
        FlightMode.LAND: "land",
        FlightMode.RTL: "rtl",
    },
    mode_params=set_mode_params,
    takeoff_param7=_takeoff_param7,
)

# Ports of PX4 SITL: instance i sends to UDP 14540+i (the offboard API port) from 14580+i.
OFFBOARD_PORT_BASE = 14540
VEHICLE_PORT_OFFSET = 40
GCS_PORT = 14550
