"""`swarm-sil run`: the simulator plus one companion process per drone, watched and scored.

The launcher writes one companion config per drone (MAVLink on the PX4 SITL port of
its vehicle, Zenoh peers on loopback with explicit endpoints), starts the vehicles —
`swarm-sim`, or with `--sitl px4` one real PX4 SITL per drone and the recorder of its
ground truth (sim_bridge.sil.px4_sitl) — waits until they are ready, starts the
companions, and, as `swarm-ctl start` would, waits until every drone reports wait_start
and starts them all at once. It then watches the ground-truth log until every drone is
past the goal line, a collision happens, a process dies, or the timeout; then it stops
everything it started and scores the flight.
"""

from __future__ import annotations

import collections
import json
import math
import os
import signal
import socket
import subprocess
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tomli_w

from companion.control.registry import make_controller
from companion.control.types import controller_setup
from companion.errors import UserError
from companion.flight.failsafes import NARROW_GAP
from companion.flight_records import read_flight_log
from companion.operator.client import SwarmControl
from companion.scenario import Scenario
from sim_bridge.scoring.metrics import (
    collision_events,
    obstacle_clearance,
    pair_distances,
    progress,
    read_controller_trace,
    score,
)
from sim_bridge.scoring.report import write_report
from sim_bridge.scoring.truth import TruthTail, read_truth, stack_rows
from sim_bridge.sil.fault_outcome import fault_outcome
from sim_bridge.sil.faults import COMPANION_KINDS, LEAVES_SWARM, SIM_KINDS, Fault
from sim_bridge.sil.inject import FaultInjector, GroundStation
from sim_bridge.sil.processes import ProcessGroup
from sim_bridge.sil.px4_sitl import PX4_ESTIMATE, TRUTH_PORT_BASE, Px4Setup, flight_summary, start_instances
from sim_bridge.sil.px4_truth import READY as TRUTH_READY
from sim_bridge.sim.simulator import local_port_offset

SIM_READY_TIMEOUT_S = 30.0
PROGRESS_S = 1.0  # how often the flight's progress is reported
# companions connected to their autopilots and waiting for a start: N interpreters import numpy, zenoh,
# pymavlink and casadi at once (about 1 CPU s each; scikit-learn, 1.2 s more, is no longer imported at
# boot), so a large swarm needs longer on 2 cores
DRONES_READY_TIMEOUT_S = 60.0
DRONES_READY_S_PER_DRONE = 5.0
POLL_S = 0.25
# lifecycle phases (companion.flight.lifecycle.TERMINAL, and waiting before a gap) in which a drone flies no
# more by itself: when every drone is in one, the flight is over (e.g. all held by their overrun failsafe)
STOPPED_PHASES = frozenset({"done", "overridden", "failsafe", "failed", "waiting"})
# The simulator stands in for N autopilots, each on its own board: the companions it serves share its
# cores here and must not starve it (a stalled loop skips physics and times out offboard links). It
# runs at this niceness when the launcher may raise priority (root or CAP_SYS_NICE), else as usual.
SIM_NICE = -10
# Companions are started at most BOOTING_AT_ONCE at a time: each interpreter imports for seconds of CPU
# before its first tick, and 20 or 50 of them at once starve everything else for minutes. The next one
# starts when one of those booting says its first phase change (it hears its autopilot), or after
# BOOT_WAIT_S. Eight: a default 5-drone flight starts all at once, as before (two at a time, it took
# 41 s to start against 28-33 s, at load 7-9: a boot also waits up to 1 s for the autopilot's heartbeat).
BOOTING_AT_ONCE = 8
BOOT_WAIT_S = 20.0


@dataclass(frozen=True)
class Progress:
    """What the launcher knows mid-flight: simulated time, the controllers' modes (from status), the worst so far."""

    sim_time_s: float
    modes: dict[str, int]  # controller mode -> drones (status queries over the bus)
    phases: dict[str, int]  # lifecycle phase -> drones
    min_separation_m: float
    min_clearance_m: float


