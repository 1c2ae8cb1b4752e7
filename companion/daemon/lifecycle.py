"""The flight lifecycle as an explicit state machine, driven one control tick at a time.

connect -> healthy -> wait for start -> arm -> take off -> prime setpoints -> offboard ->
mission -> at goal (hold or land) -> done. Whatever goes wrong, the companion stops
commanding and never takes the vehicle back by itself:
- the autopilot stops heartbeating -> link_lost; when it is back -> wait_start (only a
  fresh start flies again);
- someone else changes the mode (pilot, ground station, the autopilot's own failsafe)
  -> overridden;
- one of the companion's own failsafes (`failsafes.py`) -> failsafe, after asking for
  hold, land or RTL.

The operator (`swarm-ctl`) can start, hold, land or RTL any drone; `operator_verdict`
says what each command does in each phase.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum


class Phase(StrEnum):
    CONNECTING = "connecting"
    WAIT_HEALTHY = "wait_healthy"
    WAIT_START = "wait_start"
    ARMING = "arming"
    TAKING_OFF = "taking_off"
    PRIMING = "priming"
    ENTERING_OFFBOARD = "entering_offboard"
    MISSION = "mission"
    AT_GOAL = "at_goal"
    DONE = "done"
    LINK_LOST = "link_lost"
    OVERRIDDEN = "overridden"  # someone else took the vehicle: hands off
    FAILSAFE = "failsafe"  # the companion's own failsafe asked for hold / land / RTL: hands off
    FAILED = "failed"
    HOLDING = "holding"  # the operator asked for hold: hands off until the next start
    LANDING = "landing"  # the operator asked for land: hands off; wait_start once disarmed
    RETURNING = "returning"  # the operator asked for RTL: hands off; wait_start once disarmed


# phases in which this companion streams velocity setpoints
STREAMING = frozenset({Phase.PRIMING, Phase.ENTERING_OFFBOARD, Phase.MISSION})
# phases in which the vehicle is expected to be in offboard, so another mode means an override
OFFBOARD_EXPECTED = frozenset({Phase.MISSION})
# phases that end the flight for this companion
TERMINAL = frozenset({Phase.DONE, Phase.OVERRIDDEN, Phase.FAILSAFE, Phase.FAILED})
# phases in which the operator put the vehicle in an autopilot mode; on the ground again, they wait for a start
OPERATOR_HANDS_OFF = frozenset({Phase.HOLDING, Phase.LANDING, Phase.RETURNING})
# phases on the way into the mission: a start there is already under way
STARTING = frozenset({Phase.ARMING, Phase.TAKING_OFF, Phase.PRIMING, Phase.ENTERING_OFFBOARD, Phase.MISSION})
_NO_LINK = frozenset({Phase.CONNECTING, Phase.WAIT_HEALTHY, Phase.LINK_LOST})
_REQUEST_PHASE = {"hold": Phase.HOLDING, "land": Phase.LANDING, "rtl": Phase.RETURNING}


@dataclass(frozen=True)
class Verdict:
    """What an operator command does: accepted or not, the phase to enter (None: stay), the mode to ask for."""

    accepted: bool
    phase: Phase | None = None
    request: str | None = None  # "hold", "land" or "rtl": ask the autopilot for this mode
    why: str = ""


def operator_verdict(command: str, phase: Phase, armed: bool, airborne: bool) -> Verdict:
    """The lifecycle's answer to start / hold / land / rtl, from the phase and the vehicle's state.

    Hold, land and RTL are honoured in every phase with a link, even after a pilot override
    or a failsafe: they are what an operator reaches for when something is wrong. A start
    never takes a vehicle back from a pilot (overridden) and never flies a failed one."""
    if phase in _NO_LINK:
        return Verdict(False, why=f"no usable autopilot link yet ({phase.value})")
    if command == "start":
        if phase in STARTING:
            return Verdict(True, why="already started")
        if phase == Phase.OVERRIDDEN:
            return Verdict(False, why="a pilot or the autopilot took the vehicle: swarm-ctl does not take it back")
        if phase == Phase.FAILED:
            return Verdict(False, why="the flight failed (see the log): restart the companion")
        if airborne and armed:
            return Verdict(True, Phase.PRIMING, why="resuming the mission from the air")
        return Verdict(True, Phase.ARMING, why="arming")
    if command not in _REQUEST_PHASE:
        raise ValueError(f"not a flight command: {command!r}")
    if not armed:
        # on the ground: nothing to ask the autopilot; a start under way is cancelled
        on_ground = Phase.WAIT_START if phase in STARTING or phase in OPERATOR_HANDS_OFF else None
        return Verdict(True, on_ground, why="on the ground, disarmed")
    if command == "rtl" and not airborne:
        return Verdict(True, Phase.LANDING, "land", why="on the ground: landing (disarms) instead of RTL")
    if command == "hold" and not airborne:
        return Verdict(True, Phase.LANDING, "land", why="armed on the ground: land (disarms) instead of hold")
    return Verdict(True, _REQUEST_PHASE[command], command, why=f"{command} requested")
