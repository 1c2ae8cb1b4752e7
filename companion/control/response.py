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

That slow pole is what a controller cannot live with: a drone that pushed towards a wall and is
told to back off creeps on into it while the integrator unwinds (seen in the evaluation on
passage 2: commanded -0.2 m/s, still at +0.05 m/s a second later). The companion knows the
integrator exactly up to its value at the start: PX4 integrates ki (c - v) of the very setpoints
the companion sent and the velocity it reports. `ResponseShaper` keeps that sum and adds
(drag v - i) / kp to every setpoint, which cancels the drag and the integrator in the equation
above: what remains is (1 + kd) dv/dt = kp (c - v), a first-order lag of (1 + kd) / kp = 0.67 s
after the delay. The safety filter's barriers count on that lag (`latency`); the evaluation's
lagged plant is the unshaped model, so the shaping is tested too.

A controller whose plan wants its next velocity one plan step h on (PRC: h 0.3 s) gets only
1 - e^(-h / lag) = 36 % of the change by then, and falls behind its plan: PRC alone went into
the walls of passage 2 in 5 flights of 10. `shape(..., reach_s=h)` therefore leads the setpoint,
after the safety filter has checked the velocity wanted: from v, c held for h gives
c + (v - c) e^(-h / lag), so c = v + (wanted - v) / (1 - e^(-h / lag)). (Leading before the filter
made the filter cut the led setpoint as if it were the velocity: drones pushed aside into the
pockets at passage 2's choke, 7 flights of 10 stalled.)
"""

from __future__ import annotations

import math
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

    @property
    def lag(self) -> float:
        """The first-order time constant left once drag and integrator are cancelled (`ResponseShaper`), s."""
        return (1.0 + self.kd) / self.kp

    @property
    def latency(self) -> float:
        """The delay plus that lag: when a shaped setpoint step is about two thirds done, s."""
        return self.delay + self.lag

    def creep(self, v: np.ndarray | float) -> np.ndarray:
        """How far a vehicle cruising at v still goes when told to stop: the delay, then the integrator unwinding."""
        v = np.asarray(v, dtype=float)
        return v * self.delay + self.cruise_integrator(v) / self.ki


PX4_DEFAULT = VelocityResponse()
# A vehicle whose velocity is the setpoint at once (the evaluation's ideal plant): nothing to shape, no lag to count on.
IMMEDIATE = VelocityResponse(kp=math.inf, ki=0.0, kd=0.0, drag=0.0, delay=0.0)


class ResponseShaper:
    """Turns a horizontal velocity setpoint for the first-order lag into the setpoint PX4's loop needs for it.

    `integral` is the companion's copy of PX4's velocity integrator since offboard began (zero then: PX4
    hovered, its integrator holding no horizontal force but a steady wind's, which it keeps carrying).
    Call `shape` once per sent setpoint and `sent` with what was finally sent."""

    def __init__(self, response: VelocityResponse) -> None:
        self.response = response
        self.integral = np.zeros(2)
        self._last: tuple[np.ndarray, float] | None = None  # the setpoint sent and when

    def reset(self) -> None:
        self.integral = np.zeros(2)
        self._last = None

    def shape(self, command: np.ndarray, velocity: np.ndarray, now: float, reach_s: float | None = None) -> np.ndarray:
        """(3,) setpoint: `command` (3,) led to be reached within `reach_s` (if given) and with (drag v - i) / kp
        added horizontally; the integral first takes in the previous setpoint's effect up to `now`."""
        r, v = self.response, np.asarray(velocity, dtype=float)[:2]
        if self._last is not None:
            c, at = self._last
            self.integral = self.integral + r.ki * (c - v) * min(max(now - at, 0.0), 1.0)
        out = np.asarray(command, dtype=float).copy()
        if reach_s is not None and reach_s > 0.0 and r.lag > 0.0:
            out[:2] = v + (out[:2] - v) / -np.expm1(-reach_s / r.lag)
        out[:2] += (r.drag * v - self.integral) / r.kp
        return out

    def sent(self, setpoint: np.ndarray, now: float) -> None:
        self._last = (np.asarray(setpoint, dtype=float)[:2].copy(), now)