@dataclass(frozen=True)
class SilOptions:
    scenario: Scenario
    scenario_path: Path
    controller: str
    out: Path
    mavlink_base_port: int = 14540
    zenoh_base_port: int = 17447
    timeout_s: float | None = None
    swarm_id: str = "sil"
    neighbour_range_m: float | None = None  # the companions' zenoh.neighbour_range_m (None: every drone heard)
    faults: tuple[Fault, ...] = ()  # --fault: injected during the flight (sim_bridge.sil.faults)
    signing_key: Path | None = None  # MAVLink 2 signing on every companion-vehicle link (--signing-key)
    px4: Px4Setup | None = None  # --sitl px4: real PX4 SITL instead of swarm-sim

    @property
    def autopilot(self) -> str:
        """What flew the vehicles, as metrics.json names it."""
        return "swarm-sim" if self.px4 is None else "px4-sitl"

    def gcs_port(self) -> int:
        """The simulator's ground-station port for fault injection: right after the vehicles' own ports."""
        n = self.scenario.swarm.drones
        return self.mavlink_base_port + local_port_offset(n) + n

    def sim_faults(self) -> bool:
        return any(f.kind in SIM_KINDS for f in self.faults)


def _check_port_free(kind: int, port: int, flag: str) -> None:
    with socket.socket(socket.AF_INET, kind) as s:
        if kind == socket.SOCK_STREAM:  # a listener blocks the port; connections in TIME_WAIT do not
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            proto = "UDP" if kind == socket.SOCK_DGRAM else "TCP"
            raise UserError(
                f"{proto} port {port} is in use (another SITL or SIL?); choose another with {flag}"
            ) from None


def zenoh_endpoint(opt: SilOptions, drone_id: int) -> str:
    return f"tcp/127.0.0.1:{opt.zenoh_base_port + drone_id}"


def _zenoh_section(opt: SilOptions, drone_id: int) -> dict:
    n = opt.scenario.swarm.drones
    zenoh = {
        "listen": [zenoh_endpoint(opt, drone_id)],
        "connect": [zenoh_endpoint(opt, j) for j in range(n) if j != drone_id],
        "multicast_scouting": False,
    }
    if opt.neighbour_range_m is not None:
        zenoh["neighbour_range_m"] = opt.neighbour_range_m
    return zenoh


def companion_config(opt: SilOptions, drone_id: int, *, autostart: bool = False) -> dict:
    """Drone `drone_id`'s config; without `autostart` it waits for a start (the launcher sends one to all)."""
    sc, n = opt.scenario, opt.scenario.swarm.drones
    return {
        "drone_id": drone_id,
        "swarm": {"id": opt.swarm_id, "size": n},
        "autopilot": {
            "url": f"udpin:127.0.0.1:{opt.mavlink_base_port + drone_id}",
            **({"signing_key": str(opt.signing_key.resolve())} if opt.signing_key else {}),
        },
        "origin": sc.origin.model_dump(),
        "zenoh": _zenoh_section(opt, drone_id),
        "mission": {**sc.mission.model_dump(), "direction": list(sc.mission.direction)},
        "formation": sc.planned_formation().model_dump(exclude_none=True),
        "vehicle": sc.vehicle.model_dump(),
        "controller": {"name": opt.controller, "rate_hz": 10.0},
        # the control clock follows the vehicle's: a SITL below real time flies slower, not differently
        "flight": {"autostart": autostart, "at_goal": "hold", "clock": "vehicle"},
        **_obstacles_section(opt),
        **({"safety": {"position_sigma_m": opt.px4.assumed_sigma}} if opt.px4 is not None else {}),
        "log": {"dir": str(opt.out / "logs")},
        **_faults_section(opt, drone_id),
    }


def _obstacles_section(opt: SilOptions) -> dict:
    """PX4's SIH has no range sensor: the scenario's walls reach the companions as virtual obstacles, as in the
    field (swarm-sim's lidar answers OBSTACLE_DISTANCE instead)."""
    if opt.px4 is None or not opt.scenario.obstacles:
        return {}
    return {"obstacles": {"autopilot": False, "virtual_file": str(obstacles_file(opt).resolve())}}


def obstacles_file(opt: SilOptions) -> Path:
    return opt.out / "configs" / "obstacles.toml"


def _write_obstacles(opt: SilOptions) -> None:
    doc = {
        "frame": "enu",
        "description": f"the walls of scenario {opt.scenario.name}",
        "obstacles": [{"name": f"obstacle {k}", "polygon": o.polygon} for k, o in enumerate(opt.scenario.obstacles)],
    }
    obstacles_file(opt).write_text(tomli_w.dumps(doc))


