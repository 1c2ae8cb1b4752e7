"""In-process closed loop: N drones' flight cores, a point-mass plant and a ray-cast lidar, no sockets.

For tests and benchmarks: the same flight core as the daemon (`companion.flight.core`: controller
by registry name, its fallbacks, failsafes, safety filter, command bounds), driven by the
evaluation loop (`sim_bridge.eval.loop`), and the same scoring (`sim_bridge.scoring.metrics.score`)
as the multi-process SIL, at a fraction of its cost.

- Plant: per drone a point mass flown by the identified response of PX4's velocity loop
  (`companion.control.response`: PX4 v1.16's PID gains against SIH's linear drag, the
  integrator state per axis, its delay; the vertical axis with MPC_Z_VEL_*_ACC; the PID on the
  velocity the vehicle reports, its estimate, as PX4's closes on its EKF's), horizontal /
  vertical acceleration bounded, integrated in `substeps` per control period; `response =
  None` is the ideal plant (velocity = command at once, no acceleration bound). The drones start
  in the air, in the mission; a drone its core hands to the autopilot (a failsafe, the goal's
  hold) holds the estimated position it was handed over at, as PX4's Hold does (MPC_XY_P,
  MPC_Z_P on its estimate). A velocity-zero hold would be no hold: with its velocity loop closed
  on an estimate whose velocity is off, the truth random-walks away (gps-stock: 2.4 m into a
  wall within a minute of a narrow-gap hold).
- Control at 1/dt (10 Hz), as `sim_bridge.eval.loop` describes; commands can take effect
  `command_delay` ticks late. The cores time their decisions in the thread's CPU time, as PRC
  times its solves: in simulated time a decision the OS preempted overran nothing (on the wall
  clock, an eval beside a test run braked passage 2's drones by the overrun failsafe until they
  held: 3 flights of 10 stalled that fly to the goal on a quiet machine).
- `safety`: the drones' `[safety]` section (default: a SIL drone's, the safety filter on);
  `Flight.filtered` says when the filter changed a command.
- Stops as the loop says; `Flight.ended` says why. A stall ends the flight as not reaching
  the goal: a grid's failed flights cost seconds instead of the whole timeout.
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
from dataclasses import dataclass, field, replace
from multiprocessing import get_context

import numpy as np

from companion.control.references import swarm_references
from companion.control.registry import make_controller
from companion.control.response import IMMEDIATE, PX4_DEFAULT, VelocityResponse
from companion.control.types import ControllerSetup, controller_setup
from companion.flight.core import Answer, FlightCore
from companion.flight.lifecycle import Phase, Want
from companion.flight.settings import FlightSection, FlightSettings, SafetySection, flight_settings
from companion.flight.state import FlightMode, VehicleState
from companion.scenario import Scenario, load_scenario
from sim_bridge.eval.loop import STALL_MARGIN_M, STALL_WINDOW_S, StallWatch, SwarmRun, estimate_errors, fly_loop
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
from sim_bridge.sim.estimate import EstimateError
from sim_bridge.sim.params import Params

PLANT_RESPONSE = PX4_DEFAULT  # the lagged plant's horizontal axes
HOLD = Params()  # PX4's defaults for its position hold (MPC_XY_P, MPC_Z_P, MPC_XY_CRUISE)
PLANT_RESPONSE_Z = VelocityResponse(kp=4.0, ki=2.0, kd=0.0)  # MPC_Z_VEL_P_ACC / _I_ / _D_ on SIH's drag
PLANT_MAX_ACCEL_XY = 3.0  # m/s^2
PLANT_MAX_ACCEL_Z = 4.0


def with_seed(scenario: Scenario, seed: int) -> Scenario:
    """The scenario with another swarm.seed (another random start)."""
    return scenario.model_copy(update={"swarm": scenario.swarm.model_copy(update={"seed": seed})})


def setups_for(scenario: Scenario, dt: float = 0.1, ideal: bool = False) -> list[ControllerSetup]:
    """Every drone's setup; `ideal`: for the ideal plant, whose vehicles answer a setpoint at once, so the core
    shapes nothing for PX4's integrator and drag (shaped, the ideal plant flew 2-3 times the command)."""
    n = scenario.swarm.drones
    setups = [
        controller_setup(i, n, scenario.mission, scenario.planned_formation(), scenario.vehicle, dt) for i in range(n)
    ]
    return [replace(s, response=IMMEDIATE) for s in setups] if ideal else setups


