"""In-process closed loop: N controllers, a point-mass plant and a ray-cast lidar, no sockets.

For tests and benchmarks: the same controllers (by registry name) and the same scoring
(`sim_bridge.scoring.metrics.score`) as the multi-process SIL, at a fraction of its cost.

- Plant: per drone a double integrator whose velocity tracks the commanded velocity
  first-order (time constant `tau`, horizontal / vertical acceleration bounded: roughly
  what the simulator's JSBSim vehicle under its PX4-like velocity loop does), integrated in
  `substeps` per control period; `tau = 0` is the ideal plant (velocity = command at once,
  no acceleration bound).
- Control at 1/dt (10 Hz): every drone decides from its own true state, the range points
  of `n_rays` beams ray-cast against the scenario (optional Gaussian range noise), and
  the NeighbourStates its neighbours built from their Decisions `neighbour_delay` ticks
  earlier (the bus latency). Commands can take effect `command_delay` ticks late.
- With `safety` (a SafetyEnvelope), every command passes the daemon's safety filter
  (companion.safety) before the plant, as in the SIL; `Flight.filtered` says when it acted.
- Stops `goal_margin_s` after every drone passed the goal line ("goal"), when the swarm
  has stalled (`StallWatch`: the rearmost drone advanced less than `stall_margin_m` along
  u_ref in the last `stall_window_s`; "stalled"), or at `time_limit` ("time limit").
  `Flight.ended` says which. A stall ends the flight as not reaching the goal: a grid's
  failed flights cost seconds instead of the whole timeout.
- Deterministic for a given seed: `seed` sets the scenario's start positions
  (swarm.seed) and the range-noise generator.

    flight = fly(load_scenario(path), "erc", seed=3)
    flight.metrics()                 # the SIL's metrics dict
    flight.open_field_formation_error()
"""

from __future__ import annotations

import argparse
import math
import os
import time
from collections import deque
from dataclasses import dataclass, field
from multiprocessing import get_context

import numpy as np

from companion.control.references import swarm_references
from companion.control.registry import make_controller
from companion.control.types import ControllerSetup, Decision, NeighbourState, Observation, controller_setup
from companion.geometry import polygon_edges
from companion.safety.filter import SafetyEnvelope, SafetyFilter
from companion.scenario import Scenario, load_scenario
from sim_bridge.scoring.metrics import (
    STEADY_REFORM_S,
    STEADY_SETTLE_S,
    ControllerTrace,
    mission_window,
    obstacle_clearance,
    pair_distances,
    score,
)
from sim_bridge.scoring.truth import TruthTrack

PLANT_TAU = 0.3  # s, velocity tracking time constant of the lagged plant
PLANT_MAX_ACCEL_XY = 3.0  # m/s^2
PLANT_MAX_ACCEL_Z = 4.0
STALL_WINDOW_S = 20.0  # simulated s; None in fly() turns the stall detector off
STALL_MARGIN_M = 0.5  # progress the rearmost drone must make within the window (v_ref 1 m/s covers 20 m)


def with_seed(scenario: Scenario, seed: int) -> Scenario:
    """The scenario with another swarm.seed (another random start)."""
    return scenario.model_copy(update={"swarm": scenario.swarm.model_copy(update={"seed": seed})})


def setups_for(scenario: Scenario, dt: float = 0.1) -> list[ControllerSetup]:
    n = scenario.swarm.drones
    return [
        controller_setup(i, n, scenario.mission, scenario.planned_formation(), scenario.vehicle, dt) for i in range(n)
    ]


