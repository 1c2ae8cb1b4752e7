"""The controller interface: Observation in, Decision out.

Everything is in the shared ENU frame (metres, seconds). A controller instance may
keep state between ticks (a warm start, a mode filter) but never touches I/O.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Protocol

import numpy as np

from companion.control.formation import formation_offsets
from companion.control.response import PX4_DEFAULT, VelocityResponse
from companion.mission import FormationSpec, MissionSpec, VehicleSpec

Mode = Literal["formation", "tailgating"]


@dataclass(frozen=True)
class NeighbourState:
    """What a neighbour last shared. `trajectory[k]` is its predicted position at t + (k+1)*trajectory_dt."""

    drone_id: int
    t: float
    position: np.ndarray  # (3,)
    velocity: np.ndarray  # (3,)
    mode: Mode = "formation"
    kappa: float = 1.0
    trajectory: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    trajectory_dt: float = 0.0
    # its companion flies it, behind its own safety filter; False: handed to its autopilot (holding, landing,
    # at the goal, not yet started), which neither follows the trajectory nor makes room
    cooperative: bool = True
    # started and on its way into the mission (arming, taking off, entering the flying mode): the others wait for it
    starting: bool = False
    # waiting before a passage too narrow for its position uncertainty: the others in the mission wait too
    waiting: bool = False

    def position_at(self, t: float) -> np.ndarray:
        """Where this neighbour is expected at time t: its shared prediction, else constant velocity."""
        age = t - self.t
        if len(self.trajectory) and self.trajectory_dt > 0.0:
            times = self.t + self.trajectory_dt * np.arange(0, len(self.trajectory) + 1)
            path = np.vstack([self.position, self.trajectory])
            if age <= times[-1] - self.t:
                return np.array([np.interp(t, times, path[:, a]) for a in range(3)])
            return path[-1] + self.velocity * (t - times[-1])
        return self.position + self.velocity * age

    def positions_at(self, times: np.ndarray) -> np.ndarray:
        """(T, 3) `position_at` for each of `times` in one numpy pass (an MPC asks for a whole horizon)."""
        ts = np.asarray(times, dtype=float).reshape(-1)
        pos, vel = np.asarray(self.position, dtype=float), np.asarray(self.velocity, dtype=float)
        if len(self.trajectory) and self.trajectory_dt > 0.0:
            grid = self.t + self.trajectory_dt * np.arange(0, len(self.trajectory) + 1)
            path = np.vstack([pos, self.trajectory])
            out = np.column_stack([np.interp(ts, grid, path[:, a]) for a in range(3)])
            late = ts - self.t > grid[-1] - self.t
            out[late] = path[-1] + np.outer(ts[late] - grid[-1], vel)
            return out
        return pos + np.outer(ts - self.t, vel)


@dataclass(frozen=True)
class Observation:
    t: float  # seconds on the shared clock
    position: np.ndarray  # (3,) ENU, shared frame
    velocity: np.ndarray  # (3,) ENU
    neighbours: tuple[NeighbourState, ...] = ()
    obstacle_points: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # (M, 2) ENU
    position_sigma: float = 0.0  # horizontal 1-sigma of `position` as the autopilot estimates it, m
    # (2,) how fast `position` has lately moved beyond what `velocity` says, m/s: an estimator's position and
    # velocity need not agree (PX4's EKF2 pulls its position to the fix and its velocity lags), and a barrier
    # on the position must count on the rate the position really changes at
    drift: np.ndarray = field(default_factory=lambda: np.zeros(2))


@dataclass(frozen=True)
class Decision:
    velocity: np.ndarray  # (3,) ENU velocity command, already bounded by the controller
    trajectory: np.ndarray  # (K, 3) predicted positions at t + (k+1)*trajectory_dt
    trajectory_dt: float
    mode: Mode
    kappa: float
    status: str = "ok"  # "ok", or why the command is a fallback
    solve_time_s: float = 0.0
    diagnostics: dict[str, float] = field(default_factory=dict)
    # the velocity is wanted this soon, s (a plan's next step), not after the autopilot's lag; None: as it comes
    reach_s: float | None = None


@dataclass(frozen=True)
class ControllerSetup:
    """Everything a controller needs to know about the mission and this drone, fixed for a flight."""

    drone_id: int
    offsets: np.ndarray  # (n, 2) formation slots [forward, left], row i drone i's (formation.slots applied)
    u_ref: np.ndarray  # (2,) unit travel direction, ENU
    v_ref: float
    altitude: float
    radius: float
    sensing_range: float
    max_speed: float
    max_accel: float
    dt: float  # control period, s
    response: VelocityResponse = PX4_DEFAULT  # how the autopilot's velocity loop follows a setpoint


def checked_geometry(setup: ControllerSetup) -> tuple[np.ndarray, np.ndarray]:
    """The setup's (n, 2) slot offsets and unit travel direction; ValueError when they cannot be flown."""
    offsets = np.asarray(setup.offsets, dtype=float)
    if offsets.ndim != 2 or offsets.shape[1] != 2 or not 0 <= setup.drone_id < len(offsets):
        raise ValueError(f"drone_id {setup.drone_id} has no slot in offsets of shape {offsets.shape}")
    u = np.asarray(setup.u_ref, dtype=float)[:2]
    if not np.all(np.isfinite(u)) or np.hypot(*u) < 1e-9:
        raise ValueError("u_ref must be a finite non-zero 2-D vector")
    return offsets, u / np.hypot(*u)


def controller_setup(
    drone_id: int,
    size: int,
    mission: MissionSpec,
    formation: FormationSpec,
    vehicle: VehicleSpec,
    dt: float,
) -> ControllerSetup:
    """The setup of drone `drone_id` in a swarm of `size`, from the sections scenarios and configs share."""
    return ControllerSetup(
        drone_id=drone_id,
        offsets=formation_offsets(formation, size),
        u_ref=mission.u_ref,
        v_ref=mission.speed,
        altitude=mission.altitude,
        radius=vehicle.radius,
        sensing_range=vehicle.sensing_range,
        max_speed=vehicle.max_speed,
        max_accel=vehicle.max_accel,
        dt=dt,
        response=vehicle.response.model(),
    )


class Controller(Protocol):
    name: str

    def decide(self, obs: Observation) -> Decision: ...
