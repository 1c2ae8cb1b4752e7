"""`swarm-sil eval`: scenario x size x controller x seed grids in-process, scored like the SIL, as a table.

The thesis' Table 4.1 columns (success rate, mean order, mean speed, mean formation
error, acceleration cost) plus the steady formation error, worst separation and
clearance, travel time and solve time, per (scenario, controller, plant, drones) cell.
Every flight is a plant's closed loop (`sim_bridge.eval.harness.fly` for the point masses:
the same controllers by registry name, the same scenario files, lockstep, faster than
real time) scored by the SIL's scoring, so a cell here and a `swarm-sil run` disagree
only by the plant and the transport. `--drones` flies every scenario at each size
(`Scenario.with_drones`).

Plants (`PLANTS`, each a function (scenario, controller, seed, time_limit, name) ->
`LoggedFlight`): "ideal" is the harness' point mass with velocity = command, "lagged" the same
flown by PX4's identified velocity response (`harness.PLANT_RESPONSE`, with its delay,
bounded acceleration),
"jsbsim" the simulator's own vehicles in lockstep (`sim_bridge.eval.jsbsim_plant`). Each
ends at the goal, stalled (`harness.StallWatch`) or at the time limit.

Outputs in OUT: `flights.csv` (one row per flight, written as flights finish so an
interrupted grid keeps them, rewritten in grid order at the end), `flights/*.npz` (each
flight's log, `sim_bridge.eval.logged`: the row is recomputable from it), `table.csv` and
`table.md` (one row per cell), `report/` (`sim_bridge.eval.report`). Cell values, each
recomputable from flights.csv: success k/n; means over flights of order, speed, the
formation errors and acceleration cost (flights where the metric is defined); travel
time mean over successful flights; min separation and clearance the worst flight's;
solve p50 the median of the flights' p50, p99 the worst flight's p99.
"""

from __future__ import annotations

import csv
import json
import math
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from companion.control.registry import make_controller
from companion.control.response import VelocityResponse
from companion.errors import UserError
from companion.scenario import Scenario, load_scenario
from sim_bridge.eval.harness import PLANT_RESPONSE, _single_thread, fly, setups_for
from sim_bridge.eval.logged import LoggedFlight, flight_name, save_flight
from sim_bridge.scoring.series import flight_series
from sim_bridge.sim.estimate import check_positioning

DEFAULT_SCENARIOS = ("thesis-passage-1", "thesis-passage-2")
DEFAULT_SEEDS = "1-10"
DEFAULT_PLANT = "lagged"

METRIC_KEYS = (
    "success",
    "reached_goal",
    "collisions",
    "min_separation_m",
    "min_obstacle_clearance_m",
    "mean_order",
    "mean_speed_mps",
    "mean_formation_error_m",
    "steady_formation_error_m",
    "acceleration_cost",
    "travel_time_s",
)
FLIGHT_COLUMNS = (
    "scenario", "controller", "plant", "drones", "seed", "ended", *METRIC_KEYS,
    "interventions", "solve_ms_p50", "solve_ms_p99", "wall_s", "cpu_s", "log",
)  # fmt: skip
FLIGHTS_DIR = "flights"  # OUT/flights/<name>.npz, one per flight (sim_bridge.eval.logged)
MEAN_KEYS = ("mean_order", "mean_speed_mps", "mean_formation_error_m", "steady_formation_error_m", "acceleration_cost")
CELL_COLUMNS = (
    "scenario",
    "controller",
    "plant",
    "drones",
    "flights",
    "successes",
    "success_rate",
    *MEAN_KEYS,
    "min_separation_m",
    "min_obstacle_clearance_m",
    "travel_time_s",
    "interventions",
    "solve_ms_p50",
    "solve_ms_p99",
)
# Markdown header per cell column, and its number format
MD_COLUMNS = {
    "scenario": ("scenario", "{}"),
    "controller": ("controller", "{}"),
    "plant": ("plant", "{}"),
    "drones": ("drones", "{}"),
    "success": ("success", "{}"),
    "mean_order": ("order", "{:.3f}"),
    "mean_speed_mps": ("speed [m/s]", "{:.3f}"),
    "mean_formation_error_m": ("formation err [m]", "{:.3f}"),
    "steady_formation_error_m": ("steady err [m]", "{:.3f}"),
    "acceleration_cost": ("accel cost", "{:.1f}"),
    "min_separation_m": ("min sep [m]", "{:.3f}"),
    "min_obstacle_clearance_m": ("min clearance [m]", "{:.3f}"),
    "travel_time_s": ("travel [s]", "{:.1f}"),
    "interventions": ("filter acted [ticks/flight]", "{:.1f}"),
    "solve_ms_p50": ("solve p50 [ms]", "{:.2f}"),
    "solve_ms_p99": ("solve p99 [ms]", "{:.2f}"),
}