def cast_rays(
    origins: np.ndarray, angles: np.ndarray, edges: tuple[np.ndarray, np.ndarray], max_range: float
) -> np.ndarray:
    """(N, R) range from each of N origins along each ENU angle to the first edge; inf beyond max_range.

    `companion.geometry.ray_distances` for all drones in one numpy pass (the harness'
    hot loop), the same segment-intersection formula.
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
class Flight:
    """One closed-loop flight. Per-tick arrays are indexed [tick, drone]; `track` is sampled every substep."""

    scenario: Scenario
    controller: str
    track: TruthTrack  # ground truth, mode "offboard" throughout
    traces: list[ControllerTrace]  # per drone, from its Decisions
    t: np.ndarray  # (K,) tick times
    positions: np.ndarray  # (K, N, 3) true positions the decisions were made from
    velocities: np.ndarray  # (K, N, 3)
    modes: np.ndarray  # (K, N) str
    kappas: np.ndarray  # (K, N)
    widths: np.ndarray  # (K, N) diagnostics["width"], NaN when the controller had none
    solve_times: np.ndarray  # (K, N) s
    statuses: np.ndarray  # (K, N) str
    commands: np.ndarray  # (K, N, 3) what reached the plant (after the safety filter, if one ran)
    filtered: np.ndarray  # (K, N) bool: the safety filter changed the controller's command
    done: bool  # every drone passed the goal line
    ended: str  # why the flight stopped: "goal", "stalled" or "time limit"
    wall_time_s: float = 0.0
    _metrics: dict | None = field(default=None, repr=False)

    def metrics(self) -> dict:
        """The SIL's metrics for this flight (one scoring implementation), computed once."""
        if self._metrics is None:
            dt = float(self.t[1] - self.t[0]) if len(self.t) > 1 else 0.1
            self._metrics = score(self.track, self.scenario, self.controller, list(self.traces), tau=dt)
        return self._metrics

    # cheap single metrics, same definitions as the scoring (its formation error is the slow part)
    def min_separation(self) -> float:
        """Smallest centre distance of any pair over the whole track, m."""
        return float(pair_distances(self.track.position).min())

    def min_clearance(self) -> float:
        """Smallest body-to-wall clearance (centre distance minus r, negative inside a wall), m."""
        return float(obstacle_clearance(self.track.position, self.scenario).min())

    def travel_time(self) -> float:
        """Seconds from the start of the mission to every drone past the goal line; inf if not reached."""
        a, b, reached = mission_window(self.track, self.scenario)
        return float(self.track.t[b] - self.track.t[a]) if reached else math.inf

    def open_field_mask(self, settle_s: float = STEADY_SETTLE_S, reform_s: float = STEADY_REFORM_S) -> np.ndarray:
        """(K,) ticks in the open after form-up, before the goal: the scoring's steady samples, in no passage.

        Open: every drone in formation mode with kappa == 1 and none with a width
        estimate (nothing on both sides ahead; a controller that never reports "width"
        leaves mode and kappa to decide). Form-up, skipped: the first `settle_s` seconds
        (from the random start) and the first `reform_s` seconds after the last drone
        left single file (the formation is re-assembled from a line, as at the start: a
        5-drone file at d_ref = 1 m closes up at v_max - v_ref = 0.5 m/s in about 4 s).
        After a shrink the shape only rescales, so those ticks count at once. Fixed
        times rather than "until the error first drops below x", so a swarm that never
        forms up is not excused. Ticks after every drone passed the goal line are
        dropped (as the scoring's mission window does).
        """
        along = self.positions[..., :2] @ self.scenario.mission.u_ref
        before_goal = ~np.all(along >= self.scenario.mission.goal_line, axis=1)
        full = np.abs(self.kappas - 1.0) < 1e-9
        open_ = np.all((self.modes == "formation") & full & np.isnan(self.widths), axis=1)
        in_file = np.any(self.modes == "tailgating", axis=1)
        last_file = np.maximum.accumulate(np.where(in_file, self.t, -np.inf))
        reformed = self.t - last_file >= reform_s
        return open_ & reformed & (self.t >= settle_s) & before_goal

    def formation_errors(self) -> np.ndarray:
        """(K, N) |p_i - p*_i| with the full (kappa = 1) formation reference of references.swarm_references."""
        sc = self.scenario
        offsets, u_ref = sc.offsets(), sc.mission.u_ref
        return np.array(
            [np.linalg.norm(p[:, :2] - swarm_references(p, offsets, u_ref), axis=1) for p in self.positions]
        )

    def open_field_formation_error(self, settle_s: float = STEADY_SETTLE_S, reform_s: float = STEADY_REFORM_S) -> float:
        """Mean of |p_i - p*_i| over all drones and `open_field_mask` ticks; NaN when there are none."""
        mask = self.open_field_mask(settle_s, reform_s)
        return float(self.formation_errors()[mask].mean()) if mask.any() else math.nan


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


def _state(i: int, t: float, p: np.ndarray, v: np.ndarray, d: Decision) -> NeighbourState:
    return NeighbourState(i, t, p, v, d.mode, d.kappa, d.trajectory, d.trajectory_dt)


