"""PX4's multicopter position controller (mc_pos_control), one instance per simulated vehicle.

The structure of PX4 v1.16's PositionControl: position P with velocity feed-forward ->
velocity PID with the D term on the (low-passed) velocity derivative -> acceleration ->
thrust vector (tilt-limited, vertical acceleration decoupled from the tilt, scaled by the
hover thrust) -> vertical priority with a horizontal thrust margin -> attitude and
collective thrust. Anti-windup as PX4's: vertically no integration into a saturated
collective; horizontally a tracking anti-windup (gain 2 / kp) that unwinds the integrator by
what the limits cut off. The attitude, rate and motor loops run inside JSBSim at the physics rate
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
from enum import IntEnum

from sim_bridge.sim.params import Params
from sim_bridge.sim.setpoint import Target

GRAVITY = 9.80665
HOVER_ESTIMATE_TAU_S = 2.0  # how fast the hover thrust estimate settles (PX4's converges within seconds)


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


class TakeoffState(IntEnum):
    DISARMED = 0
    SPOOLUP = 1
    READY = 2
    RAMPUP = 3
    FLIGHT = 4


class Takeoff:
    """PX4's takeoff handling (mc_pos_control's TakeoffHandling): the climb-rate limit of every mode.

    Armed, the motors spool up for COM_SPOOLUP_TIME; until a setpoint asks to climb the limit is
    -g / MPC_Z_VEL_P_ACC (a descent: no thrust, the vehicle stays on the ground); then it ramps over
    MPC_TKO_RAMP_T to the mode's climb rate, the vehicle lifting off once it turns upward.
    Landed again, it waits for the next takeoff."""

    def __init__(self) -> None:
        self.state = TakeoffState.DISARMED
        self._armed_s = 0.0
        self._progress = 0.0

    def climb_limit(self, armed: bool, landed: bool, want: bool, desired: float, p: Params, dt: float) -> float:
        low = -GRAVITY / p.vel_p_z
        if not armed:
            self.state, self._armed_s = TakeoffState.DISARMED, 0.0
            return low
        self._armed_s += dt
        if self.state == TakeoffState.DISARMED:
            self.state = TakeoffState.SPOOLUP
        if self.state == TakeoffState.SPOOLUP and self._armed_s >= p.spoolup_s:
            self.state = TakeoffState.READY
        if self.state in (TakeoffState.SPOOLUP, TakeoffState.READY) and not landed:
            self.state = TakeoffState.FLIGHT  # armed in the air: no takeoff to make
        if self.state == TakeoffState.READY and want:
            self.state, self._progress = TakeoffState.RAMPUP, 0.0
        if self.state == TakeoffState.RAMPUP:
            self._progress = 1.0 if p.takeoff_ramp_s <= dt else self._progress + dt / p.takeoff_ramp_s
            if self._progress < 1.0:
                return low + self._progress * (desired - low)
            self.state = TakeoffState.FLIGHT
        if self.state == TakeoffState.FLIGHT:
            if landed and not want:
                self.state = TakeoffState.READY
            return desired
        return low


def _wants_takeoff(target: Target, pos: Sequence[float]) -> bool:
    """PX4's takeoff trigger: a position setpoint 0.2 m above the vehicle or a climb faster than 0.3 m/s."""
    return (target.pos[2] == target.pos[2] and target.pos[2] > pos[2] + 0.2) or (
        target.vel[2] == target.vel[2] and target.vel[2] > 0.3
    )