@dataclass(frozen=True)
class FlightRow:
    """One flight's flights.csv row: small, so pool workers return it instead of the whole flight."""

    scenario: str
    controller: str
    plant: str
    drones: int
    seed: int
    ended: str  # "goal", "stalled" or "time limit"
    metrics: dict  # METRIC_KEYS from the SIL's scoring; None where undefined
    interventions: int  # drone-ticks on which the safety filter changed the command
    solve_ms_p50: float
    solve_ms_p99: float
    wall_s: float
    cpu_s: float  # the worker's CPU time for the flight: the cost on a machine shared with others
    log: str  # the flight's log, relative to OUT ("" when not logged)

    def as_dict(self) -> dict:
        return {
            "scenario": self.scenario,
            "controller": self.controller,
            "plant": self.plant,
            "drones": self.drones,
            "seed": self.seed,
            "ended": self.ended,
            **{k: self.metrics.get(k) for k in METRIC_KEYS},
            "interventions": self.interventions,
            "solve_ms_p50": self.solve_ms_p50,
            "solve_ms_p99": self.solve_ms_p99,
            "wall_s": self.wall_s,
            "cpu_s": self.cpu_s,
            "log": self.log,
        }


def _point_mass(response: VelocityResponse | None) -> Callable[..., LoggedFlight]:
    def plant(scenario: Scenario, controller: str, seed: int, time_limit: float | None, name: str) -> LoggedFlight:
        f = fly(scenario, controller, seed=seed, response=response, time_limit=time_limit)
        dt = float(f.t[1] - f.t[0]) if len(f.t) > 1 else 0.1
        return LoggedFlight(f.scenario, controller, name, f.track, f.traces, dt, f.ended)

    return plant


def _jsbsim(scenario: Scenario, controller: str, seed: int, time_limit: float | None, name: str) -> LoggedFlight:
    from sim_bridge.eval.jsbsim_plant import fly_jsbsim  # JSBSim loads only for this plant

    return fly_jsbsim(scenario, controller, seed, time_limit, plant=name)


# name -> flight function (scenario, controller, seed, time_limit, name) -> LoggedFlight
PLANTS: dict[str, Callable[..., LoggedFlight]] = {
    "ideal": _point_mass(None),
    "lagged": _point_mass(PLANT_RESPONSE),
    "jsbsim": _jsbsim,
}


@dataclass(frozen=True)
class Job:
    scenario: Scenario  # with the swarm size to fly
    controller: str
    plant: str
    seed: int
    time_limit: float | None = None
    log_dir: Path | None = None  # OUT: the flight's .npz goes to OUT/flights/ (None: not logged)
    sweep: bool = False  # a swarm-size sweep: the drones in the log's name

    @property
    def log_name(self) -> str:
        n = self.scenario.swarm.drones if self.sweep else None
        return flight_name(self.scenario.name, self.controller, self.plant, self.seed, n)


