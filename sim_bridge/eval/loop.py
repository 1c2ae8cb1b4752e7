"""The closed loop every evaluation plant flies: one `FlightCore` per drone, as the daemon runs it.

Per control tick (`dt` of the plant's time): each drone's `VehicleState` from the plant, its
range scan (`n_rays` beams ray-cast against the scenario, optional Gaussian noise), the states
its neighbours published `neighbour_delay` ticks earlier (the bus latency), then the core's
tick; its setpoint goes to the plant, its autopilot commands are carried out by the plant, its
record is kept. Each core sees its vehicle as the autopilot would report it at the scenario's
positioning grade (`sim_bridge.sim.estimate`: truth + a correlated error, and the sigma PX4
reports), as swarm-sim's vehicles report it; the scan, the goal and the stall watch, like the
plant's truth track, stay on the truth. So an evaluation flies the daemon's lifecycle, failsafes, controller fallbacks,
safety filter and command bounds, and its records are the flight log's.

The flight ends `goal_margin_s` after every drone passed the goal line ("goal"), when the
swarm stalled (`StallWatch`; "stalled"), `time_limit` s after the first drone entered the
mission ("time limit"), or when no drone reached the mission within `start_limit_s` ("no start").
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np

from companion.control.types import NeighbourState
from companion.flight.core import Answer, Event, FlightCore, TickInputs, TickRecord
from companion.flight.lifecycle import ON_THE_WAY_UP, Phase, Want
from companion.flight.state import ObstacleScan, VehicleState
from companion.geometry import polygon_edges
from companion.scenario import Scenario
from sim_bridge.scoring.metrics import ControllerTrace
from sim_bridge.sim.estimate import GRADES, EstimateError

STALL_WINDOW_S = 20.0  # simulated s; None turns the stall detector off
STALL_MARGIN_M = 0.5  # progress the rearmost drone must make within the window (v_ref 1 m/s covers 20 m)
START_LIMIT_S = 60.0  # arm, take off and enter offboard within this, or the flight did not start


class Plant(Protocol):
    """N simulated vehicles with their autopilots, on the loop's clock."""

    def vehicle(self, i: int, now: float) -> VehicleState:
        """Vehicle i as its autopilot reports it (no range scan: the loop casts that)."""
        ...

    def carry_out(self, i: int, want: Want, now: float) -> Answer:
        """Vehicle i's autopilot answers a command (the answer's id is the loop's to set)."""
        ...

    def setpoints(self, commands: list[np.ndarray | None], now: float) -> None:
        """This tick's velocity setpoints, one per vehicle (None: none sent)."""
        ...

    def run_until(self, t: float) -> None:
        """Fly to time t, recording the truth."""
        ...


class StallWatch:
    """Says when a swarm stopped advancing: its rearmost drone (the one the goal waits for)
    gained less than `margin_m` along u_ref over the last `window_s`.

    Net progress over a sliding window, so a swarm that backs off and comes forward again
    within the window (a shrink, a queue at a choke) is not cut short. At 1 m/s a flight
    that would succeed covers the margin in half a second, so the defaults (0.5 m in 20 s)
    only end swarms that are stuck. Fed every control tick; window_s None never stalls.
    """

    def __init__(self, u_ref: np.ndarray, window_s: float | None = STALL_WINDOW_S, margin_m: float = STALL_MARGIN_M):
        self.u_ref, self.window_s, self.margin_m = np.asarray(u_ref, dtype=float), window_s, margin_m
        self._past: deque[tuple[float, float]] = deque()  # (t, rearmost progress), the oldest at or before t - window

    def stalled(self, t: float, positions: np.ndarray) -> bool:
        if self.window_s is None:
            return False
        rear = float((positions[:, :2] @ self.u_ref).min())
        self._past.append((t, rear))
        while len(self._past) > 1 and self._past[1][0] <= t - self.window_s + 1e-9:
            self._past.popleft()
        t_old, rear_old = self._past[0]
        return t_old <= t - self.window_s + 1e-9 and rear - rear_old < self.margin_m