def fly(
    scenario: Scenario,
    controller: str = "erc",
    params: dict | None = None,
    *,
    seed: int | None = None,
    dt: float = 0.1,
    tau: float = PLANT_TAU,
    max_accel: float = PLANT_MAX_ACCEL_XY,
    max_accel_z: float = PLANT_MAX_ACCEL_Z,
    substeps: int = 5,
    n_rays: int = 72,
    range_noise: float = 0.0,
    neighbour_delay: int = 1,
    command_delay: int = 0,
    time_limit: float | None = None,
    goal_margin_s: float = 0.5,
    stall_window_s: float | None = STALL_WINDOW_S,
    stall_margin_m: float = STALL_MARGIN_M,
    safety: SafetyEnvelope | None = None,
) -> Flight:
    """Fly `scenario` with one `controller` (registry name, params) per drone; see the module docstring."""
    if neighbour_delay < 1 or command_delay < 0 or substeps < 1 or dt <= 0.0:
        raise ValueError("need neighbour_delay >= 1, command_delay >= 0, substeps >= 1, dt > 0")
    wall0 = time.perf_counter()
    if seed is not None:
        scenario = with_seed(scenario, seed)
    rng = np.random.default_rng(scenario.swarm.seed)
    ctrls = [make_controller(controller, s, params) for s in setups_for(scenario, dt)]
    n = len(ctrls)
    u_ref, goal = scenario.mission.u_ref, scenario.mission.goal_line
    edges = polygon_edges(scenario.polygons())
    angles = np.linspace(0.0, 2.0 * np.pi, n_rays, endpoint=False)
    dirs = np.column_stack([np.cos(angles), np.sin(angles)])
    sensing = scenario.vehicle.sensing_range
    h = dt / substeps

    pos = np.column_stack([scenario.start_positions(), np.full(n, scenario.mission.altitude)])
    vel = np.zeros((n, 3))
    limit = scenario.mission.timeout_s if time_limit is None else time_limit
    ticks = int(round(limit / dt)) + 1
    margin_ticks = int(math.ceil(goal_margin_s / dt))

    # preallocated logs; trimmed to the flown length at the end
    samples_p = np.empty((ticks * substeps + 1, n, 3))
    samples_v = np.empty_like(samples_p)
    samples_p[0], samples_v[0] = pos, vel
    tick_p, tick_v = np.empty((ticks, n, 3)), np.empty((ticks, n, 3))
    cmds_log = np.zeros((ticks, n, 3))
    filtered = np.zeros((ticks, n), dtype=bool)
    guard = SafetyFilter(safety) if safety is not None else None
    kappas, widths, solve = np.empty((ticks, n)), np.full((ticks, n), np.nan), np.empty((ticks, n))
    modes = np.empty((ticks, n), dtype=object)
    statuses = np.empty((ticks, n), dtype=object)
    d_ref: list[float | None] = [None] * n

    published: list[list[NeighbourState]] = []  # the last neighbour_delay ticks' states, oldest first
    pending: list[np.ndarray] = []  # commands not yet applied
    crossed_at: int | None = None
    stall = StallWatch(u_ref, stall_window_s, stall_margin_m)
    ended = "time limit"
    k = 0
    for k in range(ticks):
        t = k * dt
        seen = published[0] if len(published) == neighbour_delay else []
        ranges = cast_rays(pos, angles, edges, sensing)
        if range_noise > 0.0:
            ranges = ranges + rng.normal(0.0, range_noise, ranges.shape)
        now: list[NeighbourState] = []
        cmds = np.zeros((n, 3))
        for i, ctrl in enumerate(ctrls):
            hit = np.isfinite(ranges[i])
            pts = pos[i, :2] + ranges[i, hit, None] * dirs[hit]
            p_i, v_i = pos[i].copy(), vel[i].copy()
            obs = Observation(t, p_i, v_i, tuple(s for s in seen if s.drone_id != i), pts)
            dec = ctrl.decide(obs)
            cmds[i] = dec.velocity
            if guard is not None:
                kept = guard.apply(obs, dec.velocity)
                cmds[i], filtered[k, i] = kept.velocity, kept.intervened
            now.append(_state(i, t, p_i, v_i, dec))
            modes[k, i], kappas[k, i], statuses[k, i], solve[k, i] = dec.mode, dec.kappa, dec.status, dec.solve_time_s
            w = dec.diagnostics.get("width")
            if w is not None and w >= 0.0:
                widths[k, i] = w
            if d_ref[i] is None:
                d_ref[i] = dec.diagnostics.get("d_ref")
        published.append(now)
        if len(published) > neighbour_delay:
            published.pop(0)
        tick_p[k], tick_v[k], cmds_log[k] = pos, vel, cmds

        if crossed_at is None and np.all(pos[:, :2] @ u_ref >= goal):
            crossed_at = k
        if crossed_at is not None and k - crossed_at >= margin_ticks:
            ended = "goal"
            break
        if crossed_at is None and stall.stalled(t, pos):
            ended = "stalled"
            break
        if k == ticks - 1:
            ended = "goal" if crossed_at is not None else "time limit"
            break
        pending.append(cmds)
        applied = pending.pop(0) if len(pending) > command_delay else np.zeros((n, 3))
        base = k * substeps
        for j in range(1, substeps + 1):
            pos, vel = plant_step(pos, vel, applied, h, tau, max_accel, max_accel_z)
            samples_p[base + j], samples_v[base + j] = pos, vel
    K = k + 1
    S = (K - 1) * substeps + 1
    t_samples = np.arange(S) * h
    track = TruthTrack(
        t=t_samples,
        position=samples_p[:S],
        velocity=samples_v[:S],
        mode=np.full((S, n), "offboard", dtype=object),
        armed=np.ones((S, n), dtype=bool),
    )
    t_ticks = np.arange(K) * dt
    traces = [
        ControllerTrace(t_ticks, kappas[:K, i].copy(), modes[:K, i] == "tailgating", d_ref[i], solve[:K, i] * 1e3)
        for i in range(n)
    ]
    return Flight(
        scenario=scenario,
        controller=controller,
        track=track,
        traces=traces,
        t=t_ticks,
        positions=tick_p[:K],
        velocities=tick_v[:K],
        modes=modes[:K].astype(str),
        kappas=kappas[:K],
        widths=widths[:K],
        solve_times=solve[:K],
        statuses=statuses[:K].astype(str),
        commands=cmds_log[:K],
        filtered=filtered[:K],
        done=crossed_at is not None,
        ended=ended,
        wall_time_s=time.perf_counter() - wall0,
    )


