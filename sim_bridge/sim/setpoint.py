"""What the flight modes ask of the cascaded controller, PX4's trajectory setpoint in our frame.

As in PX4's `trajectory_setpoint`, a component that is NaN is not set: a position set makes
the position loop run, a velocity alone (position NaN) feeds the velocity loop, an
acceleration alone is flown open loop (feed-forward when the others are set too).
Auto modes also narrow the speed limits, as PX4's flight tasks do. Vectors are shared ENU; `yaw` is NED heading (0 north, clockwise), as MAVLink carries it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

_NAN3 = (math.nan, math.nan, math.nan)


def _nan3() -> np.ndarray:
    return np.array(_NAN3)


@dataclass(frozen=True)
class Target:
    pos: np.ndarray = field(default_factory=_nan3)
    vel: np.ndarray = field(default_factory=_nan3)
    acc: np.ndarray = field(default_factory=_nan3)
    yaw: float = math.nan
    yaw_rate: float = math.nan
    max_speed_xy: float = math.nan  # constraints of an auto mode (NaN: the MPC_*_VEL_MAX limits)
    max_speed_up: float = math.nan

    @staticmethod
    def velocity(vel: np.ndarray, yaw: float = math.nan, yaw_rate: float = math.nan) -> Target:
        return Target(vel=np.asarray(vel, dtype=float), yaw=yaw, yaw_rate=yaw_rate)

    @staticmethod
    def position(pos: np.ndarray, yaw: float = math.nan) -> Target:
        return Target(pos=np.asarray(pos, dtype=float), yaw=yaw)