def cast_rays(
    origins: np.ndarray, angles: np.ndarray, edges: tuple[np.ndarray, np.ndarray], max_range: float
) -> np.ndarray:
    """(N, R) range from each of N origins along each ENU angle to the first edge; inf beyond max_range.

    `companion.geometry.ray_distances` for all drones in one numpy pass (the loop's hot
    part), the same segment-intersection formula.
    """
    a, b = edges
    out = np.full((len(origins), len(angles)), np.inf)
    if len(a) == 0:
        return out
    d = np.column_stack([np.cos(angles), np.sin(angles)])  # (R, 2)
    e = b - a  # (E, 2)
    w = a[None, :, :] - origins[:, None, :2]  # (N, E, 2)
    den = d[:, None, 0] * e[None, :, 1] - d[:, None, 1] * e[None, :, 0]  # (R, E)
    ok = np.abs(den) > 1e-12
    inv = np.where(ok, 1.0 / np.where(ok, den, 1.0), 0.0)
    we = w[..., 0] * e[None, :, 1] - w[..., 1] * e[None, :, 0]  # (N, E)
    t = we[:, None, :] * inv[None]  # (N, R, E)
    s = (w[:, None, :, 0] * d[None, :, None, 1] - w[:, None, :, 1] * d[None, :, None, 0]) * inv[None]
    hit = ok[None] & (t >= 0.0) & (s >= 0.0) & (s <= 1.0)
    t = np.where(hit, t, np.inf).min(axis=2)
    return np.where(t <= max_range, t, out)


@dataclass
class SwarmRun:
    """The loop's log: `records[k][i]` drone i's record at tick k (every drone has a position every tick)."""

    t: np.ndarray  # (K,) tick times
    records: list[list[TickRecord]]
    events: list[list[Event]]  # per drone, the lifecycle events and failures in order
    mission_start: float | None  # when the first drone entered the mission
    done: bool  # every drone passed the goal line
    ended: str  # "goal", "stalled", "time limit" or "no start"

    def traces(self) -> list[ControllerTrace]:
        """Each drone's controller trace for the scoring, from its records."""
        out = []
        for i in range(len(self.records[0]) if self.records else 0):
            rows = [row[i] for row in self.records]
            d_ref = next((r.diag["d_ref"] for r in rows if "d_ref" in r.diag), None)
            kappa = np.array([r.kappa for r in rows])
            tailgating = np.array([r.ctl_mode == "tailgating" for r in rows])
            solve = np.array([r.solve_ms for r in rows])
            filtered = np.array([r.filter is not None for r in rows])
            out.append(ControllerTrace(self.t, kappa, tailgating, d_ref, solve, filtered))
        return out


def reported(truth: VehicleState, error: EstimateError) -> VehicleState:
    """The vehicle as its autopilot reports it: its estimate, and the accuracy it claims."""
    if truth.position is None:
        return truth
    return replace(
        truth,
        position=truth.position + error.position,
        velocity=truth.velocity + error.velocity,
        position_sigma=error.grade.reported.sigma_h,
    )


def estimate_errors(scenario: Scenario, n: int) -> list[EstimateError]:
    """The n vehicles' estimate errors at the scenario's grade, vehicle i seeded (swarm.seed, i) as swarm-sim's."""
    grade = GRADES[scenario.positioning.grade]
    return [EstimateError(grade, (scenario.swarm.seed, i)) for i in range(n)]