class PositionControl:
    """One vehicle's outer loops after PX4 v1.16's PositionControl; the state is the velocity integrator
    (an acceleration, m/s^2), the low-passed velocity derivative the D term acts on and the takeoff."""

    def __init__(self) -> None:
        self.vel_int = [0.0, 0.0, 0.0]
        self.vel_dot = [0.0, 0.0, 0.0]
        self.takeoff = Takeoff()
        self.hover: float | None = None  # the hover thrust estimate (MPC_USE_HTE), None: MPC_THR_HOVER
        self._thrust_up = 0.0  # the vertical thrust of the last step
        self._acc_up = 0.0  # and its vertical acceleration setpoint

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
            self.vel_dot = [0.0, 0.0, 0.0]
            self.hover = None
            self.takeoff.climb_limit(False, landed, False, 0.0, p, dt)
            return MOTORS_OFF
        desired = (
            min(p.max_speed_up, target.max_speed_up) if target.max_speed_up == target.max_speed_up else p.max_speed_up
        )
        climb = self.takeoff.climb_limit(True, landed, _wants_takeoff(target, pos), desired, p, dt)
        flying = self.takeoff.state == TakeoffState.FLIGHT
        hover = self._hover_thrust(p, flying, dt)
        if self.takeoff.state < TakeoffState.RAMPUP:
            self.vel_int = [0.0, 0.0, 0.0]  # on the ground, waiting: nothing to integrate
        vsp = self._velocity_setpoint(target, p, pos, climb)
        # D on the velocity derivative, low-passed at MPC_VELD_LP as PX4 does
        rc = 1.0 / (2.0 * math.pi * p.vel_deriv_lp_hz) if p.vel_deriv_lp_hz > 0.0 else 0.0
        alpha = dt / (dt + rc) if dt + rc > 0.0 else 1.0
        self.vel_dot = [d + alpha * (a - d) for d, a in zip(self.vel_dot, acc, strict=True)]
        self.vel_int[2] = _clip(self.vel_int[2], -GRAVITY, GRAVITY)
        kp = (p.vel_p_xy, p.vel_p_xy, p.vel_p_z)
        ki = (p.vel_i_xy, p.vel_i_xy, p.vel_i_z)
        kd = (p.vel_d_xy, p.vel_d_xy, p.vel_d_z)
        err = [s - v if s == s else 0.0 for s, v in zip(vsp, vel, strict=True)]
        acc_sp = [
            (kp[i] * err[i] + self.vel_int[i] - kd[i] * self.vel_dot[i] if vsp[i] == vsp[i] else 0.0)
            + _or0(target.acc[i])
            for i in range(3)
        ]
        thr_min = p.thrust_min if flying else 0.0  # PX4 lets the thrust ramp up from zero on the takeoff
        thr = _thrust(acc_sp, hover, thr_min, p.tilt_max if flying else p.tilt_max_takeoff)

        # vertical anti-windup: no integration further into a saturated collective
        if (thr[2] <= thr_min and err[2] <= 0.0) or (thr[2] >= p.thrust_max and err[2] >= 0.0):
            err[2] = 0.0
        # vertical thrust first, keeping MPC_THR_XY_MARG for horizontal control
        xy = math.hypot(thr[0], thr[1])
        z_max_sq = p.thrust_max**2 - min(xy, p.thrust_xy_margin) ** 2
        thr[2] = min(thr[2], math.sqrt(max(z_max_sq, 0.0)))
        thr[0], thr[1] = _limit_xy(thr[0], thr[1], math.sqrt(max(p.thrust_max**2 - thr[2] ** 2, 0.0)))
        # horizontal tracking anti-windup: the acceleration the limits let through unwinds the integrator
        produced = (thr[0] * GRAVITY / hover, thr[1] * GRAVITY / hover)
        wanted = (acc_sp[0], acc_sp[1])
        limited = produced if math.hypot(*wanted) > math.hypot(*produced) else wanted
        arw = 2.0 / p.vel_p_xy
        err[0] -= arw * (wanted[0] - limited[0])
        err[1] -= arw * (wanted[1] - limited[1])
        if self.takeoff.state >= TakeoffState.RAMPUP:
            self.vel_int = [vi + e * k * dt for vi, e, k in zip(self.vel_int, err, ki, strict=True)]
        self._thrust_up, self._acc_up = thr[2], acc_sp[2]
        return _attitude(thr, target, p, yaw)

    def _hover_thrust(self, p: Params, flying: bool, dt: float) -> float:
        """PX4's hover thrust estimator (MPC_USE_HTE 1), as a low pass: in flight, the vertical thrust over
        the vertical acceleration it gave (g / (g + a_z)) converges on what really hovers the vehicle,
        starting from MPC_THR_HOVER; without it MPC_THR_HOVER is used as it is. As PX4's
        updateHoverThrust, the vertical integrator takes up the change, so the thrust stays the same."""
        if not p.use_hover_estimator or self.hover is None or not flying:
            self.hover = p.hover_thrust  # PX4 starts every flight from MPC_THR_HOVER
        if p.use_hover_estimator and flying and self._thrust_up > 0.0:
            seen = self._thrust_up * GRAVITY / max(GRAVITY + self.vel_dot[2], 0.5 * GRAVITY)
            before = self.hover
            self.hover += min(dt / HOVER_ESTIMATE_TAU_S, 1.0) * (_clip(seen, 0.1, 0.9) - self.hover)
            self.vel_int[2] += (self._acc_up + GRAVITY) * (before / self.hover - 1.0)
        return self.hover

    @staticmethod
    def _velocity_setpoint(target: Target, p: Params, pos: Sequence[float], vmax_up: float) -> list[float]:
        """Position P plus the velocity feed-forward; horizontally the position's share is kept first."""
        gains = (p.pos_gain_xy, p.pos_gain_xy, p.pos_gain_z)
        from_pos = [k * (tp - x) if tp == tp else 0.0 for k, tp, x in zip(gains, target.pos, pos, strict=True)]
        vsp = [fp + _or0(tv) if tp == tp else tv for fp, tp, tv in zip(from_pos, target.pos, target.vel, strict=True)]
        vmax_xy = (
            min(p.max_speed_xy, target.max_speed_xy) if target.max_speed_xy == target.max_speed_xy else p.max_speed_xy
        )
        if vsp[0] == vsp[0] and vsp[1] == vsp[1]:
            vsp[0], vsp[1] = _constrain_xy(
                (from_pos[0], from_pos[1]), (vsp[0] - from_pos[0], vsp[1] - from_pos[1]), vmax_xy
            )
        if vsp[2] == vsp[2]:
            vsp[2] = _clip(vsp[2], -p.max_speed_down, vmax_up) if vmax_up >= -p.max_speed_down else vmax_up
        return vsp


