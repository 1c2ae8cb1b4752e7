"""A small in-process closed loop for controller tests: n controllers, an ideal plant, a ray-cast lidar.

Plant: double integrator whose velocity tracks the commanded velocity first-order
(time constant tau, acceleration bounded), integrated in substeps. Lidar: n_rays
beams over 360 degrees against the scenario polygons. Neighbours receive each
other's NeighbourState `neighbour_delay` ticks late; commands can be applied
`command_delay` ticks late, to stand in for the SIL's extra latency.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from companion.control.types import Controller, ControllerSetup, NeighbourState, Observation, controller_setup
from companion.geometry import distance_to_edges, polygon_edges, ray_distances
from companion.scenario import Scenario


def setups_for(scenario: Scenario, dt: float = 0.1) -> list[ControllerSetup]:
    n = scenario.swarm.drones
    return [controller_setup(i, n, scenario.mission, scenario.formation, scenario.vehicle, dt) for i in range(n)]


def with_seed(scenario: Scenario, seed: int) -> Scenario:
    return scenario.model_copy(update={"swarm": scenario.swarm.model_copy(update={"seed": seed})})


@dataclass
class Flight:
    t: np.ndarray  # (T,)
    positions: np.ndarray  # (T, n, 3) at each tick, before the command
    modes: np.ndarray  # (T, n) str
    kappas: np.ndarray  # (T, n)
    widths: np.ndarray  # (T, n), -1 when none
    solve_times: np.ndarray  # (T, n)
    commands: np.ndarray  # (T, n, 3)
    done: bool  # every drone crossed the goal line
    samples: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 3)))  # plant positions at every substep

    def min_separation(self) -> float:
        p = self.samples[..., :2]
        d = np.linalg.norm(p[:, :, None] - p[:, None, :], axis=-1)
        n = p.shape[1]
        d[:, np.arange(n), np.arange(n)] = np.inf
        return float(d.min())

    def min_clearance(self, scenario: Scenario) -> float:
        edges = polygon_edges(scenario.polygons())
        return float(distance_to_edges(self.samples[..., :2].reshape(-1, 2), edges).min())

    def travel_time(self, goal: float, u_ref: np.ndarray) -> float:
        along = self.positions[..., :2] @ u_ref
        crossed = np.all(along >= goal, axis=1)
        return float(self.t[np.argmax(crossed)]) if crossed.any() else float("inf")


def fly(
    scenario: Scenario,
    make: Callable[[ControllerSetup], Controller],
    *,
    dt: float = 0.1,
    tau: float = 0.3,
    plant_accel: float = 3.0,
    substeps: int = 5,
    n_rays: int = 72,
    range_noise: float = 0.0,
    neighbour_delay: int = 1,
    command_delay: int = 0,
    timeout: float | None = None,
    seed: int = 0,
) -> Flight:
    rng = np.random.default_rng(seed)
    setups = setups_for(scenario, dt)
    ctrls = [make(s) for s in setups]
    n = len(ctrls)
    u_ref = scenario.mission.u_ref
    goal = scenario.mission.goal_line
    edges = polygon_edges(scenario.polygons())
    angles = np.linspace(0.0, 2.0 * np.pi, n_rays, endpoint=False)
    rs = scenario.vehicle.sensing_range
    pos = np.column_stack([scenario.start_positions(), np.full(n, scenario.mission.altitude)])
    vel = np.zeros((n, 3))
    published: list[list[NeighbourState]] = []
    pending: list[np.ndarray] = []  # commands waiting to be applied
    log: dict[str, list] = {k: [] for k in ("t", "p", "mode", "kappa", "w", "st", "cmd")}
    samples = [pos.copy()]
    steps = int((timeout or scenario.mission.timeout_s) / dt)
    done = False
    for k in range(steps):
        t = k * dt
        seen = published[-neighbour_delay] if len(published) >= neighbour_delay else []
        now, cmds = [], np.zeros((n, 3))
        row = {"mode": [], "kappa": [], "w": [], "st": []}
        for i, ctrl in enumerate(ctrls):
            d = ray_distances(pos[i], angles, edges, rs)
            if range_noise > 0.0:
                d = d + rng.normal(0.0, range_noise, d.shape)
            hit = np.isfinite(d)
            pts = pos[i, :2] + d[hit, None] * np.column_stack([np.cos(angles[hit]), np.sin(angles[hit])])
            obs = Observation(
                t=t,
                position=pos[i].copy(),
                velocity=vel[i].copy(),
                neighbours=tuple(s for s in seen if s.drone_id != i),
                obstacle_points=pts,
            )
            dec = ctrl.decide(obs)
            cmds[i] = dec.velocity
            now.append(
                NeighbourState(
                    i, t, pos[i].copy(), vel[i].copy(), dec.mode, dec.kappa, dec.trajectory, dec.trajectory_dt
                )
            )
            row["mode"].append(dec.mode)
            row["kappa"].append(dec.kappa)
            row["w"].append(dec.diagnostics.get("width", -1.0))
            row["st"].append(dec.solve_time_s)
        published.append(now)
        published = published[-(neighbour_delay + 1) :]
        log["t"].append(t)
        log["p"].append(pos.copy())
        log["cmd"].append(cmds.copy())
        for key in row:
            log[key].append(row[key])
        if np.all(pos[:, :2] @ u_ref >= goal):
            done = True
            break
        pending.append(cmds)
        applied = pending.pop(0) if len(pending) > command_delay else np.zeros((n, 3))
        h = dt / substeps
        for _ in range(substeps):
            acc = (applied - vel) / tau
            norm = np.linalg.norm(acc, axis=1, keepdims=True)
            acc = np.where(norm > plant_accel, acc * plant_accel / np.maximum(norm, 1e-12), acc)
            pos = pos + vel * h + 0.5 * acc * h * h
            vel = vel + acc * h
            samples.append(pos.copy())
    return Flight(
        t=np.array(log["t"]),
        positions=np.array(log["p"]),
        modes=np.array(log["mode"]),
        kappas=np.array(log["kappa"]),
        widths=np.array(log["w"]),
        solve_times=np.array(log["st"]),
        commands=np.array(log["cmd"]),
        done=done,
        samples=np.array(samples),
    )