def run_job(job: Job) -> FlightRow:
    """Fly, score and (with a log_dir) log one flight; the row and the log come from one LoggedFlight."""
    t0, cpu0 = time.perf_counter(), time.process_time()
    flight = PLANTS[job.plant](job.scenario, job.controller, job.seed, job.time_limit, job.plant)
    m = flight.metrics()
    log = ""
    if job.log_dir is not None:
        series = flight_series(flight.track, flight.scenario, flight.traces)
        save_flight(job.log_dir / FLIGHTS_DIR / job.log_name, flight, series)
        log = f"{FLIGHTS_DIR}/{job.log_name}"
    solve_ms = flight.solve_ms()
    return FlightRow(
        flight.scenario.name,
        job.controller,
        job.plant,
        flight.scenario.swarm.drones,
        job.seed,
        flight.ended,
        {k: m.get(k) for k in METRIC_KEYS},
        flight.interventions(),
        float(np.percentile(solve_ms, 50)),
        float(np.percentile(solve_ms, 99)),
        time.perf_counter() - t0,
        time.process_time() - cpu0,
        log,
    )


def run_grid(jobs: list[Job], workers: int, on_row: Callable[[FlightRow], None] | None = None) -> list[FlightRow]:
    """Every job's row, in job order; `on_row` sees each as it finishes (completion order).

    One spawn pool for the whole grid (spawn for the same reason as `harness.fly_many`):
    cells of different lengths keep both workers busy until the last flight.
    """
    done: dict[int, FlightRow] = {}

    def take(i: int, row: FlightRow) -> None:
        done[i] = row
        if on_row is not None:
            on_row(row)

    if workers <= 1 or len(jobs) <= 1:
        for i, job in enumerate(jobs):
            take(i, run_job(job))
    else:
        with get_context("spawn").Pool(min(workers, len(jobs)), initializer=_single_thread) as pool:
            for i, row in pool.imap_unordered(_indexed, list(enumerate(jobs)), chunksize=1):
                take(i, row)
    return [done[i] for i in range(len(jobs))]


def _indexed(item: tuple[int, Job]) -> tuple[int, FlightRow]:
    return item[0], run_job(item[1])


# -- aggregation -------------------------------------------------------------------------------


def _num(v) -> float | None:
    """A finite float from a metric or a CSV cell ('' and None are missing)."""
    if v is None or v == "" or isinstance(v, bool):
        return None
    x = float(v)
    return x if math.isfinite(x) else None


def _truthy(v) -> bool:
    return v is True or str(v).lower() == "true"


def _over(values, fn) -> float | None:
    """fn of the defined values (None when there are none): each cell statistic is one of these."""
    vals = [x for x in map(_num, values) if x is not None]
    return float(fn(vals)) if vals else None


GROUP_KEYS = ("scenario", "controller", "plant", "drones")


def aggregate(rows: list[dict]) -> list[dict]:
    """One cell per (scenario, controller, plant, drones), in first-seen order, from flights.csv-style rows."""
    cells: dict[tuple, list[dict]] = {}
    for r in rows:
        cells.setdefault(tuple(r[k] for k in GROUP_KEYS), []).append(r)
    out = []
    for key, rs in cells.items():
        ok = [r for r in rs if _truthy(r["success"])]
        out.append(
            {
                **dict(zip(GROUP_KEYS, key, strict=True)),
                "flights": len(rs),
                "successes": len(ok),
                "success_rate": len(ok) / len(rs),
                **{k: _over((r[k] for r in rs), np.mean) for k in MEAN_KEYS},
                "min_separation_m": _over((r["min_separation_m"] for r in rs), min),
                "min_obstacle_clearance_m": _over((r["min_obstacle_clearance_m"] for r in rs), min),
                "travel_time_s": _over((r["travel_time_s"] for r in ok), np.mean),
                "interventions": _over((r["interventions"] for r in rs), np.mean),
                "solve_ms_p50": _over((r["solve_ms_p50"] for r in rs), np.median),
                "solve_ms_p99": _over((r["solve_ms_p99"] for r in rs), max),
            }
        )
    return out


def markdown(cells: list[dict]) -> str:
    """The cells as a Markdown table; '-' where a value is undefined (no walls, no successful flight)."""

    def cell(c: dict, key: str) -> str:
        if key == "success":
            return f"{c['successes']}/{c['flights']}"
        v = c[key]
        return "-" if v is None else MD_COLUMNS[key][1].format(v)

    head = [h for h, _ in MD_COLUMNS.values()]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    lines += ["| " + " | ".join(cell(c, k) for k in MD_COLUMNS) + " |" for c in cells]
    return "\n".join(lines)


