"""The flight lifecycle as an explicit state machine, driven one control tick at a time.

connect -> healthy -> wait for start -> arm -> take off -> prime setpoints -> offboard ->
assemble -> mission -> at goal (hold or land) -> done. Assembling holds in offboard at the mission
altitude while any drone of the swarm is still on its way up (its STARTING health bit), so the swarm
starts its mission together: PX4's takeoffs take 9-16 s, and drones that entered the mission as they
came up started it seconds apart. Drones landed, done or not heard are not waited for (a drone resuming
from the air joins those flying). A swarm that does not assemble within `assemble_timeout_s` holds. Whatever goes wrong, the companion stops
commanding and never takes the vehicle back by itself:
- the autopilot stops heartbeating -> link_lost; when it is back -> wait_start (only a
  fresh start flies again);
- someone else changes the mode (pilot, ground station, the autopilot's own failsafe)
  -> overridden;
- one of the companion's own failsafes (`failsafes.py`) -> failsafe, after asking for
  hold, land or RTL; or, before a gap too narrow for the position uncertainty, -> waiting: the drone
  holds in offboard where it stopped, its safety filter still keeping walls and neighbours (PX4's
  Hold knows neither, and on SIH with stock EKF2 its truth wandered 1.9 m in 85 s), until the
  operator lands, returns or holds it.

The operator (`swarm-ctl`) can start, hold, land or RTL any drone; `operator_verdict`
says what each command does in each phase. `advance` is the rest of the machine: from the
phase, how long it has lasted and the vehicle's state, the phase of the next tick and the
autopilot command the phase asks for. Both are pure: the core (`companion.flight.core`)
keeps the phase and runs them each tick.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from typing import Literal

from companion.flight.settings import FlightSettings
from companion.flight.state import FlightMode, VehicleState

PRIME_S = 1.0  # PX4 engages offboard only after about 1 s of setpoint stream
TAKEOFF_TOLERANCE_M = 0.3


class Phase(StrEnum):
    CONNECTING = "connecting"
    WAIT_HEALTHY = "wait_healthy"
    WAIT_START = "wait_start"
    ARMING = "arming"
    TAKING_OFF = "taking_off"
    PRIMING = "priming"
    ENTERING_OFFBOARD = "entering_offboard"
    ASSEMBLING = "assembling"  # in offboard at altitude, holding until the whole swarm is
    MISSION = "mission"
    WAITING = "waiting"  # before a gap too narrow for its position uncertainty: holding in offboard, filter on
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
STREAMING = frozenset({Phase.PRIMING, Phase.ENTERING_OFFBOARD, Phase.ASSEMBLING, Phase.MISSION, Phase.WAITING})
# phases in which the vehicle is expected to be in offboard, so another mode means an override
OFFBOARD_EXPECTED = frozenset({Phase.ASSEMBLING, Phase.MISSION, Phase.WAITING})
# modes the companion never asks for: the vehicle in one is a pilot's (manual, altitude, position) or its
# autopilot's own failsafe or mission (land, rtl, mission)
OTHERS_MODES = frozenset({FlightMode.MANUAL, FlightMode.ALTITUDE, FlightMode.POSITION, FlightMode.MISSION,
                          FlightMode.RTL, FlightMode.LAND})  # fmt: skip
# phases that end the flight for this companion
TERMINAL = frozenset({Phase.DONE, Phase.OVERRIDDEN, Phase.FAILSAFE, Phase.FAILED})
# phases in which the operator put the vehicle in an autopilot mode; on the ground again, they wait for a start
OPERATOR_HANDS_OFF = frozenset({Phase.HOLDING, Phase.LANDING, Phase.RETURNING})
# phases on the way up, before assembling: the others wait for a drone in one (its STARTING bit)
ON_THE_WAY_UP = frozenset({Phase.ARMING, Phase.TAKING_OFF, Phase.PRIMING, Phase.ENTERING_OFFBOARD})
# phases on the way into the mission: a start there is already under way
STARTING = frozenset(
    {Phase.ARMING, Phase.TAKING_OFF, Phase.PRIMING, Phase.ENTERING_OFFBOARD, Phase.ASSEMBLING, Phase.MISSION}
)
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


@dataclass(frozen=True)
class Want:
    """An autopilot command a phase asks for: arm, take off to `altitude` m above the origin, land, or a mode."""

    kind: Literal["arm", "takeoff", "land", "set_mode"]
    mode: FlightMode | None = None
    altitude: float | None = None

    def describe(self) -> str:
        return f"set_mode {self.mode}" if self.kind == "set_mode" else self.kind


ARM, LAND = Want("arm"), Want("land")
REQUEST_WANT = {"hold": Want("set_mode", FlightMode.HOLD), "rtl": Want("set_mode", FlightMode.RTL), "land": LAND}


@dataclass(frozen=True)
class Step:
    """The lifecycle's answer for one tick: the phase from now on (`why` it changed), the command the phase
    keeps asking for while it lasts (`want`, resent once per retry period), a command to send once on
    entering it (`once`)."""

    phase: Phase
    why: str = ""
    want: Want | None = None
    once: Want | None = None


def advance(
    phase: Phase,
    since: float,
    now: float,
    v: VehicleState,
    s: FlightSettings,
    at_goal: bool,
    takeoff_accepted: bool,
    unassembled: tuple[int, ...] = (),
) -> Step:
    """The phase after this tick: `since` is when `phase` began, `now` the tick's time (the same clock);
    `unassembled` the drones of the swarm heard on their way up (not yet at altitude in offboard)."""
    link_ok = now - v.heartbeat_at <= s.heartbeat_timeout_s
    if phase == Phase.LINK_LOST:
        return (
            Step(Phase.WAIT_START, "autopilot link restored: flies again only on a fresh start")
            if link_ok
            else Step(phase)
        )
    if phase not in TERMINAL and phase != Phase.CONNECTING and not link_ok:
        return Step(Phase.LINK_LOST, "autopilot heartbeat lost: not commanding")
    if phase in OFFBOARD_EXPECTED and v.mode != FlightMode.OFFBOARD:
        return Step(Phase.OVERRIDDEN, f"vehicle left {FlightMode.OFFBOARD} for {v.mode_name or v.mode}: hands off")
    if phase == Phase.TAKING_OFF and takeoff_accepted and v.mode in OTHERS_MODES:
        # the autopilot flies the takeoff it accepted: a mode it does not lead to is a pilot's or its own failsafe
        # (priming is not checked: a start in the air primes whatever mode the autopilot's failsafe left it in)
        return Step(Phase.OVERRIDDEN, f"vehicle taken over during the takeoff ({v.mode_name or v.mode}): hands off")
    height = v.position[2] if v.position is not None else 0.0
    if phase == Phase.CONNECTING:
        return Step(Phase.WAIT_HEALTHY, "autopilot heard") if v.heard else Step(phase)
    if phase == Phase.WAIT_HEALTHY:
        if v.has_position and (v.armed or v.airborne):
            # e.g. this daemon restarted in flight: the vehicle is someone's (or its failsafe's) now
            return Step(Phase.WAIT_START, "vehicle already armed or flying: flies only on a fresh start")
        if v.has_position:
            return Step(Phase.ARMING if s.flight.autostart else Phase.WAIT_START)
        return Step(phase)
    confirm = Want("set_mode", s.arm_mode) if s.arm_mode is not None and v.mode != s.arm_mode else None
    if phase == Phase.ARMING:
        if v.armed:
            return Step(Phase.TAKING_OFF)
        return Step(phase, want=confirm or ARM)  # e.g. ArduPilot: GUIDED, seen in the heartbeat, then arm
    if phase == Phase.TAKING_OFF:
        if height >= s.setup.altitude - TAKEOFF_TOLERANCE_M:
            return Step(Phase.PRIMING)
        if now - since > s.flight.takeoff_timeout_s:
            return Step(Phase.FAILED, "take-off did not reach the mission altitude", once=LAND)
        if confirm is not None:  # e.g. a late boot overwrite: back to GUIDED
            return Step(phase, want=confirm)
        return Step(phase, want=None if takeoff_accepted else Want("takeoff", altitude=s.setup.altitude))
    if phase == Phase.PRIMING:
        return Step(Phase.ENTERING_OFFBOARD) if now - since >= PRIME_S else Step(phase)
    if phase == Phase.ENTERING_OFFBOARD:
        if v.mode == FlightMode.OFFBOARD:
            return Step(Phase.ASSEMBLING)
        return Step(phase, want=Want("set_mode", FlightMode.OFFBOARD))
    if phase == Phase.ASSEMBLING:
        if not unassembled:
            return Step(Phase.MISSION, "no drone of the swarm still on its way up")
        if now - since > s.flight.assemble_timeout_s:
            missing = ", ".join(str(i) for i in unassembled)
            why = f"mission start timed out: drone(s) {missing} still on the way up after {now - since:.0f} s"
            return Step(Phase.FAILSAFE, f"{why}; hold", once=Want("set_mode", FlightMode.HOLD))
        return Step(phase)
    if phase == Phase.MISSION:
        return Step(Phase.AT_GOAL, f"goal line passed; {s.flight.at_goal}") if at_goal else Step(phase)
    if phase in OPERATOR_HANDS_OFF:
        if not v.armed and not v.airborne:
            return Step(Phase.WAIT_START, "landed and disarmed: waiting for a start")
        return Step(phase)
    if phase == Phase.AT_GOAL:
        wanted = FlightMode.HOLD if s.flight.at_goal == "hold" else FlightMode.LAND
        if v.mode == wanted:
            return Step(Phase.DONE)
        return Step(phase, want=LAND if wanted == FlightMode.LAND else Want("set_mode", FlightMode.HOLD))
    return Step(phase)