def fly_loop(
    scenario: Scenario,
    cores: list[FlightCore],
    plant: Plant,
    dt: float,
    *,
    n_rays: int = 72,
    range_noise: float = 0.0,
    rng: np.random.Generator | None = None,
    neighbour_delay: int = 1,
    time_limit: float,
    goal_margin_s: float = 0.5,
    stall: StallWatch,
    start_limit_s: float = START_LIMIT_S,
    errors: list[EstimateError] | None = None,
) -> SwarmRun:
    """Fly until the flight ends (see the module docstring); the plant keeps its own truth. `errors`: the
    vehicles' estimate errors, when the plant's autopilots fly on them too (default: `estimate_errors`)."""
    n = len(cores)
    u_ref, goal = scenario.mission.u_ref, scenario.mission.goal_line
    edges = polygon_edges(scenario.polygons())
    angles = np.linspace(0.0, 2.0 * np.pi, n_rays, endpoint=False)
    sensing = scenario.vehicle.sensing_range
    answers: list[list[Answer]] = [[] for _ in range(n)]
    published: deque[list[NeighbourState]] = deque()  # the last neighbour_delay ticks' states, oldest first
    times: list[float] = []
    records: list[list[TickRecord]] = []
    events: list[list[Event]] = [[] for _ in range(n)]
    mission_start: float | None = None
    crossed: float | None = None
    errors = estimate_errors(scenario, n) if errors is None else errors
    k = 0
    while True:
        now = k * dt
        truth = [plant.vehicle(i, now) for i in range(n)]
        pos = np.array([s.position if s.position is not None else np.full(3, np.nan) for s in truth])
        states = [reported(s, e) for s, e in zip(truth, errors, strict=True)]
        ranges = cast_rays(pos, angles, edges, sensing)
        if range_noise > 0.0 and rng is not None:
            ranges = ranges + rng.normal(0.0, range_noise, ranges.shape)
        seen = published[0] if len(published) == neighbour_delay else []
        row: list[TickRecord] = []
        now_states: list[NeighbourState] = []
        commands: list[np.ndarray | None] = []
        for i, core in enumerate(cores):
            hit = np.isfinite(ranges[i])
            scan = ObstacleScan(angles[hit], ranges[i, hit], now)
            inp = TickInputs(
                now=now,
                t=now,
                vehicle=replace(states[i], obstacle=scan),
                neighbours=tuple(s for s in seen if s.drone_id != i),
                answers=tuple(answers[i]),
            )
            answers[i] = []
            tick = core.tick(inp)
            events[i].extend(tick.events)
            for request in tick.requests:
                a = plant.carry_out(i, request.want, now)
                answers[i].append(Answer(request.id, a.accepted, a.said))
            commands.append(tick.command)
            if tick.record is None or tick.decision is None:
                raise RuntimeError(f"drone {i} has no position in the plant")
            row.append(tick.record)
            if tick.publish:
                d, r = tick.decision, tick.record
                flying = core.phase == Phase.MISSION  # as the bus's IN_MISSION health bit says it
                now_states.append(
                    NeighbourState(
                        i,
                        now,
                        r.p,
                        r.v,
                        d.mode,
                        d.kappa,
                        d.trajectory,
                        d.trajectory_dt,
                        flying,
                        core.phase in ON_THE_WAY_UP,
                        core.phase == Phase.WAITING,
                    )
                )
        published.append(now_states)
        if len(published) > neighbour_delay:
            published.popleft()
        times.append(now)
        records.append(row)
        if mission_start is None and any(c.phase == Phase.MISSION for c in cores):
            mission_start = now
        if crossed is None and mission_start is not None and np.all(pos[:, :2] @ u_ref >= goal):
            crossed = now
        ended = _ended(now, pos, crossed, mission_start, time_limit, goal_margin_s, stall, start_limit_s)
        if ended is not None:
            return SwarmRun(np.array(times), records, events, mission_start, crossed is not None, ended)
        plant.setpoints(commands, now)
        k += 1
        plant.run_until(k * dt)
        for e in errors:
            e.step(dt)


def _ended(
    now: float,
    pos: np.ndarray,
    crossed: float | None,
    mission_start: float | None,
    time_limit: float,
    goal_margin_s: float,
    stall: StallWatch,
    start_limit_s: float,
) -> str | None:
    """Why the flight ends at this tick, or None."""
    if mission_start is None:
        return "no start" if now >= start_limit_s - 1e-9 else None
    if crossed is not None and now - crossed >= goal_margin_s - 1e-9:
        return "goal"
    if crossed is None and stall.stalled(now - mission_start, pos):
        return "stalled"
    if now - mission_start >= time_limit - 1e-9:
        return "goal" if crossed is not None else "time limit"
    return None