def _csv_value(v) -> str:
    return "" if v is None else repr(v) if isinstance(v, float) else str(v)  # repr: floats round-trip


def write_csv(path: Path, columns: tuple[str, ...], rows: list[dict]) -> None:
    with path.open("w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(columns)
        w.writerows([[_csv_value(r.get(c)) for c in columns] for r in rows])


def read_csv(path: Path) -> list[dict]:
    with path.open(newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


# -- command line (parsed in sim_bridge.sil.cli) -------------------------------------------------


def parse_ints(text: str, flag: str, expected: str) -> list[int]:
    """'1-10', '1,4,7', '3' or a mix; ascending ranges of non-negative integers, no repeats."""
    fix = f"{flag} {text!r}: expected {expected}"
    out: list[int] = []
    for part in text.split(","):
        lo, dash, hi = part.strip().partition("-")
        if not lo.strip().isdigit() or (dash and not hi.strip().isdigit()):
            raise UserError(fix)
        a, b = int(lo), int(hi) if dash else int(lo)
        if b < a:
            raise UserError(fix)
        out.extend(range(a, b + 1))
    if len(set(out)) != len(out):
        raise UserError(f"{flag} {text!r}: a value is listed twice")
    return out


def _names(text: str) -> list[str]:
    return [s.strip() for s in text.split(",") if s.strip()]


@dataclass(frozen=True)
class Grid:
    """What the eval flags ask for: every scenario at every swarm size, each controller, each seed."""

    scenarios: list[Scenario]  # one per (scenario, size), sizes applied
    controllers: list[str]
    seeds: list[int]
    plant: str
    sweep: bool  # --drones given


def resolve(args) -> Grid:
    """The grid from the eval flags; UserError names the bad flag."""
    from companion.control.registry import CONTROLLERS, FORMATION_CONTROLLERS
    from companion.scenario import resolve_scenario

    check_positioning(args.positioning)
    names = _names(args.scenarios) if args.scenarios is not None else list(DEFAULT_SCENARIOS)
    if not names:
        raise UserError("--scenarios: give at least one scenario file or bundled name")
    scenarios = []
    for name in names:
        try:
            scenarios.append(load_scenario(resolve_scenario(name)).with_positioning(args.positioning))
        except UserError as exc:
            raise UserError(f"--scenarios: {exc}") from None
    if args.drones is not None:
        sizes = parse_ints(args.drones, "--drones", "swarm sizes like 4,5,7,10 or 4-7 (ranges ascending)")
        try:
            scenarios = [s.with_drones(n) for s in scenarios for n in sizes]
        except UserError as exc:  # a size out of range, or one a scenario's explicit starts or slots cannot hold
            raise UserError(f"--drones {args.drones!r}: {exc}") from None
    controllers = _names(args.controllers) if args.controllers is not None else list(FORMATION_CONTROLLERS)
    if not controllers:
        raise UserError(f"--controllers: give at least one of {', '.join(CONTROLLERS)}")
    for c in controllers:
        if c not in CONTROLLERS:
            raise UserError(f"--controllers {c!r}: unknown; choose from {', '.join(CONTROLLERS)}")
    if args.plant not in PLANTS:
        raise UserError(f"--plant {args.plant!r}: unknown; choose one of {', '.join(PLANTS)}")
    if args.workers is not None and args.workers < 1:
        raise UserError(f"--workers {args.workers}: must be at least 1")
    if args.time_limit is not None and not args.time_limit > 0.0:
        raise UserError(f"--time-limit {args.time_limit}: must be positive (simulated seconds)")
    seeds = parse_ints(args.seeds, "--seeds", "seeds like 1-10, 1,4,7 or 3 (non-negative, ranges ascending)")
    return Grid(scenarios, controllers, seeds, args.plant, args.drones is not None)


def _progress(i: int, total: int, row: FlightRow, sweep: bool) -> str:
    m = row.metrics

    def f(key: str, fmt: str) -> str:
        return "-" if m.get(key) is None else fmt.format(m[key])

    outcome = "ok  " if m["success"] else "FAIL"
    size = f" {row.drones} drones" if sweep else ""
    return (
        f"[{i:>{len(str(total))}}/{total}] {outcome} {row.scenario}{size} {row.controller} seed {row.seed}"
        f" ({row.ended}): travel {f('travel_time_s', '{:.1f}')} s, min sep {f('min_separation_m', '{:.2f}')} m, "
        f"clearance {f('min_obstacle_clearance_m', '{:.2f}')} m, filter acted {row.interventions}, "
        f"solve p50 {row.solve_ms_p50:.2f} ms "
        f"({row.wall_s:.1f} s, CPU {row.cpu_s:.1f} s)"
    )


def main(args) -> int:
    """Run the grid; write the flight logs, the CSVs, table.md and the report; print the table. 0 when it ran."""
    from sim_bridge.eval.report import write_eval_report  # matplotlib loads only here

    grid = resolve(args)
    out = args.out or Path("runs") / f"eval-{time.strftime('%Y%m%d-%H%M%S')}"
    out.mkdir(parents=True, exist_ok=True)
    jobs = [
        Job(s, c, grid.plant, seed, args.time_limit, out, grid.sweep)
        for s in grid.scenarios
        for c in grid.controllers
        for seed in grid.seeds
    ]
    workers = args.workers or min(2, os.cpu_count() or 1)
    print(
        f"swarm-sil eval: {len(grid.scenarios)} scenario(s){' x size' if grid.sweep else ''}"
        f" x {len(grid.controllers)} controller(s) x {len(grid.seeds)} seed(s) = {len(jobs)} flights,"
        f" plant {grid.plant}, {workers} worker(s); output in {out}",
        file=sys.stderr,
        flush=True,
    )
    t0 = time.perf_counter()
    # one controller per cell here first, as `swarm-sil run` does: a compiled PRC solver is then in
    # the cache before the workers start, instead of both compiling it at once
    for s in grid.scenarios:
        for c in grid.controllers:
            make_controller(c, setups_for(s)[0])
    live = (out / "flights.csv").open("w", newline="", encoding="utf-8")
    writer = csv.writer(live)
    writer.writerow(FLIGHT_COLUMNS)
    finished = 0

    def on_row(row: FlightRow) -> None:
        nonlocal finished
        finished += 1
        d = row.as_dict()
        writer.writerow([_csv_value(d[c]) for c in FLIGHT_COLUMNS])
        live.flush()
        print(_progress(finished, len(jobs), row, grid.sweep), file=sys.stderr, flush=True)

    try:
        rows = [r.as_dict() for r in run_grid(jobs, workers, on_row)]
    finally:
        live.close()
    flown_s = time.perf_counter() - t0
    write_csv(out / "flights.csv", FLIGHT_COLUMNS, rows)  # grid order
    cells = aggregate(rows)
    write_csv(out / "table.csv", CELL_COLUMNS, cells)
    table = markdown(cells)
    (out / "table.md").write_text(table + "\n", encoding="utf-8")
    index = write_eval_report(out / "report", out, rows, cells, table)
    info = {
        "scenarios": list(dict.fromkeys(s.name for s in grid.scenarios)),
        "drones": list(dict.fromkeys(s.swarm.drones for s in grid.scenarios)) if grid.sweep else None,
        "controllers": grid.controllers,
        "seeds": grid.seeds,
        "plant": grid.plant,
        "time_limit_s": args.time_limit,
        "flights_wall_s": flown_s,
        "flights_cpu_s": sum(r["cpu_s"] for r in rows),
        "wall_s": time.perf_counter() - t0,
    }
    (out / "grid.json").write_text(json.dumps(info, indent=2) + "\n", encoding="utf-8")
    print(table, flush=True)
    print(
        f"{len(jobs)} flights in {flown_s:.1f} s, report {time.perf_counter() - t0 - flown_s:.1f} s; {index}",
        file=sys.stderr,
        flush=True,
    )
    return 0