def _faults_section(opt: SilOptions, drone_id: int) -> dict:
    """The `[faults]` a drone's companion carries out itself (partition, liar, bus), allowed for this flight only."""
    n = opt.scenario.swarm.drones
    mine = [f.companion_window() for f in opt.faults if f.kind in COMPANION_KINDS and drone_id in f.targets(n)]
    for w in mine:
        if w["duration_s"] is None:
            del w["duration_s"]
    return {"faults": {"allow": True, "inject": mine}} if mine else {}


def _timeout(sc: Scenario, override: float | None) -> float:
    return override if override is not None else sc.mission.timeout_s


class Watch:
    """Online view of the truth log: has the flight ended, and why."""

    def __init__(self, path: Path, scenario: Scenario, out_of_flight: frozenset[int] = frozenset()):
        self.tail = TruthTail(path)
        self.sc = scenario
        # drones a fault takes out of the flight by design (GPS lost: PX4 lands; a motor off): not awaited at the goal
        self.flying = [i for i in range(scenario.swarm.drones) if i not in out_of_flight]
        self.rows: list[dict] = []
        self.latest_t = math.nan
        self.min_separation = math.inf
        self.min_clearance = math.inf

    def poll(self) -> str | None:
        new = self.tail.new_rows()
        if not new:
            return None
        self.rows.extend(new)
        n = self.sc.swarm.drones
        recent = stack_rows(new, n)
        if not len(recent.t):
            return None
        self.latest_t = float(recent.t[-1])
        if n > 1:
            self.min_separation = min(self.min_separation, float(pair_distances(recent.position).min()))
        self.min_clearance = min(self.min_clearance, float(obstacle_clearance(recent.position, self.sc).min()))
        pairs, walls = collision_events(recent, self.sc)
        if pairs or walls:
            return f"collision (pairs {sorted(pairs)}, wall contacts {sorted(walls)})"
        if self.flying and np.all(
            progress(recent, self.sc.mission.u_ref)[-1, self.flying] >= self.sc.mission.goal_line
        ):
            return "all drones past the goal line"
        return None