def _constrain_xy(first: tuple[float, float], second: tuple[float, float], limit: float) -> tuple[float, float]:
    """first + second limited to `limit`, taking from `second` first (PX4's ControlMath::constrainXY)."""
    total = (first[0] + second[0], first[1] + second[1])
    if math.hypot(*total) <= limit:
        return total
    n1 = math.hypot(*first)
    if n1 >= limit:
        return _limit_xy(first[0], first[1], limit)
    n2 = math.hypot(*second)
    if n2 == 0.0:
        return first
    # the largest s in [0, 1] with |first + s * second| = limit
    u = (second[0] / n2, second[1] / n2)
    b = first[0] * u[0] + first[1] * u[1]
    s = -b + math.sqrt(max(b * b - (n1 * n1 - limit * limit), 0.0))
    return first[0] + s * u[0], first[1] + s * u[1]


def _thrust(acc_sp: Sequence[float], hover: float, thr_min: float, tilt_max: float) -> list[float]:
    """The thrust vector (ENU, 0..1 of the rotors' maximum) for an acceleration setpoint: its direction from the
    horizontal acceleration against gravity (vertical decoupled, MPC_ACC_DECOUPLE 1), tilt-limited; its
    vertical part from the vertical acceleration scaled by the hover thrust."""
    bx, by, bz = acc_sp[0], acc_sp[1], GRAVITY
    tilt = math.atan2(math.hypot(bx, by), bz)
    if tilt > tilt_max:
        scale = math.tan(tilt_max) * bz / math.hypot(bx, by)
        bx, by = bx * scale, by * scale
    n = math.sqrt(bx * bx + by * by + bz * bz)
    bx, by, bz = bx / n, by / n, bz / n
    up = acc_sp[2] * hover / GRAVITY + hover
    collective = max(up / bz, thr_min)
    return [bx * collective, by * collective, bz * collective]


def _attitude(thr: Sequence[float], target: Target, p: Params, yaw: float) -> AttitudeCommand:
    """Roll and pitch that point the thrust along `thr` at this heading (ENU force -> NED angles)."""
    fx, fy, fz = thr
    norm = math.sqrt(fx * fx + fy * fy + fz * fz)
    if norm < 1e-9:
        return AttitudeCommand(0.0, 0.0, 0.0, 0.0)
    c, s = math.cos(yaw), math.sin(yaw)
    fwd, right = fy * c + fx * s, -fy * s + fx * c
    roll = math.asin(_clip(right / norm, -1.0, 1.0))
    pitch = math.atan2(-fwd, fz)
    if target.yaw == target.yaw:
        rate = _clip(p.yaw_gain * _wrap(target.yaw - yaw), -p.max_yaw_rate, p.max_yaw_rate)
    else:
        rate = _or0(target.yaw_rate)
    return AttitudeCommand(roll, pitch, rate, _clip(norm, 0.0, p.thrust_max))
