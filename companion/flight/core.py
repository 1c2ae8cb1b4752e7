"""The flight core: one control tick, pure, the same for the daemon and every evaluation loop.

observe -> decide -> failsafes -> lifecycle -> safety filter -> response shaping -> bounded command
(the shaping cancels PX4's drag and velocity integrator, `companion.control.response`). The caller
(the daemon with its link, bus and log; an evaluation with its plant) gathers one tick's inputs
and carries out the outputs; the core reads no socket and no clock but the stopwatch it is given
to time the controller (an overrun is a failure the vehicle must survive):

    core = FlightCore(settings, controller)
    tick = core.tick(TickInputs(now, t, vehicle_state, neighbours, silent, operator, answers))
    tick.command      # the velocity setpoint to stream now (ENU), or None: send nothing
    tick.requests     # autopilot commands to run off the tick; their answers come back as `answers`
    tick.verdicts     # one per operator command, for its ack
    tick.events       # lifecycle events and failures, for the log
    tick.record       # the tick's TickRecord (None before the vehicle has a position)

Whatever the controller does, a command leaves bounded: a controller that raises, returns a
non-finite velocity or overruns its period is replaced by a brake (zero velocity) and flagged,
and the failsafes hold the vehicle if that lasts; every mission command then passes the safety
filter (when configured) and the speed limits.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from companion.control.response import ResponseShaper
from companion.control.types import Controller, ControllerSetup, Decision, NeighbourState, Observation
from companion.control.width import narrowest_width
from companion.flight.drift import DriftTracker
from companion.flight.failsafes import BRAKE, WAIT, Action, Failsafes
from companion.flight.lifecycle import REQUEST_WANT, STREAMING, Phase, Verdict, Want, advance, operator_verdict
from companion.flight.settings import SCAN_MAX_AGE_S, FlightSettings
from companion.flight.state import VehicleState
from companion.geometry import ray_distances
from companion.safety.filter import FilteredCommand, SafetyFilter

RETRY_S = 1.0  # a phase's command is resent at most this often while the phase lasts
HOLD_GAIN = 1.0  # 1/s: assembling or waiting, back to where it began (a zero velocity setpoint drifts on PX4)
HOLD_SPEED = 0.5  # m/s, the most that correction asks for
GAP_STEP_M = 0.25  # the passage ahead is checked for its width this often along the sensing range
VIRTUAL_RAYS = np.linspace(0.0, 2.0 * np.pi, 72, endpoint=False)  # as the 72 sectors of OBSTACLE_DISTANCE


@dataclass(frozen=True)
class Request:
    """An autopilot command for the caller to run; its answer comes back with the same `id`."""

    id: int
    want: Want


@dataclass(frozen=True)
class Answer:
    """The autopilot's answer to request `id`: accepted, and what it said."""

    id: int
    accepted: bool
    said: str = ""


@dataclass(frozen=True)
class TickInputs:
    now: float  # the caller's clock (monotonic, or simulated): phase timing, link and scan ages
    t: float  # the swarm's shared clock: the observation's time, as neighbours' states carry it
    vehicle: VehicleState
    neighbours: tuple[NeighbourState, ...] = ()  # heard within the timeout (and range)
    silent: tuple[NeighbourState, ...] = ()  # heard before, silent now: the filter keeps clear of them
    operator: tuple[str, ...] = ()  # flight commands in arrival order: "start", "hold", "land", "rtl"
    answers: tuple[Answer, ...] = ()  # answers to earlier requests that came in since the last tick


@dataclass(frozen=True)
class Event:
    """A line for the flight log besides the tick's: a phase change, a refused command, a controller error."""

    kind: str
    fields: dict[str, Any]


@dataclass(frozen=True)
class TickRecord:
    """What one tick saw and did: a flight log's "tick" line, in the SIL and in an evaluation alike."""

    t: float
    phase: str
    mode: str  # the autopilot's name for its mode
    armed: bool
    p: np.ndarray
    v: np.ndarray
    cmd: np.ndarray | None  # what was sent (None: nothing)
    ctl_mode: str
    kappa: float
    status: str  # the decision's: "ok" or why its command is a fallback
    failsafe: str | None
    filter: tuple[str, ...] | None  # the barriers the safety filter kept, when it changed the command
    interventions: int  # the filter's changes so far
    solve_ms: float
    decide_ms: float
    battery_pct: float | None
    neighbours: tuple[int, ...]
    points: int  # range points the controller saw
    sigma: float = 0.0  # the position sigma the margins counted on, m (reported, or `position_sigma_m`)
    drift: np.ndarray = field(default_factory=lambda: np.zeros(2))  # the estimate's drift the filter counted on, m/s
    diag: dict[str, float] = field(default_factory=dict)

    def fields(self) -> dict[str, Any]:
        """The record as the flight log writes it."""
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


