"""The flight lifecycle as an explicit state machine, driven one control tick at a time.

connect -> healthy -> start -> arm -> take off -> prime setpoints -> offboard ->
mission -> at goal (hold or land) -> done. Whatever goes wrong, the companion stops
commanding and never takes the vehicle back by itself:
- the autopilot stops heartbeating -> link_lost; when it is back -> wait_start (only a
  fresh start flies again);
- someone else changes the mode (pilot, ground station, the autopilot's own failsafe)
  -> overridden;
- one of the companion's own failsafes (`failsafes.py`) -> failsafe, after asking for
  hold, land or RTL.
"""

from __future__ import annotations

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


# phases in which this companion streams velocity setpoints
STREAMING = frozenset({Phase.PRIMING, Phase.ENTERING_OFFBOARD, Phase.MISSION})
# phases in which the vehicle is expected to be in offboard, so another mode means an override
OFFBOARD_EXPECTED = frozenset({Phase.MISSION})
# phases that end the flight for this companion
TERMINAL = frozenset({Phase.DONE, Phase.OVERRIDDEN, Phase.FAILSAFE, Phase.FAILED})
