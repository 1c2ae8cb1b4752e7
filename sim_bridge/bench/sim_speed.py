"""`swarm-sim bench`: how much faster than real time the simulator flies N vehicles on one core.

Each run builds the simulator as `swarm-sim` does (open-field scenario with N drones,
JSBSim at PHYSICS_HZ, PX4-like control at the 50 Hz tick, contact checks, every MAVLink
stream encoded by its endpoint; only the UDP send is left out), takes every vehicle off,
puts it in Offboard with a velocity setpoint at 20 Hz as a companion would, then times
`bench_s` simulated seconds of ticks back to back on a clock of its own. The real-time
factor is simulated time / wall time of the step loop (physics, flight control,
commanders, contacts); the MAVLink streams' encoding is timed apart and reported as a
second factor. The last line is JSON.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time

import numpy as np

from companion.errors import UserError
from companion.scenario import SCENARIO_DIR, load_scenario
from sim_bridge.sim.fleet import PHYSICS_HZ
from sim_bridge.sim.simulator import TICK_S, Simulator
from sim_bridge.sim.vehicle import Result

DEFAULT_COUNTS = (1, 10, 50)
GOALS = {1: 100.0, 10: 10.0, 50: 2.0}  # issue 4's real-time factor goals
SETPOINT_EVERY = 2  # ticks: 20 Hz at the 50 Hz tick


def _grid(n: int, spacing: float = 2.0) -> list[list[float]]:
    side = math.ceil(math.sqrt(n))
    return [[spacing * (i % side), spacing * (i // side)] for i in range(n)]


def _simulator(n: int) -> Simulator:
    base = load_scenario(SCENARIO_DIR / "open-field.toml").model_dump()
    base["swarm"] = {"drones": n, "start_positions": _grid(n)}
    scenario = type(load_scenario(SCENARIO_DIR / "open-field.toml")).model_validate(base)
    return Simulator(scenario, base_port=40000)  # sockets are never opened


def _fly(sim: Simulator, ticks: int, clock: list[float], velocity: np.ndarray | None, times: list[tuple]) -> None:
    """Tick back to back; per tick the wall time of the step loop and of the MAVLink streams."""
    for k in range(ticks):
        clock[0] += TICK_S
        now = clock[0]
        if velocity is not None and k % SETPOINT_EVERY == 0:
            for v in sim.vehicles:
                v.velocity_setpoint(now, velocity)
        t0 = time.perf_counter()
        sim.step(now)
        t1 = time.perf_counter()
        sim.send_streams(now)
        times.append((t1 - t0, time.perf_counter() - t1))


def run_one(n: int, bench_s: float) -> dict:
    sim = _simulator(n)
    clock = [sim.fleet.t]
    for v in sim.vehicles:
        if v.arm(clock[0]) != Result.ACCEPTED or v.takeoff(clock[0], 3.0) != Result.ACCEPTED:
            raise RuntimeError("bench vehicle refused to take off")
    warm: list[tuple] = []
    _fly(sim, round(8.0 / TICK_S), clock, None, warm)
    _fly(sim, round(1.2 / TICK_S), clock, np.zeros(3), warm)
    for v in sim.vehicles:
        v.set_mode("offboard", clock[0])
    times: list[tuple] = []
    sent0 = sum(ep.tx.total_packets_sent for ep in sim.endpoints)
    _fly(sim, round(bench_s / TICK_S), clock, np.array([0.0, 0.5, 0.0]), times)
    flying = sum(v.mode == "offboard" and not v.crashed for v in sim.vehicles)
    step, streams = (np.array(times) * 1e3).T
    return {
        "vehicles": n,
        "real_time_factor": round(bench_s / (step.sum() * 1e-3), 2),
        "real_time_factor_with_mavlink": round(bench_s / ((step + streams).sum() * 1e-3), 2),
        "physics_hz": PHYSICS_HZ,
        "tick_hz": 1.0 / TICK_S,
        "sim_s": bench_s,
        "step_p50_ms": round(float(np.percentile(step, 50)), 3),
        "step_p99_ms": round(float(np.percentile(step, 99)), 3),
        "streams_p50_ms": round(float(np.percentile(streams, 50)), 3),
        "messages_per_s": round((sum(ep.tx.total_packets_sent for ep in sim.endpoints) - sent0) / bench_s, 1),
        "flying": flying,
        "goal": GOALS.get(n),
    }


def _args(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="swarm-sim bench", description=__doc__.splitlines()[0])
    p.add_argument("--vehicles", type=int, default=None, help="one run with N vehicles (default: 1, 10 and 50)")
    p.add_argument("--seconds", type=float, default=20.0, help="simulated seconds timed per run (default: 20)")
    a = p.parse_args(argv)
    if a.vehicles is not None and not 1 <= a.vehicles <= 64:
        raise UserError(f"--vehicles {a.vehicles}: between 1 and 64")
    if not a.seconds > 0:
        raise UserError(f"--seconds {a.seconds}: must be positive")
    return a


def main(argv: list[str]) -> int:
    a = _args(argv)
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})  # one core, as the goal is stated
    results = []
    for n in (a.vehicles,) if a.vehicles is not None else DEFAULT_COUNTS:
        r = run_one(n, a.seconds)
        results.append(r)
        goal = f"  (goal >= {r['goal']:g}x)" if r["goal"] else ""
        print(
            f"{n:3d} vehicles: real-time factor {r['real_time_factor']:7.1f}x{goal}, "
            f"{r['real_time_factor_with_mavlink']:.1f}x with MAVLink encoding   "
            f"step p50 {r['step_p50_ms']:.3f} ms  p99 {r['step_p99_ms']:.3f} ms   "
            f"(JSBSim {PHYSICS_HZ:g} Hz, control {1 / TICK_S:g} Hz, {r['flying']}/{n} flying)",
            flush=True,
        )
    print(json.dumps(results[0] if a.vehicles is not None else {"runs": results}))
    return 0
