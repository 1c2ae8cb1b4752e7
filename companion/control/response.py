"""How the autopilot's velocity loop answers a velocity setpoint: the identified model every part shares.

PX4's multicopter velocity controller (mc_pos_control) is a PID on the velocity error with
the D term on the measured acceleration; against an airframe with linear drag (SIH's
SIH_KDV, per unit mass) one horizontal axis is, with c the commanded velocity:

    (1 + kd) dv/dt = kp (c - v) + i - drag v,    di/dt = ki (c - v)

after a pure delay (the attitude loop and the link). With PX4 v1.16's defaults
(MPC_XY_VEL_P_ACC 1.8, _I_ 0.4, _D_ 0.2) and SIH's drag (1 N per m/s on 1 kg) this fits the
reference steps recorded on PX4 SIH (../shared/px4-sih/reference, ground truth, 3 runs with
the EKF2 settings) within 0.069 m/s rms; a free least-squares fit moves the gains by less
than 0.1 and the rms by 0.003, and the best delay is 0.15 s. The slow pole (about
-0.15 /s) is the integrator holding the drag: told to stop from a cruise at speed w, the
vehicle creeps on until the integrator has unwound, i / ki = drag w / ki in all (2.5 m per
m/s), half of it in the first 5 s, as PX4 SIH does.

The prediction of PRC, the safety filter's stopping distances and the evaluation's lagged
plant all use this one model, so a controller tested in the evaluation brakes as early as
PX4 needs.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy.linalg import expm


@dataclass(frozen=True)
class VelocityResponse:
    """One horizontal axis of the autopilot's closed velocity loop (PX4 v1.16 defaults on SIH's airframe)."""

    kp: float = 1.8  # MPC_XY_VEL_P_ACC, 1/s
    ki: float = 0.4  # MPC_XY_VEL_I_ACC, 1/s^2
    kd: float = 0.2  # MPC_XY_VEL_D_ACC, dimensionless (acts on the measured acceleration)
    drag: float = 1.0  # linear drag per unit mass, 1/s (SIH_KDV / SIH_MASS)
    delay: float = 0.15  # s from a setpoint leaving the companion to the thrust acting on it

    @cached_property
    def matrices(self) -> tuple[np.ndarray, np.ndarray]:
        """Continuous-time (A, B) of the state (p, v, i) with input c."""
        m = 1.0 + self.kd
        a = np.array([[0.0, 1.0, 0.0], [0.0, -(self.kp + self.drag) / m, 1.0 / m], [0.0, -self.ki, 0.0]])
        b = np.array([0.0, self.kp / m, self.ki])
        return a, b

    def discrete(self, h: float) -> tuple[np.ndarray, np.ndarray]:
        """Exact zero-order-hold (Ad, Bd) over a step h: x_{k+1} = Ad x_k + Bd c_k, x = (p, v, i)."""
        a, b = self.matrices
        block = np.zeros((4, 4))
        block[:3, :3], block[:3, 3] = a * h, b * h
        e = expm(block)
        return e[:3, :3], e[:3, 3]

    def cruise_integrator(self, v: np.ndarray | float) -> np.ndarray:
        """The integrator state of a vehicle that has held velocity v for long: it carries the drag."""
        return self.drag * np.asarray(v, dtype=float)

    def time_constant(self) -> float:
        """The fast pole's time constant plus the delay: when a step is about two thirds done, s."""
        return self.delay + (1.0 + self.kd) / (self.kp + self.drag)

    def creep(self, v: np.ndarray | float) -> np.ndarray:
        """How far a vehicle cruising at v still goes when told to stop: the delay, then the integrator unwinding."""
        v = np.asarray(v, dtype=float)
        return v * self.delay + self.cruise_integrator(v) / self.ki


PX4_DEFAULT = VelocityResponse()