@dataclass
class Flight:
    """One closed-loop flight. Per-tick arrays are indexed [tick, drone]; `track` is sampled every substep."""

    scenario: Scenario
    controller: str
    track: TruthTrack  # ground truth, mode "offboard" throughout
    traces: list[ControllerTrace]  # per drone, from its Decisions
    t: np.ndarray  # (K,) tick times
    positions: np.ndarray  # (K, N, 3) the positions the decisions were made from (the autopilot's estimate)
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
    run: SwarmRun  # every drone's tick records and events, as its flight log would have them
    wall_time_s: float = 0.0
    _metrics: dict | None = field(default=None, repr=False)

    @classmethod
    def of(cls, scenario: Scenario, controller: str, track: TruthTrack, run: SwarmRun, wall_s: float) -> Flight:
        """The flight's per-tick arrays, from the drones' tick records."""
        recs = run.records

        def grid(get, dtype=float) -> np.ndarray:
            return np.array([[get(r) for r in row] for row in recs], dtype=dtype)

        def width(r) -> float:
            w = r.diag.get("width")
            return float(w) if w is not None and w >= 0.0 else math.nan

        return cls(
            scenario=scenario,
            controller=controller,
            track=track,
            traces=run.traces(),
            t=run.t,
            positions=grid(lambda r: r.p),
            velocities=grid(lambda r: r.v),
            modes=grid(lambda r: r.ctl_mode, str),
            kappas=grid(lambda r: r.kappa),
            widths=grid(width),
            solve_times=grid(lambda r: r.solve_ms * 1e-3),
            statuses=grid(lambda r: r.status, str),
            commands=grid(lambda r: r.cmd if r.cmd is not None else np.zeros(3)),
            filtered=grid(lambda r: r.filter is not None, bool),
            done=run.done,
            ended=run.ended,
            run=run,
            wall_time_s=wall_s,
        )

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


def eval_settings(scenario: Scenario, setup: ControllerSetup, safety: SafetySection | None = None) -> FlightSettings:
    """A drone's flight settings in an evaluation: a SIL drone's (the `[flight]` and `[safety]` defaults, the
    safety filter on unless `safety` turns it off), flying at once (autostart)."""
    return flight_settings(setup, scenario.mission.goal_line, FlightSection(autostart=True), safety or SafetySection())


@dataclass
class Plant:
    """The point masses' state: (N, 3) position, velocity and the velocity loop's integrator (m/s^2)."""

    pos: np.ndarray
    vel: np.ndarray
    integ: np.ndarray


class PointMasses:
    """The harness' plant: N point masses (see the module docstring) with an autopilot each that flies
    offboard setpoints and, in any other mode (a failsafe's hold or land, the goal's hold), holds position."""

    def __init__(
        self,
        start: np.ndarray,
        dt: float,
        response: VelocityResponse | None,
        a_xy: float,
        a_z: float,
        substeps: int,
        delay: int,
        errors: list[EstimateError] | None = None,
    ):
        n = len(start)
        self.errors = errors  # the vehicles' estimate errors, which their velocity loops fly on
        self.state = Plant(start.astype(float), np.zeros((n, 3)), np.zeros((n, 3)))
        self.modes = [FlightMode.OFFBOARD] * n
        self._anchor = self.estimated()  # where each autopilot holds once out of offboard
        self.h, self.substeps = dt / substeps, substeps
        self.response, self.a_xy, self.a_z, self.delay = response, a_xy, a_z, delay
        lag = 0 if response is None else int(round(response.delay / self.h))
        self._lag: deque[np.ndarray] = deque([np.zeros((n, 3))] * lag)  # the autopilot's delay, in substeps
        self._pending: deque[np.ndarray] = deque()
        self._applied = np.zeros((n, 3))
        self.samples_p, self.samples_v = [self.state.pos.copy()], [self.state.vel.copy()]

    def vehicle(self, i: int, now: float) -> VehicleState:
        mode = self.modes[i]
        return VehicleState(now, mode, mode.value, True, True, self.state.pos[i].copy(), self.state.vel[i].copy())

    def estimated(self) -> np.ndarray:
        """(N, 3) the positions the autopilots believe they are at."""
        if self.errors is None:
            return self.state.pos.copy()
        return self.state.pos + np.array([e.position for e in self.errors])

    def carry_out(self, i: int, want: Want, now: float) -> Answer:
        was = self.modes[i]
        if want.kind == "set_mode" and want.mode is not None:
            self.modes[i] = want.mode
        elif want.kind == "land":
            self.modes[i] = FlightMode.LAND
        if was == FlightMode.OFFBOARD and self.modes[i] != FlightMode.OFFBOARD:
            self._anchor[i] = self.estimated()[i]
        return Answer(0, True, "ACCEPTED")

    def setpoints(self, commands: list[np.ndarray | None], now: float) -> None:
        back = self._anchor - self.estimated()
        hold = np.column_stack([HOLD.pos_gain_xy * back[:, :2], HOLD.pos_gain_z * back[:, 2]])
        fast = np.hypot(hold[:, 0], hold[:, 1]) / HOLD.cruise_speed
        hold[:, :2] /= np.maximum(fast, 1.0)[:, None]
        cmds = np.array(
            [
                hold[i] if m != FlightMode.OFFBOARD else np.zeros(3) if c is None else c
                for i, (c, m) in enumerate(zip(commands, self.modes, strict=True))
            ]
        )
        self._pending.append(cmds)
        self._applied = self._pending.popleft() if len(self._pending) > self.delay else np.zeros_like(cmds)

    def run_until(self, t: float) -> None:
        vel_error = None if self.errors is None else np.array([e.velocity for e in self.errors])  # steps per tick
        for _ in range(self.substeps):
            self._lag.append(self._applied)
            cmd = self._lag.popleft()
            self.state = plant_step(self.state, cmd, self.h, self.response, self.a_xy, self.a_z, vel_error)
            self.samples_p.append(self.state.pos)
            self.samples_v.append(self.state.vel)