def plant_step(
    pos: np.ndarray, vel: np.ndarray, cmd: np.ndarray, h: float, tau: float, a_xy: float, a_z: float
) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) positions and velocities after h s tracking `cmd` (constant acceleration over h)."""
    if tau <= 0.0:
        return pos + cmd * h, cmd.copy()
    acc = (cmd - vel) / tau
    norm = np.hypot(acc[:, 0], acc[:, 1])
    scale = np.where(norm > a_xy, a_xy / np.maximum(norm, 1e-12), 1.0)
    acc[:, :2] *= scale[:, None]
    acc[:, 2] = np.clip(acc[:, 2], -a_z, a_z)
    return pos + vel * h + 0.5 * acc * h * h, vel + acc * h


def _fly_job(job: tuple[Scenario, str, dict | None, int, dict]) -> Flight:
    scenario, controller, params, seed, kwargs = job
    flight = fly(scenario, controller, params, seed=seed, **kwargs)
    flight.metrics()  # scored in the worker, in parallel
    return flight


def _single_thread() -> None:
    """Pool workers share 2 cores: no BLAS/OpenMP thread pools on top of the processes."""
    try:
        from threadpoolctl import threadpool_limits

        threadpool_limits(1)
    except ImportError:  # pragma: no cover - sklearn brings threadpoolctl
        pass


def fly_many(
    scenario: Scenario,
    controller: str,
    seeds: list[int],
    params: dict | None = None,
    workers: int | None = None,
    **kwargs,
) -> list[Flight]:
    """One flight per seed (in seed order), in a process pool of `workers` (default: min(2, cpus))."""
    jobs = [(scenario, controller, params, s, kwargs) for s in seeds]
    workers = min(2, os.cpu_count() or 1) if workers is None else workers
    if workers <= 1 or len(jobs) <= 1:
        return [_fly_job(j) for j in jobs]
    # spawn: the parent may hold threads (a Zenoh session in a test run) that fork would copy
    # mid-lock; the pool's exit terminates the workers, so a timeout or Ctrl-C stops them at once
    with get_context("spawn").Pool(workers, initializer=_single_thread) as pool:
        return pool.map(_fly_job, jobs, chunksize=1)


# -- command line ----------------------------------------------------------------------------


def _seeds(text: str) -> list[int]:
    """'1-10' or '1,4,7' or '3'."""
    out: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        out.extend(range(int(lo), int(hi or lo) + 1))
    return out


def _fmt(v) -> str:
    return "-" if v is None else f"{v:.3f}" if isinstance(v, float) else str(v)


LINE_KEYS = (
    "success",
    "collisions",
    "min_separation_m",
    "min_obstacle_clearance_m",
    "travel_time_s",
    "mean_order",
    "mean_speed_mps",
    "mean_formation_error_m",
    "acceleration_cost",
)


def main(argv: list[str] | None = None) -> None:
    """One line of metrics per seed, then a summary; exit 0 when every flight succeeded."""
    import json

    from companion.control.registry import CONTROLLERS
    from companion.errors import UserError, run_cli
    from companion.scenario import resolve_scenario

    ap = argparse.ArgumentParser(prog="python -m sim_bridge.eval.harness", description=__doc__.split("\n")[0])
    ap.add_argument("scenario", help="scenario file or bundled scenario name")
    ap.add_argument("--controller", default="erc", help=f"registry name ({', '.join(CONTROLLERS)})")
    ap.add_argument("--params", default="{}", help="controller parameters as JSON")
    ap.add_argument("--seeds", default="1", help="swarm seeds: 1-10, 1,4,7 or 3")
    ap.add_argument("--workers", type=int, default=None, help="processes (default 2)")
    ap.add_argument("--neighbour-delay", type=int, default=1, help="ticks")
    ap.add_argument("--command-delay", type=int, default=0, help="ticks")
    ap.add_argument("--range-noise", type=float, default=0.0, help="lidar noise sigma, m")
    ap.add_argument("--time-limit", type=float, default=None, help="simulated s (default: the scenario's timeout)")
    args = ap.parse_args(argv)

    def run() -> int:
        scenario = load_scenario(resolve_scenario(args.scenario))
        try:
            seeds, params = _seeds(args.seeds), json.loads(args.params)
        except ValueError as exc:
            raise UserError(f"--seeds/--params: {exc}") from None
        if args.controller not in CONTROLLERS:
            raise UserError(f"--controller {args.controller!r}: unknown; allowed: {', '.join(CONTROLLERS)}")
        flights = fly_many(
            scenario,
            args.controller,
            seeds,
            params,
            args.workers,
            neighbour_delay=args.neighbour_delay,
            command_delay=args.command_delay,
            range_noise=args.range_noise,
            time_limit=args.time_limit,
        )
        rows = []
        for seed, f in zip(seeds, flights, strict=True):
            m = f.metrics()
            m["open_field_formation_error_m"] = _nan_none(f.open_field_formation_error())
            m["solve_ms_p50"] = float(np.median(f.solve_times) * 1e3)
            rows.append(m)
            cells = " ".join(f"{k}={_fmt(m[k])}" for k in (*LINE_KEYS, "open_field_formation_error_m", "solve_ms_p50"))
            print(f"seed={seed} {cells} ended={f.ended.replace(' ', '_')} wall_s={f.wall_time_s:.1f}", flush=True)
        ok = sum(bool(m["success"]) for m in rows)
        means = {k: _mean([m[k] for m in rows]) for k in LINE_KEYS[2:] + ("open_field_formation_error_m",)}
        print(
            f"summary {scenario.name} {args.controller}: success {ok}/{len(rows)} "
            + " ".join(f"{k}={_fmt(v)}" for k, v in means.items())
            + f" min_separation_worst={_fmt(min((m['min_separation_m'] or math.inf) for m in rows))}"
        )
        return 0 if ok == len(rows) else 1

    run_cli(run)


def _nan_none(v: float) -> float | None:
    return None if not math.isfinite(v) else v


def _mean(values: list) -> float | None:
    vals = [v for v in values if isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)]
    return float(np.mean(vals)) if vals else None


if __name__ == "__main__":
    main()
