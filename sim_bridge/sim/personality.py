"""Which autopilot the simulator is: PX4 (the default) or ArduPilot Copter, as data.

The commander (`vehicle.py`) has one set of behaviours in PX4's vocabulary (hold, posctl,
altctl, takeoff, land, rtl, offboard); a personality names the autopilot's modes, says
which behaviour each is, encodes them into HEARTBEAT (through the companion's own mode
codecs, so there is one encoding per autopilot) and switches on the few rules in which
ArduPilot differs from PX4:

- `guided` (ArduPilot GUIDED): one reported mode covering takeoff, position hold and
  velocity setpoints. Takeoff only in it and armed, param7 metres above home; setpoints
  only in it and only once the takeoff is complete; GUID_TIMEOUT after the last one the
  vehicle stops (velocity zero, still GUIDED) instead of PX4's offboard-loss mode change.
- `boots`: the vehicle boots for SIM_BOOT_TIME and then enters INITIAL_MODE (STABILIZE),
  overwriting a mode set meanwhile; arming is refused ("PreArm: Need Position Estimate")
  until the EKF uses GPS, SIM_EKF_GPS_TIME after start.
- refusals are ACKed FAILED (ArduPilot) rather than DENIED (PX4), denied arming is
  explained as "PreArm: ..." rather than "Arming denied: ...", and after a landing the
  vehicle stays in LAND instead of PX4's switch to Hold.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

from companion.link import ardupilot, px4

MAV = mavlink


@dataclass(frozen=True)
class Personality:
    name: str
    autopilot: int  # HEARTBEAT.autopilot (MAV_AUTOPILOT)
    behaviours: Mapping[str, str]  # the autopilot's mode name -> the commander behaviour it is
    armable: frozenset[str]  # mode names arming is allowed in
    custom_mode_of: Callable[[str], int]  # mode name -> HEARTBEAT.custom_mode
    decode_set_mode: Callable[[float, float], str]  # DO_SET_MODE (param2, param3) -> a mode name (maybe unknown)
    initial_mode: Callable[[int], str]  # INITIAL_MODE parameter -> the mode a booted vehicle is in
    failsafe_modes: Mapping[str, str]  # behaviour a failsafe enters -> the mode reported for it
    arm_refusal_prefix: str  # STATUSTEXT explaining a refused arming
    refused: int | None  # MAV_RESULT of any refused vehicle command (None: the commander's own result)
    landed_mode: str | None  # the mode entered when a landing disarms (None: stay)
    guided: str | None = None  # ArduPilot's GUIDED rules in this mode (None: PX4's offboard rules)
    boots: bool = False  # boot time that overwrites modes, EKF delay before arming
    takeoff_above_home: bool = False  # NAV_TAKEOFF param7: metres above home (else AMSL)
    takeoff_done_m: float | None = None  # the takeoff is complete this close below (None: PX4's NAV_MC_ALT_RAD)

    def behaviour(self, mode: str) -> str | None:
        return self.behaviours.get(mode)


def _px4_set_mode(main: float, sub: float) -> str:
    return px4.mode_name(px4.encode_custom_mode(int(main) & 0xFF, int(sub) & 0xFF))


_PX4_MODES = ("manual", "altctl", "posctl", "offboard", "acro", "stabilized", "ready", "takeoff", "hold", "mission")
PX4 = Personality(
    name="px4",
    autopilot=MAV.MAV_AUTOPILOT_PX4,
    behaviours={name: name for name in (*_PX4_MODES, "rtl", "land")},
    armable=frozenset({"hold", "posctl", "altctl", "takeoff", "offboard"}),  # not in a landing mode
    custom_mode_of=px4.custom_mode_of,
    decode_set_mode=_px4_set_mode,
    initial_mode=lambda _param: "hold",
    failsafe_modes={},  # PX4's modes are the behaviours
    arm_refusal_prefix="Arming denied: ",
    refused=None,  # DENIED, or TEMPORARILY_REJECTED for offboard without a stream
    landed_mode="hold",
)


def _copter_set_mode(number: float, _unused: float) -> str:
    return ardupilot.mode_name(int(number)) if math.isfinite(number) else "unknown"


# Copter modes modelled; without RC sticks the manual ones hold like PX4's altitude mode does here.
_COPTER = {
    "stabilize": "altctl",
    "alt_hold": "altctl",
    "guided": "hold",  # takeoff, hold and velocity setpoints: `Personality.guided`
    "loiter": "hold",
    "brake": "hold",
    "poshold": "posctl",
    "rtl": "rtl",
    "land": "land",
}
ARDUCOPTER = Personality(
    name="ardupilot",
    autopilot=MAV.MAV_AUTOPILOT_ARDUPILOTMEGA,
    behaviours=_COPTER,
    armable=frozenset({"stabilize", "alt_hold", "guided", "loiter", "poshold"}),  # not BRAKE, RTL, LAND
    custom_mode_of=ardupilot.custom_mode_of,
    decode_set_mode=_copter_set_mode,
    initial_mode=lambda number: m if (m := ardupilot.mode_name(number)) in _COPTER else "stabilize",
    failsafe_modes={"land": "land", "rtl": "rtl"},
    arm_refusal_prefix="PreArm: ",
    refused=MAV.MAV_RESULT_FAILED,
    landed_mode=None,
    guided="guided",
    boots=True,
    takeoff_above_home=True,
    takeoff_done_m=0.1,  # Copter ends the takeoff at the altitude; GUIDED then flies setpoints
)

PERSONALITIES = {p.name: p for p in (PX4, ARDUCOPTER)}
