"""PX4's multicopter position controller (mc_pos_control), one instance per simulated vehicle.

position P -> velocity PID -> acceleration -> thrust vector (tilt-limited) -> attitude and
collective thrust. The attitude, rate and motor loops run inside JSBSim at the physics rate
(`jsbsim/aircraft/quadrotor/quadrotor.xml`); this outer part runs once per tick. It is
plain float arithmetic on purpose: a numpy version over the whole fleet cost 270 us per
tick for one vehicle (array overhead on 3-vectors) against about 15 us here, and still
lost at 50 vehicles once the physics is counted. Gains and limits are the vehicle's PX4
parameters (`sim_bridge.sim.params`), read every tick so a PARAM_SET takes effect at once.
Targets follow PX4's trajectory setpoint: NaN components are not set.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from sim_bridge.sim.params import Params
from sim_bridge.sim.setpoint import Target

GRAVITY = 9.80665


@dataclass(frozen=True)
class AttitudeCommand:
    """What the inner loops receive: NED roll and pitch (rad), yaw rate (rad/s), collective 0..1."""

    roll: float = 0.0
    pitch: float = 0.0
    yaw_rate: float = 0.0
    thrust: float = 0.0


MOTORS_OFF = AttitudeCommand()


def _clip(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


def _limit_xy(x: float, y: float, limit: float) -> tuple[float, float]:
    n = math.hypot(x, y)
    return (x * limit / n, y * limit / n) if n > limit else (x, y)


def _or0(x: float) -> float:
    return x if x == x else 0.0  # NaN (not set) -> 0, for feed-forward terms


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


class PositionControl:
    """One vehicle's outer loops; the state is the velocity integrator."""

    def __init__(self) -> None:
        self.vel_int = [0.0, 0.0, 0.0]

    def step(
        self,
        target: Target | None,
        p: Params,
        pos: Sequence[float],
        vel: Sequence[float],
        acc: Sequence[float],
        yaw: float,
        landed: bool,
        dt: float,
    ) -> AttitudeCommand:
        if target is None:  # disarmed: motors off, integrators cleared
            self.vel_int = [0.0, 0.0, 0.0]
            return MOTORS_OFF
        # position P with velocity feed-forward; a velocity alone where no position is set
        gains = (p.pos_gain_xy, p.pos_gain_xy, p.pos_gain_z)
        vsp = [
            k * (tp - x) + _or0(tv) if tp == tp else tv
            for k, tp, tv, x in zip(gains, target.pos, target.vel, pos, strict=True)
        ]
        vmax_xy = (
            min(p.max_speed_xy, target.max_speed_xy) if target.max_speed_xy == target.max_speed_xy else p.max_speed_xy
        )
        vmax_up = (
            min(p.max_speed_up, target.max_speed_up) if target.max_speed_up == target.max_speed_up else p.max_speed_up
        )
        if vsp[0] == vsp[0] and vsp[1] == vsp[1]:
            vsp[0], vsp[1] = _limit_xy(vsp[0], vsp[1], vmax_xy)
        if vsp[2] == vsp[2]:
            vsp[2] = _clip(vsp[2], -p.max_speed_down, vmax_up)

        # velocity PID, D on the measured acceleration (PX4 differentiates the estimate)
        kp, ki, kd = (
            (p.vel_p_xy, p.vel_p_xy, p.vel_p_z),
            (p.vel_i_xy, p.vel_i_xy, p.vel_i_z),
            (p.vel_d_xy, p.vel_d_xy, p.vel_d_z),
        )
        err = [s - v if s == s else 0.0 for s, v in zip(vsp, vel, strict=True)]
        a = [
            (kp[i] * err[i] + ki[i] * self.vel_int[i] - kd[i] * acc[i] if vsp[i] == vsp[i] else 0.0)
            + _or0(target.acc[i])
            for i in range(3)
        ]
        ax, ay = _limit_xy(a[0], a[1], p.max_accel_xy)
        az = _clip(a[2], -p.max_accel_down, p.max_accel_up)

        # thrust vector: specific force, tilt-limited, collective scaled by the hover thrust
        fz = max(az + GRAVITY, 0.1 * GRAVITY)
        fx, fy = _limit_xy(ax, ay, fz * math.tan(p.tilt_max))
        norm = math.sqrt(fx * fx + fy * fy + fz * fz)
        raw = p.hover_thrust * norm / GRAVITY
        thrust = _clip(raw, p.thrust_min, p.thrust_max)

        # anti-windup: integrate only in flight and while the thrust is not saturated
        if not landed and thrust == raw:
            self.vel_int = [vi + e * dt for vi, e in zip(self.vel_int, err, strict=True)]

        # attitude from the thrust direction and the heading (ENU force -> NED roll / pitch)
        c, s = math.cos(yaw), math.sin(yaw)
        fwd, right = fy * c + fx * s, -fy * s + fx * c
        roll = math.asin(_clip(right / norm, -1.0, 1.0))
        pitch = math.atan2(-fwd, fz)
        if target.yaw == target.yaw:
            rate = _clip(p.yaw_gain * _wrap(target.yaw - yaw), -p.max_yaw_rate, p.max_yaw_rate)
        else:
            rate = _or0(target.yaw_rate)
        return AttitudeCommand(roll, pitch, rate, thrust)