@dataclass(frozen=True)
class Tick:
    command: np.ndarray | None
    heading: float  # the yaw to hold with the command, rad ENU
    requests: tuple[Request, ...]
    verdicts: tuple[Verdict, ...]
    events: tuple[Event, ...]
    decision: Decision | None
    record: TickRecord | None
    publish: bool  # share this drone's state (not once it has been armed and is disarmed again)


def heading_of(setup: ControllerSetup) -> float:
    return math.atan2(setup.u_ref[1], setup.u_ref[0])


def bounded(command: np.ndarray, max_speed: float, max_vertical: float) -> np.ndarray:
    """`command` within the speed limits; a non-finite one is no command at all (zero)."""
    c = np.asarray(command, dtype=float)
    if c.shape != (3,) or not np.all(np.isfinite(c)):
        return np.zeros(3)
    speed = math.hypot(c[0], c[1])
    xy = c[:2] * (max_speed / speed) if speed > max_speed else c[:2]
    return np.array([xy[0], xy[1], min(max(c[2], -max_vertical), max_vertical)])


class FlightCore:
    """One drone's tick. Keeps what must last between ticks: the phase and when it began, the failsafes'
    memory, the request in flight, the filter's count; everything else comes in with `TickInputs`."""

    def __init__(
        self,
        settings: FlightSettings,
        controller: Controller,
        *,
        phase: Phase = Phase.CONNECTING,
        now: float = 0.0,
        stopwatch: Callable[[], float] = time.perf_counter,
    ) -> None:
        self.settings = settings
        self.controller = controller
        self.phase, self.since = phase, now
        self.heading = heading_of(settings.setup)
        self.failsafes = Failsafes(settings.limits, len(settings.setup.offsets))
        self.safety = SafetyFilter(settings.envelope) if settings.envelope is not None else None
        self.interventions = 0
        self.last: Decision | None = None
        self._stopwatch = stopwatch
        self._ids = 0
        self._awaiting: tuple[int, Want] | None = None
        self._next_try = -math.inf
        self._takeoff_accepted = False
        self._was_armed = False  # once disarmed again (landed, crashed), it stops publishing its state
        self._anchor: np.ndarray | None = None  # where assembling or waiting holds
        self._shaper = ResponseShaper(settings.setup.response)  # PX4's velocity integrator, tracked
        self._drift = DriftTracker()  # the estimate's position running beyond its velocity

    def replan(self, settings: FlightSettings, controller: Controller) -> None:
        """A new mission or formation (same limits and filter), from the next tick on."""
        self.settings = settings
        self.controller = controller
        self.heading = heading_of(settings.setup)

    # --- the tick ---------------------------------------------------------------------
    def tick(self, inp: TickInputs) -> Tick:
        events: list[Event] = []
        requests: list[Request] = []
        self._take_answers(inp, events)
        v = inp.vehicle
        verdicts = tuple(self._operator(c, inp.now, v, events, requests) for c in inp.operator)
        unassembled = self._unassembled(inp.neighbours)
        if v.position is None:
            self._advance(inp.now, v, False, unassembled, events, requests)
            return Tick(None, self.heading, tuple(requests), verdicts, tuple(events), None, None, False)
        position = v.position
        points = self._points(inp.now, v, position)
        drift = self._drift.update(inp.t, position, v.velocity)
        obs = Observation(inp.t, position, v.velocity, inp.neighbours, points, self._position_sigma(v), drift)
        if self.phase in (Phase.ASSEMBLING, Phase.MISSION):
            decision, decide_s = self._decide(obs, events)
        else:  # nothing uses a decision yet: no solve costs the autopilot CPU while it takes off on a shared core
            decision, decide_s = Decision(np.zeros(3), np.zeros((0, 3)), self.settings.setup.dt, "formation", 1.0), 0.0
        action: Action | None = None
        if self.phase == Phase.MISSION:
            ok = decision.status == "ok" and decide_s <= self.settings.setup.dt
            waiting = tuple(n.drone_id for n in inp.neighbours if n.waiting)
            action = self.failsafes.check(
                inp.now, position, v.battery_pct, len(inp.neighbours), ok, self._gap(obs), waiting
            )
        elif self.phase == Phase.WAITING:  # the other failsafes still watch a drone waiting before a gap
            action = self.failsafes.check(inp.now, position, v.battery_pct, len(inp.neighbours), True)
        if action is not None and action.kind == WAIT:
            self._enter(Phase.WAITING, f"{action.why}: wait", inp.now, events)
        elif action is not None and action.kind != BRAKE:
            self._enter(Phase.FAILSAFE, f"{action.why}: {action.kind}", inp.now, events)
            requests.append(self._request(REQUEST_WANT[action.kind]))
        else:
            at_goal = self.phase == Phase.MISSION and self._goal_reached(position, obs)
            self._advance(inp.now, v, at_goal, unassembled, events, requests)
        kept: FilteredCommand | None = None
        command: np.ndarray | None = None
        if self.phase in (Phase.ASSEMBLING, Phase.WAITING) and self._anchor is None:
            self._anchor = position.copy()
        if self.phase in (Phase.MISSION, Phase.ASSEMBLING, Phase.WAITING):
            s = self.settings
            if self.phase != Phase.MISSION and self._anchor is not None:
                back = HOLD_GAIN * (self._anchor - position)
                wanted = back * min(1.0, HOLD_SPEED / max(float(np.linalg.norm(back)), 1e-9))
            else:
                wanted = np.zeros(3) if action is not None else decision.velocity  # a braking failsafe stops
            command = bounded(wanted, s.max_speed, s.max_vertical_speed)
            if self.safety is not None:  # whatever the controller or a failsafe asked, the filter has the last word
                kept = self.safety.apply(obs, command, inp.silent)
                command = kept.velocity
                self.interventions += kept.intervened
            # the setpoint PX4's loop needs to follow that one as a first-order lag (the filter counts on it)
            reach = decision.reach_s if self.phase == Phase.MISSION and action is None else None
            command = bounded(
                self._shaper.shape(command, v.velocity, inp.now, reach), s.max_speed, s.max_vertical_speed
            )
            self._shaper.sent(command, inp.now)
        elif self.phase in STREAMING:  # priming: hover in place until offboard is engaged
            command = np.zeros(3)
        self._was_armed |= v.armed
        self.last = decision
        record = TickRecord(
            t=inp.t,
            phase=self.phase.value,
            mode=v.mode_name or v.mode.value,
            armed=v.armed,
            p=position,
            v=v.velocity,
            cmd=command,
            ctl_mode=decision.mode,
            kappa=decision.kappa,
            status=decision.status,
            failsafe=action.why if action is not None else None,
            filter=kept.bound if kept is not None and kept.intervened else None,
            interventions=self.interventions,
            solve_ms=decision.solve_time_s * 1e3,
            decide_ms=decide_s * 1e3,
            battery_pct=v.battery_pct,
            neighbours=tuple(n.drone_id for n in inp.neighbours),
            points=len(points),
            sigma=obs.position_sigma,
            drift=obs.drift,
            diag=decision.diagnostics,
        )
        # disarmed after being armed (landed, crashed, even before the mission: PX4 lands a drone that lost its
        # GPS while climbing): out of the formation, not a partner left on the ground for the others to wait on
        publish = v.armed or not self._was_armed
        return Tick(command, self.heading, tuple(requests), verdicts, tuple(events), decision, record, publish)

    # --- parts ------------------------------------------------------------------------
    def _enter(self, phase: Phase, why: str, now: float, events: list[Event]) -> None:
        events.append(Event("phase", {"phase": phase.value, "previous": self.phase.value, "why": why}))
        self.phase, self.since = phase, now
        self._awaiting, self._next_try = None, -math.inf  # a new phase asks at once, an old answer is stale
        if phase == Phase.TAKING_OFF:
            self._takeoff_accepted = False
        self._anchor = None
        if phase == Phase.ASSEMBLING:  # offboard has just begun: the integrator's sum starts here
            self._shaper.reset()

    def _request(self, want: Want) -> Request:
        self._ids += 1
        return Request(self._ids, want)

    def _take_answers(self, inp: TickInputs, events: list[Event]) -> None:
        for a in inp.answers:
            if self._awaiting is None or a.id != self._awaiting[0]:
                continue  # a one-off request's, or one from a phase that has ended
            want = self._awaiting[1]
            self._awaiting, self._next_try = None, inp.now + RETRY_S
            if want.kind == "takeoff":
                self._takeoff_accepted = a.accepted
            if not a.accepted:
                events.append(Event("command", {"what": want.describe(), "result": a.said}))

    def _unassembled(self, neighbours: tuple[NeighbourState, ...]) -> tuple[int, ...]:
        """The other drones heard on their way up: assembling waits for them."""
        return tuple(sorted(n.drone_id for n in neighbours if n.starting))

    def _advance(
        self,
        now: float,
        v: VehicleState,
        at_goal: bool,
        unassembled: tuple[int, ...],
        events: list[Event],
        out: list[Request],
    ) -> None:
        step = advance(self.phase, self.since, now, v, self.settings, at_goal, self._takeoff_accepted, unassembled)
        if step.phase != self.phase:
            self._enter(step.phase, step.why, now, events)
            if step.once is not None:
                out.append(self._request(step.once))
        elif step.want is not None and self._awaiting is None and now >= self._next_try:
            request = self._request(step.want)
            self._awaiting = (request.id, step.want)
            out.append(request)

    def _operator(self, cmd: str, now: float, v: VehicleState, events: list[Event], out: list[Request]) -> Verdict:
        verdict = operator_verdict(cmd, self.phase, v.armed, v.airborne)
        if verdict.phase is not None and verdict.phase != self.phase:
            self._enter(verdict.phase, f"operator {cmd}: {verdict.why}", now, events)
        if verdict.request is not None:
            out.append(self._request(REQUEST_WANT[verdict.request]))
        return verdict

    def _points(self, now: float, v: VehicleState, position: np.ndarray) -> np.ndarray:
        """The range points the controller sees: the autopilot's fresh scan and the virtual walls."""
        s = self.settings
        scan = v.obstacle
        fresh = s.use_autopilot_scan and scan is not None and now - scan.at < SCAN_MAX_AGE_S
        points = scan.points(position) if fresh and scan is not None else np.zeros((0, 2))
        if s.virtual_edges is not None:
            d = ray_distances(position, VIRTUAL_RAYS, s.virtual_edges, s.setup.sensing_range)
            hit = np.isfinite(d)
            rays = np.column_stack([np.cos(VIRTUAL_RAYS[hit]), np.sin(VIRTUAL_RAYS[hit])])
            points = np.vstack([points, position[:2] + d[hit, None] * rays])
        return points

    def _decide(self, obs: Observation, events: list[Event]) -> tuple[Decision, float]:
        """The controller's decision and how long it took; if it raises or returns a velocity that is not
        three finite numbers, a braking command flagged as a fallback (never no command)."""
        t0 = self._stopwatch()
        try:
            decision = self.controller.decide(obs)
            velocity = np.asarray(decision.velocity, dtype=float)
            status = None if velocity.shape == (3,) and np.all(np.isfinite(velocity)) else "fallback-nonfinite"
        except Exception as exc:  # noqa: BLE001 - a controller bug must not take the vehicle's setpoints away
            events.append(Event("controller_error", {"error": f"{exc.__class__.__name__}: {exc}"}))
            status = "fallback-exception"
        elapsed = self._stopwatch() - t0
        if status is None:
            return decision, elapsed
        brake = Decision(np.zeros(3), obs.position[None, :].copy(), self.settings.setup.dt, "formation", 1.0, status)
        return brake, elapsed

    def _gap(self, obs: Observation) -> tuple[float, float] | None:
        """The narrowest passage width (the controllers' estimate, `control.width`) along the travel line as far
        as the drone senses, where the line runs between the two sides, and the width one drone needs: its body,
        and with the filter on its margin and sigma_k sigmas, on each side. The drone waits as soon as it sees a
        gap it cannot pass, while it is as far from it as it can be: on PX4 SIH with stock EKF2, a drone that held
        only once the gap was within its stopping distance stood in the funnel's narrow end, 0.38 m from a wall
        by its estimate, which was 0.6 m off, and touched the wall."""
        s = self.settings.setup
        env = self.settings.envelope
        stations = np.append(np.arange(0.0, s.sensing_range, GAP_STEP_M), s.sensing_range)
        ahead = narrowest_width(obs.position, obs.obstacle_points, s.u_ref, s.sensing_range, stations, straddle=True)
        if ahead is None:
            return None
        keep = s.radius + (env.obstacle_margin + env.sigma_k * obs.position_sigma if env is not None else 0.0)
        return ahead.width, 2.0 * keep

    def _position_sigma(self, v: VehicleState) -> float:
        """The autopilot's reported position sigma, or the one `[safety] position_sigma_m` says to count on."""
        env = self.settings.envelope
        if env is not None and env.assumed_sigma is not None:
            return env.assumed_sigma
        sigma = v.position_sigma
        return sigma if sigma is not None and math.isfinite(sigma) and sigma > 0.0 else 0.0

    def _goal_reached(self, position: np.ndarray, obs: Observation) -> bool:
        """Past the line, and either every neighbour is too or this drone is well clear of it."""
        s = self.settings
        u, line = s.setup.u_ref, s.goal_line
        mine = float(np.dot(position[:2], u))
        if mine < line:
            return False
        if mine >= line + s.goal_margin:
            return True
        return all(float(np.dot(n.position[:2], u)) >= line for n in obs.neighbours)