def fly(
    scenario: Scenario,
    controller: str = "erc",
    params: dict | None = None,
    *,
    seed: int | None = None,
    dt: float = 0.1,
    response: VelocityResponse | None = PLANT_RESPONSE,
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
    safety: SafetySection | None = None,
) -> Flight:
    """Fly `scenario` with one `controller` (registry name, params) per drone; see the module docstring."""
    if neighbour_delay < 1 or command_delay < 0 or substeps < 1 or dt <= 0.0:
        raise ValueError("need neighbour_delay >= 1, command_delay >= 0, substeps >= 1, dt > 0")
    wall0 = time.perf_counter()
    if seed is not None:
        scenario = with_seed(scenario, seed)
    setups = setups_for(scenario, dt, ideal=response is None)
    cores = [
        FlightCore(
            eval_settings(scenario, s, safety),
            make_controller(controller, s, params),
            phase=Phase.MISSION,
            stopwatch=time.thread_time,  # the overrun check on the decision's own work (module docstring)
        )
        for s in setups
    ]
    n = len(cores)
    start = np.column_stack([scenario.start_positions(), np.full(n, scenario.mission.altitude)])
    errors = estimate_errors(scenario, n)
    plant = PointMasses(start, dt, response, max_accel, max_accel_z, substeps, command_delay, errors)
    run = fly_loop(
        scenario,
        cores,
        plant,
        dt,
        n_rays=n_rays,
        range_noise=range_noise,
        rng=np.random.default_rng(scenario.swarm.seed),
        neighbour_delay=neighbour_delay,
        time_limit=scenario.mission.timeout_s if time_limit is None else time_limit,
        goal_margin_s=goal_margin_s,
        stall=StallWatch(scenario.mission.u_ref, stall_window_s, stall_margin_m),
        errors=errors,
    )
    K = len(run.t)
    S = (K - 1) * substeps + 1
    track = TruthTrack(
        t=np.arange(S) * plant.h,
        position=np.array(plant.samples_p[:S]),
        velocity=np.array(plant.samples_v[:S]),
        mode=np.full((S, n), "offboard", dtype=object),
        armed=np.ones((S, n), dtype=bool),
    )
    return Flight.of(scenario, controller, track, run, time.perf_counter() - wall0)


def plant_step(
    state: Plant,
    cmd: np.ndarray,
    h: float,
    response: VelocityResponse | None,
    a_xy: float,
    a_z: float,
    vel_error: np.ndarray | None = None,
) -> Plant:
    """The point masses h s later, their autopilots flying `cmd` (constant acceleration over h); no response:
    velocity = command. `vel_error` (N, 3): the estimate's velocity error; PX4's velocity PID closes on its
    estimate (what it reports, and what the core's copy of its integrator sums), the drag acts on the truth."""
    if response is None:
        return Plant(state.pos + cmd * h, cmd.copy(), state.integ)
    sensed = state.vel if vel_error is None else state.vel + vel_error
    acc, integ = np.empty_like(cmd), np.empty_like(cmd)
    for axes, r in ((slice(0, 2), response), (slice(2, 3), PLANT_RESPONSE_Z)):
        err = cmd[:, axes] - sensed[:, axes]
        acc[:, axes] = (r.kp * err + state.integ[:, axes] - r.drag * state.vel[:, axes]) / (1.0 + r.kd)
        integ[:, axes] = state.integ[:, axes] + r.ki * err * h
    norm = np.hypot(acc[:, 0], acc[:, 1])
    scale = np.where(norm > a_xy, a_xy / np.maximum(norm, 1e-12), 1.0)
    acc[:, :2] *= scale[:, None]
    acc[:, 2] = np.clip(acc[:, 2], -a_z, a_z)
    return Plant(state.pos + state.vel * h + 0.5 * acc * h * h, state.vel + acc * h, integ)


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