def run_sil(opt: SilOptions, report: Callable[[Progress], None] | None = None) -> dict:
    sc, n = opt.scenario, opt.scenario.swarm.drones
    for i in range(n):
        _check_port_free(socket.SOCK_DGRAM, opt.mavlink_base_port + i, "--mavlink-base-port")
        _check_port_free(socket.SOCK_DGRAM, opt.mavlink_base_port + local_port_offset(n) + i, "--mavlink-base-port")
        _check_port_free(socket.SOCK_STREAM, opt.zenoh_base_port + i, "--zenoh-base-port")
        if opt.px4 is not None:
            _check_port_free(socket.SOCK_DGRAM, TRUTH_PORT_BASE + i, "--sitl px4 (SIH's ground truth)")
    (opt.out / "logs").mkdir(parents=True, exist_ok=True)
    (opt.out / "configs").mkdir(parents=True, exist_ok=True)
    truth_path = opt.out / "truth.csv"
    truth_path.unlink(missing_ok=True)
    for old in (opt.out / "logs").glob("drone-*-flight.jsonl"):
        old.unlink()
    scenario_copy = opt.out / "scenario.toml"
    scenario_copy.write_bytes(opt.scenario_path.read_bytes())
    _write_obstacles(opt)

    # build one controller here first: the PRC's compiled solver is then in the cache when N
    # companions start, instead of N compilers racing on the companion computer's cores
    make_controller(opt.controller, controller_setup(0, n, sc.mission, sc.planned_formation(), sc.vehicle, 0.1))
    procs = ProcessGroup()
    outcome = "timeout"
    start_info: dict = {}
    for sig in (signal.SIGINT, signal.SIGTERM):  # SIGINT too: a shell's background job starts with it ignored
        signal.signal(sig, _interrupt)
    started = time.monotonic()
    gcs = None
    sim_faults = []
    if opt.sim_faults():  # the launcher is the ground station that injects them, as on PX4 SITL
        _check_port_free(socket.SOCK_DGRAM, opt.gcs_port(), "--mavlink-base-port")
        sim_faults = ["--gcs-port", str(opt.gcs_port()), "--param", "SYS_FAILURE_EN=1"]
        ports = [opt.mavlink_base_port + local_port_offset(n) + i for i in range(n)]
        gcs = GroundStation(opt.gcs_port(), ports)
    injector = FaultInjector(
        opt.faults, n, gcs, lambda i: procs.kill(f"drone-{i}"), lambda i: _start_companion(opt, procs, i)
    )
    try:
        start_info.update(_start_vehicles(opt, procs, scenario_copy, truth_path, sim_faults))
        start_info["sim_ready_s"] = round(time.monotonic() - started, 2)
        _start_companions(opt, procs)
        start_info["launched_s"] = round(time.monotonic() - started, 2)
        with SwarmControl(opt.swarm_id, [zenoh_endpoint(opt, i) for i in range(n)]) as ctl:
            not_started = start_swarm(ctl, opt, procs, start_info)
            start_info["startup_s"] = round(time.monotonic() - started, 2)  # launch to every drone started
            injector.start(start_info.get("started_at", time.time()))
            outcome = not_started or _watch_flight(opt, procs, truth_path, ctl, report, injector)
    except KeyboardInterrupt:  # Ctrl-C or SIGTERM: stop everything, still score what was flown
        outcome = "interrupted"
    finally:
        # companions first: each puts its vehicle in hold; then the simulator flushes its log
        procs.stop(names=[f"drone-{i}" for i in range(n)])
        procs.stop()
        if gcs is not None:
            gcs.close()
    track = read_truth(truth_path, n) if truth_path.exists() else stack_rows([], n)
    traces = [read_controller_trace(opt.out / "logs" / f"drone-{i}-flight.jsonl") for i in range(n)]
    metrics = score(track, sc, opt.controller, traces)
    metrics["outcome"] = outcome
    metrics["start"] = start_info
    metrics["wall_time_s"] = round(time.monotonic() - started, 1)
    ticks = [_ticks(opt.out / "logs", i) for i in range(n)]  # each flight log parsed once, for both summaries
    metrics["realtime"] = realtime_summary(opt.out / "logs", ticks)
    metrics["autopilot"] = opt.autopilot
    if opt.px4 is not None:
        raw = opt.out / "logs" / "px4-truth-raw.csv"
        first = track.position[0] if len(track.t) else None
        metrics.update(flight_summary(opt.px4, sc, first, raw, metrics["realtime"]["mission_window"]))
    metrics["safety_filter"] = safety_summary(ticks)
    metrics.update(safe_hold_summary(opt.out / "logs", n))
    if opt.px4 is not None:
        metrics["positioning"] = PX4_ESTIMATE
        metrics["position_sigma_assumed_m"] = opt.px4.assumed_sigma
    if opt.faults:
        metrics["faults"] = fault_outcome(opt.faults, injector, track, sc, traces, opt.out / "logs")
    try:  # the plots must never cost the metrics
        metrics["report"] = str(write_report(opt.out / "report", track, sc, traces, metrics).relative_to(opt.out))
    except Exception as exc:  # noqa: BLE001
        metrics["report"] = None
        metrics["report_error"] = f"{exc.__class__.__name__}: {exc}"
    (opt.out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    return metrics


def _start_vehicles(
    opt: SilOptions, procs: ProcessGroup, scenario_copy: Path, truth_path: Path, sim_faults: list[str]
) -> dict:
    """swarm-sim, or PX4 SITL per drone and its truth recorder; blocks until they are ready (UserError if not)."""
    n = opt.scenario.swarm.drones
    if opt.px4 is not None:
        o = opt.scenario.origin
        rec = procs.start(
            "px4-truth",
            "sim_bridge.sil.px4_truth",
            ["--drones", str(n), "--origin", f"{o.lat_deg!r},{o.lon_deg!r},{o.alt_m!r}", "--truth", str(truth_path),
             "--raw", str(opt.out / "logs" / "px4-truth-raw.csv")],
            opt.out / "logs" / "px4-truth.log",
            stdout_pipe=True,
        )  # fmt: skip
        _wait_ready(rec, opt.out / "logs" / "px4-truth.log", TRUTH_READY.encode(), "the PX4 truth recorder")
        return start_instances(opt.px4, opt.scenario, opt.out, procs, nice=SIM_NICE)
    sim = procs.start(
        "sim",
        "sim_bridge.sim.main",
        ["--vehicles", str(n), "--scenario", str(scenario_copy), "--base-port", str(opt.mavlink_base_port),
         "--truth-log", str(truth_path), "--positioning", opt.scenario.positioning.grade, *sim_faults,
         *(["--signing-key", str(opt.signing_key)] if opt.signing_key else [])],
        opt.out / "logs" / "sim.log",
        stdout_pipe=True,
        nice=SIM_NICE,
    )  # fmt: skip
    _wait_ready(sim, opt.out / "logs" / "sim.log", b"swarm-sim ready", "swarm-sim")
    return {"sim_nice": os.getpriority(os.PRIO_PROCESS, sim.pid)}


def mission_window(ticks: list[list[dict]], every: bool = True) -> tuple[float, float] | None:
    """Wall-clock times between which every drone (or, `every=False`, any drone) was in its mission phase
    (their flight logs' ticks, one list per drone)."""
    firsts, lasts = [], []
    for tick in ticks:
        ts = [r["t"] for r in tick if r.get("phase") == "mission"]
        if not ts:
            if every:
                return None
            continue
        firsts.append(ts[0])
        lasts.append(ts[-1])
    if not firsts:
        return None
    a, b = (max(firsts), min(lasts)) if every else (min(firsts), max(lasts))
    return (a, b) if b > a else None


def _ticks(logs: Path, i: int) -> list[dict]:
    return [r for r in read_flight_log(logs / f"drone-{i}-flight.jsonl") if r.get("kind") == "tick"]


def safe_hold_summary(logs: Path, n: int) -> dict:
    """Did a drone hold before a passage too narrow for its position uncertainty, and why: a safe end of the
    flight where the gap does not allow it, told apart from a failure."""
    why = [
        f"drone {i}: {r['why']}"
        for i in range(n)
        for r in read_flight_log(logs / f"drone-{i}-flight.jsonl")
        if r.get("kind") == "phase" and str(r.get("why", "")).startswith(NARROW_GAP)
    ]
    return {"safe_hold": bool(why), "safe_hold_why": why}


def safety_summary(ticks: list[list[dict]]) -> dict:
    """How often each drone's safety filter changed its controller's command, and which barriers it kept."""
    per_drone: list[int] = []
    kinds: collections.Counter[str] = collections.Counter()
    for tick in ticks:
        acted = [r["filter"] for r in tick if r.get("filter")]
        per_drone.append(len(acted))
        kinds.update(b.split()[0] for bound in acted for b in bound)
    return {"interventions": sum(per_drone), "per_drone": per_drone, "barriers": dict(sorted(kinds.items()))}


def realtime_summary(logs: Path, per_drone: list[list[dict]]) -> dict:
    """Did the swarm keep real time: the companions' deadline misses and tick work (read + decide + send,
    from their flight logs) over the whole run and in the mission phase; the simulator's loop over the
    whole run and over its 10 s windows inside the window in which every drone flew its mission."""
    ticks = misses = mission_ticks = mission_misses = overruns = 0
    work_ms: list[float] = []
    worst = (0.0, -1)
    for i, tick in enumerate(per_drone):
        mission = [r for r in tick if r.get("phase") == "mission"]
        drone_misses = tick[-1]["deadline_misses"] if tick else 0
        ticks, misses = ticks + len(tick), misses + drone_misses
        if mission:
            mission_ticks += len(mission)
            mission_misses += mission[-1]["deadline_misses"] - mission[0]["deadline_misses"]
        work_ms += [r["read_ms"] + r["decide_ms"] + r["send_ms"] for r in mission]
        overruns += sum(r["decide_ms"] > 100.0 for r in mission)
        if tick and drone_misses / len(tick) > worst[0]:
            worst = (drone_misses / len(tick), i)
    pct = lambda k, m: round(100.0 * m / k, 3) if k else None  # noqa: E731
    q = np.percentile(work_ms, [50, 99]) if work_ms else [math.nan, math.nan]
    companion = {
        "ticks": ticks,
        "deadline_misses": misses,
        "miss_pct": pct(ticks, misses),
        "mission_ticks": mission_ticks,
        "mission_misses": mission_misses,
        "mission_miss_pct": pct(mission_ticks, mission_misses),
        "worst_drone": worst[1],
        "worst_drone_miss_pct": round(100.0 * worst[0], 3),
        "decide_over_period": overruns,
        "tick_ms_p50": round(float(q[0]), 3),
        "tick_ms_p99": round(float(q[1]), 3),
    }
    whole, windows = None, []
    sim_log = logs / "sim.log"
    for line in sim_log.read_text(errors="replace").splitlines() if sim_log.exists() else []:
        if line.startswith("swarm-sim: loop "):
            whole = json.loads(line.removeprefix("swarm-sim: loop "))
        elif line.startswith("swarm-sim: loop-window "):
            windows.append(json.loads(line.removeprefix("swarm-sim: loop-window ")))
    span = mission_window(per_drone)
    inside = [w for w in windows if span and w.get("ticks") and span[0] <= w["t"] - w["wall_s"] and w["t"] <= span[1]]
    mission_sim = None
    if inside:
        wall = sum(w["wall_s"] for w in inside)
        mission_sim = {
            "windows": len(inside),
            "wall_s": round(wall, 1),
            "real_time_factor": round(sum(w["real_time_factor"] * w["wall_s"] for w in inside) / wall, 4),
            "late_ticks": sum(w["late_ticks"] for w in inside),
            "late_pct": round(100.0 * sum(w["late_ticks"] for w in inside) / sum(w["ticks"] for w in inside), 3),
            "busy": round(sum(w["busy"] * w["wall_s"] for w in inside) / wall, 4),
            "tick_ms_p99_worst_window": max(w["tick_ms_p99"] for w in inside),
        }
    return {
        "companion": companion,
        "sim": whole,
        "sim_mission": mission_sim,
        "mission_window": span,
        "any_mission_window": mission_window(per_drone, every=False),
    }


def _start_companions(opt: SilOptions, procs: ProcessGroup) -> None:
    """Write each drone's config and start its companion, at most BOOTING_AT_ONCE booting at a time.
    A child that dies stops the launch (start_swarm then reports it)."""
    booting: list[tuple[Path, int, float]] = []  # (its log, the log's size before, when started)
    for i in range(opt.scenario.swarm.drones):
        while len(booting) >= BOOTING_AT_ONCE:
            booting = [b for b in booting if not _booted(b[0], b[1]) and time.monotonic() - b[2] < BOOT_WAIT_S]
            if len(booting) >= BOOTING_AT_ONCE:
                if _dead(procs) is not None:
                    return
                time.sleep(0.05)
        log = opt.out / "logs" / f"companion-{i}.log"
        size = log.stat().st_size if log.exists() else 0
        _start_companion(opt, procs, i)
        booting.append((log, size, time.monotonic()))


def _start_companion(opt: SilOptions, procs: ProcessGroup, i: int) -> None:
    """Write drone i's config and start its companion (again, after a `kill` fault: same config, same logs)."""
    cfg_path = opt.out / "configs" / f"drone-{i}.toml"
    cfg_path.write_text(tomli_w.dumps(companion_config(opt, i)))
    log = opt.out / "logs" / f"companion-{i}.log"
    procs.start(f"drone-{i}", "companion.daemon.main", ["--config", str(cfg_path)], log)


def _booted(log: Path, size_before: int) -> bool:
    """The companion printed its first phase change: imports done, bus and link open, autopilot heard."""
    try:
        return log.stat().st_size > size_before
    except OSError:
        return False


def _dead(procs: ProcessGroup) -> str | None:
    dead = procs.dead()
    return "process exited early: " + "; ".join(_death(procs, name, code) for name, code in dead) if dead else None


def _death(procs: ProcessGroup, name: str, code: int) -> str:
    """Which process, for which drone, its exit code and where its log ends."""
    drone = f" (drone {name[4:]}'s PX4 SITL)" if name.startswith("px4-") and name[4:].isdigit() else ""
    return f"{name}{drone} exited with code {code}, {procs.log_tail(name)}"


def _watch_flight(
    opt: SilOptions,
    procs: ProcessGroup,
    truth_path: Path,
    ctl: SwarmControl,
    report: Callable[[Progress], None] | None,
    injector: FaultInjector,
) -> str:
    """Why the flight ended: all past the goal, a collision, a dead process, every drone stopped, the timeout."""
    n = opt.scenario.swarm.drones
    watch = Watch(
        truth_path, opt.scenario, frozenset(d for f in opt.faults if f.kind in LEAVES_SWARM for d in f.targets(n))
    )
    limit = _timeout(opt.scenario, opt.timeout_s)
    deadline = time.monotonic() + limit
    next_report = time.monotonic()
    while True:
        if (reason := watch.poll() or _dead(procs)) is not None:
            return reason
        if time.monotonic() > deadline:
            return f"timeout after {limit:.0f} s"
        injector.poll(ctl, None)
        if time.monotonic() >= next_report:
            answers = ctl.status(timeout=0.2)
            injector.poll(ctl, answers)
            statuses = answers.values()
            phases = {s.phase for s in statuses}
            # all done: the truth log (a moment behind the bus) is about to say they are past the goal line
            if len(answers) == opt.scenario.swarm.drones and phases <= STOPPED_PHASES and phases != {"done"}:
                return "every drone stopped flying (" + ", ".join(sorted(phases)) + ")"
            if report is not None:
                report(
                    Progress(
                        watch.latest_t - float(watch.rows[0]["t"]) if watch.rows else 0.0,
                        dict(collections.Counter(s.ctl_mode for s in statuses if s.phase == "mission")),
                        dict(collections.Counter(s.phase for s in statuses)),
                        watch.min_separation,
                        watch.min_clearance,
                    )
                )
            next_report = time.monotonic() + PROGRESS_S
        time.sleep(POLL_S)


def start_swarm(ctl: SwarmControl, opt: SilOptions, procs: ProcessGroup, info: dict) -> str | None:
    """`swarm-ctl start` for the whole swarm once every drone waits for it; why not, or None when all accepted."""
    n = opt.scenario.swarm.drones
    limit = max(DRONES_READY_TIMEOUT_S, DRONES_READY_S_PER_DRONE * n)
    t0 = time.monotonic()
    while True:
        statuses = ctl.status(timeout=1.0)
        if len(statuses) == n and all(s.phase == "wait_start" for s in statuses.values()):
            break
        if (dead := _dead(procs)) is not None:
            return dead
        if time.monotonic() - t0 > limit:
            seen = {i: s.phase for i, s in statuses.items()}
            return f"drones not ready to start within {limit:.0f} s (phases: {seen})"
        time.sleep(POLL_S)
    info["ready_s"] = round(time.monotonic() - t0, 2)
    t1 = time.monotonic()
    info["started_at"] = time.time()  # wall clock: the swarm's start, from which --fault times count
    acks = ctl.send(ctl.command("start"), set(range(n)), timeout=5.0)
    info["acked_s"] = round(time.monotonic() - t1, 3)
    info["acks"] = {i: {"accepted": a.accepted, "why": a.why} for i, a in acks.items()}
    refused = [i for i in range(n) if i not in acks or not acks[i].accepted]
    return f"start not accepted by drones {refused}" if refused else None


def _interrupt(*_: object) -> None:
    raise KeyboardInterrupt


def _wait_ready(proc: subprocess.Popen, log_path: Path, ready_prefix: bytes, what: str) -> None:
    """Block until the child prints its ready line; then keep draining its stdout into its log."""
    ready = threading.Event()

    def pump() -> None:
        assert proc.stdout is not None
        with log_path.open("ab") as log:
            for line in proc.stdout:
                if line.startswith(ready_prefix):
                    ready.set()
                log.write(line)
                log.flush()

    threading.Thread(target=pump, name=f"{what}-stdout", daemon=True).start()
    end = time.monotonic() + SIM_READY_TIMEOUT_S
    while not ready.wait(0.1):
        if proc.poll() is not None:
            detail = _last_line(log_path)
            raise UserError(f"{what} exited with code {proc.returncode} before it was ready: {detail}")
        if time.monotonic() > end:
            raise UserError(f"{what} did not report ready within {SIM_READY_TIMEOUT_S:.0f} s (see {log_path})")


def _last_line(path: Path) -> str:
    lines = [ln for ln in path.read_text(errors="replace").splitlines() if ln.strip()] if path.exists() else []
    return lines[-1] if lines else "no output"
