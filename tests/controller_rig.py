"""What the controllers' single-tick tests build: bundled scenarios, observations, neighbour states, walls."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from companion.control.types import NeighbourState, Observation
from companion.scenario import Scenario, load_scenario

SCENARIOS = Path(__file__).resolve().parent.parent / "configs" / "scenarios"


def scenario(name: str, shape: str | None = None) -> Scenario:
    """A bundled scenario by name, optionally with another formation shape."""
    sc = load_scenario(SCENARIOS / f"{name}.toml")
    return (
        sc if shape is None else sc.model_copy(update={"formation": sc.formation.model_copy(update={"shape": shape})})
    )


def obs(position=(0.0, 3.0, 5.0), velocity=(0.0, 0.0, 0.0), neighbours=(), points=None, t=0.0) -> Observation:
    """An observation at t; no points: nothing sensed."""
    return Observation(
        t=t,
        position=np.array(position, float),
        velocity=np.array(velocity, float),
        neighbours=tuple(neighbours),
        obstacle_points=np.zeros((0, 2)) if points is None else np.asarray(points, float),
    )


def nb(i, position, velocity=(1.0, 0.0, 0.0), t=0.0, trajectory=None) -> NeighbourState:
    """Neighbour i's shared state at t; a trajectory is its prediction at 0.3 s steps (none: constant velocity)."""
    traj = np.zeros((0, 3)) if trajectory is None else np.asarray(trajectory, float)
    return NeighbourState(
        i, t, np.array(position, float), np.array(velocity, float), trajectory=traj, trajectory_dt=0.3
    )


def wall(x0, x1, y, n=41) -> np.ndarray:
    """(n, 2) returns along the line y from x0 to x1 (u_ref = +x: a wall beside the track)."""
    return np.column_stack([np.linspace(x0, x1, n), np.full(n, y)])
