"""Point-mass multirotor in the shared ENU frame: what PX4's velocity loop looks like from outside.

A real multirotor under PX4 tracks a velocity setpoint roughly as a first-order lag with
bounded acceleration and speed; that is all the companion can observe, so that is all we
model (no attitude dynamics). The ground is the plane z = 0 of the shared frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

GRAVITY = 9.81
GROUND_Z = 0.0


@dataclass(frozen=True)
class Limits:
    """Velocity-loop envelope (PX4 defaults: MPC_XY_VEL_MAX, MPC_Z_VEL_MAX_UP/DN, MPC_ACC_HOR)."""

    tau: float = 0.3  # velocity tracking time constant, s
    max_speed_xy: float = 5.0
    max_speed_up: float = 3.0
    max_speed_down: float = 1.5
    max_accel_xy: float = 3.0
    max_accel_z: float = 4.0


def _clip_norm(v: np.ndarray, limit: float) -> np.ndarray:
    n = math.hypot(float(v[0]), float(v[1]))
    return v * (limit / n) if n > limit else v


class PointMass:
    """Position, velocity and last acceleration (ENU, m, m/s, m/s^2); explicit Euler at small dt."""

    def __init__(self, pos: np.ndarray, limits: Limits = Limits()) -> None:
        self.limits = limits
        self.pos = np.array(pos, dtype=float)
        self.vel = np.zeros(3)
        self.acc = np.zeros(3)

    @property
    def on_ground(self) -> bool:
        return self.pos[2] <= GROUND_Z + 1e-3 and self.vel[2] <= 1e-6

    def step(self, v_cmd: np.ndarray | None, dt: float) -> None:
        """Track v_cmd (ENU) when powered; v_cmd None means motors off (falls, then sits)."""
        lim = self.limits
        if v_cmd is None:
            acc = np.array([0.0, 0.0, -GRAVITY])  # the ground contact below stops it
        else:
            v = _clip_norm(np.array(v_cmd, dtype=float), lim.max_speed_xy)
            v[2] = min(max(v[2], -lim.max_speed_down), lim.max_speed_up)
            acc = (v - self.vel) / lim.tau
            acc[:2] = _clip_norm(acc[:2], lim.max_accel_xy)
            acc[2] = min(max(acc[2], -lim.max_accel_z), lim.max_accel_z)
        self.vel = self.vel + acc * dt
        self.pos = self.pos + self.vel * dt
        if self.pos[2] <= GROUND_Z:
            # ground contact: no sinking, no sliding unless the motors are lifting off
            self.pos[2] = GROUND_Z
            lifting = v_cmd is not None and v_cmd[2] > 0.0
            if not lifting:
                self.vel = np.zeros(3)
                acc = np.zeros(3)
            elif self.vel[2] < 0.0:
                self.vel[2] = 0.0
        self.acc = acc
