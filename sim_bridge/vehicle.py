"""A PX4-like vehicle without sockets: arming, flight modes and failsafes as PX4 v1.16 does them.

Only the behaviour a companion can observe is modelled (DESIGN.md section 3): arming
checks, auto-disarm (COM_DISARM_PRFLT, COM_DISARM_LAND), takeoff to an AMSL-derived
height then Hold, Land with disarm on touchdown (then Hold, a mode that allows arming
again, as PX4's user-mode intention does after a landing), a simple RTL, and Offboard with PX4's
admission rule (setpoints must already stream) and loss failsafe (COM_OF_LOSS_T ->
Position mode). Mode names are the ones of `companion.link.px4`, so the encoding into
HEARTBEAT.custom_mode has one implementation. Everything is driven by `step(dt, now)`
with an explicit clock, so the state machine is unit-testable without real time.

Frames: position and velocity are shared ENU; `heading` is the NED yaw (0 north,
clockwise positive) because that is what MAVLink reports and commands.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from companion.frames import enu_to_ned
from companion.link import px4
from sim_bridge.dynamics import GROUND_Z, Limits, PointMass


class Result(IntEnum):
    """Command outcome; the values are MAV_RESULT's so the endpoint can ACK them as is."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4


class LandedState(IntEnum):
    """MAV_LANDED_STATE values."""

    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


@dataclass(frozen=True)
class Params:
    """The PX4 parameters that shape what the companion sees (PX4 names in comments)."""

    takeoff_alt: float = 2.5  # MIS_TAKEOFF_ALT, m above home, used when takeoff param7 is NaN
    takeoff_speed: float = 1.0  # MPC_TKO_SPEED, m/s
    land_speed: float = 0.7  # MPC_LAND_SPEED, m/s
    disarm_preflight_s: float = 10.0  # COM_DISARM_PRFLT
    disarm_land_s: float = 2.0  # COM_DISARM_LAND (landed in a non-landing mode)
    offboard_loss_s: float = 1.0  # COM_OF_LOSS_T
    offboard_gap_s: float = 0.5  # a longer gap breaks the stream (PX4 needs > 2 Hz)
    offboard_engage_s: float = 1.0  # stream age PX4 wants before it engages offboard
    rtl_alt: float = 5.0  # RTL_RETURN_ALT above home (PX4 default 60 m; 5 suits a swarm demo)
    cruise_speed: float = 5.0  # MPC_XY_CRUISE
    position_gain: float = 1.2  # position loop P gain, 1/s (with tau 0.3: damping ~0.8)
    yaw_tau: float = 0.3  # heading tracking time constant, s
    max_yaw_rate: float = math.radians(90.0)  # MPC_YAWRAUTO_MAX-like, rad/s


@dataclass(frozen=True)
class Setpoint:
    """An offboard velocity setpoint as received: ENU velocity, optional NED yaw or yaw rate."""

    t: float
    vel: np.ndarray
    yaw: float | None = None
    yaw_rate: float | None = None


# Modes the vehicle can fly while armed (no RC, no mission: manual-style modes are refused).
_FLYABLE = {"hold", "posctl", "altctl", "takeoff", "land", "rtl", "offboard"}
_ARMABLE = _FLYABLE - {"land", "rtl"}  # PX4 refuses to arm in a landing mode
_PHYSICS_DT = 0.025  # largest integration step, s (the simulator ticks at 40 Hz)


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


class Vehicle:
    """One simulated PX4 multirotor; its local origin (EKF origin) is its start point."""

    def __init__(
        self,
        home_xy: tuple[float, float] | np.ndarray,
        limits: Limits = Limits(),
        params: Params = Params(),
        heading: float = 0.0,
        on_event: Callable[[str], None] | None = None,
    ) -> None:
        self.home = np.array([float(home_xy[0]), float(home_xy[1]), GROUND_Z])
        self.body = PointMass(self.home, limits)
        self.params = params
        self.heading = _wrap(heading)
        self.yaw_rate = 0.0
        self.armed = False
        self.mode = "hold"
        self.position_fix = True  # a GPS/EKF fix; always true for now, but arming checks it
        self.on_event = on_event
        self._target = self.home.copy()  # anchor of hold / takeoff / land
        self._descending = False  # in a landing descent: disarm on touchdown
        self._rtl_phase = ""
        self._rtl_z = 0.0
        self._takeoff_z = self.home[2] + params.takeoff_alt
        self._armed_at = 0.0
        self._flown = False  # left the ground since arming
        self._landed_since: float | None = None
        self._sp: Setpoint | None = None
        self._stream_start = 0.0

    # ---- observation -------------------------------------------------------------
    @property
    def pos(self) -> np.ndarray:
        return self.body.pos

    @property
    def vel(self) -> np.ndarray:
        return self.body.vel

    @property
    def on_ground(self) -> bool:
        return self.body.on_ground

    @property
    def custom_mode(self) -> int:
        return px4.custom_mode_of(self.mode)

    @property
    def landed_state(self) -> LandedState:
        if self.on_ground and not (self.armed and self.mode == "takeoff"):
            return LandedState.ON_GROUND
        if self.mode == "takeoff":
            return LandedState.TAKEOFF
        if self._descending:
            return LandedState.LANDING
        return LandedState.IN_AIR

    def local_ned(self) -> tuple[np.ndarray, np.ndarray]:
        """LOCAL_POSITION_NED: position relative to this vehicle's own start point, and velocity."""
        return enu_to_ned(self.pos - self.home), enu_to_ned(self.vel)

    def attitude(self) -> tuple[float, float, float]:
        """(roll, pitch, yaw) rad: the tilt that would produce the current acceleration."""
        a_n, a_e, _ = enu_to_ned(self.body.acc)
        c, s = math.cos(self.heading), math.sin(self.heading)
        a_fwd, a_right = a_n * c + a_e * s, -a_n * s + a_e * c
        return math.atan2(a_right, 9.81), -math.atan2(a_fwd, 9.81), self.heading

    def stream_ok(self, now: float) -> bool:
        """PX4's offboard admission: setpoints arriving at > 2 Hz for about the last second."""
        p = self.params
        return (
            self._sp is not None
            and now - self._sp.t <= p.offboard_gap_s
            and now - self._stream_start >= p.offboard_engage_s
        )

    # ---- commands ------------------------------------------------------------------
    def arm(self, now: float, force: bool = False) -> Result:
        if self.armed:
            return Result.ACCEPTED
        if not force:
            if not self.position_fix:
                return Result.DENIED  # preflight check: no global position
            if self.mode not in _ARMABLE or (self.mode == "offboard" and not self.stream_ok(now)):
                return Result.DENIED
        self.armed = True
        self._armed_at = now
        self._flown = not self.on_ground
        self._landed_since = None
        self._enter(self.mode)
        self._event("armed")
        return Result.ACCEPTED

    def disarm(self, now: float, force: bool = False) -> Result:
        if not self.armed:
            return Result.ACCEPTED
        if not self.on_ground and not force:
            return Result.DENIED  # PX4 refuses to disarm in flight unless forced (21196)
        self._disarm("disarmed by command" + (" (forced)" if force else ""))
        return Result.ACCEPTED

    def set_mode(self, name: str, now: float) -> Result:
        try:
            px4.custom_mode_of(name)
        except KeyError:
            return Result.DENIED
        if name == "takeoff":
            return self.takeoff(now)
        if not self.armed:  # PX4 accepts any mode change while disarmed
            self.mode = name
            self._enter(name)
            return Result.ACCEPTED
        if name not in _FLYABLE:
            return Result.DENIED
        if name == "offboard" and not self.stream_ok(now):
            return Result.TEMPORARILY_REJECTED
        if name == "rtl" and self.on_ground:
            return Result.DENIED
        if name != self.mode:
            self.mode = name
            self._enter(name)
            self._event(f"mode {name}")
        return Result.ACCEPTED

    def takeoff(self, now: float, target_z: float | None = None) -> Result:
        """MAV_CMD_NAV_TAKEOFF; target_z is shared-frame height (None/NaN: MIS_TAKEOFF_ALT above home)."""
        if target_z is None or not math.isfinite(target_z):
            target_z = self.home[2] + self.params.takeoff_alt
        if target_z < GROUND_Z + 0.3:
            return Result.DENIED
        self._takeoff_z = target_z
        self.mode = "takeoff"
        self._enter("takeoff")
        self._event(f"takeoff to z={target_z:.2f}")
        return Result.ACCEPTED

    def velocity_setpoint(
        self, now: float, vel_enu: np.ndarray, yaw: float | None = None, yaw_rate: float | None = None
    ) -> None:
        """An offboard velocity setpoint; it counts for the stream whatever the current mode."""
        if self._sp is None or now - self._sp.t > self.params.offboard_gap_s:
            self._stream_start = now
        self._sp = Setpoint(now, np.array(vel_enu, dtype=float), yaw, yaw_rate)

    # ---- time ------------------------------------------------------------------------
    def step(self, dt: float, now: float) -> None:
        """Advance dt seconds ending at clock time now: failsafes, mode logic, then physics."""
        self._failsafes(now)
        n = max(1, math.ceil(dt / _PHYSICS_DT - 1e-9))
        h = dt / n
        for _ in range(n):
            was_airborne = not self.on_ground
            self._update_heading(h)
            self.body.step(self._velocity_command(), h)
            if not self.on_ground:
                self._flown = True
                self._landed_since = None
            elif self.armed and was_airborne and self._descending:
                self._disarm("landed")
                self.mode = "hold"
                self._enter("hold")
            self._mode_progress()

    def _failsafes(self, now: float) -> None:
        p = self.params
        if not self.armed:
            return
        if self.mode == "offboard" and (self._sp is None or now - self._sp.t > p.offboard_loss_s):
            self.mode = "posctl"  # COM_OBL_RC_ACT 0: position mode
            self._enter("posctl")
            self._event("offboard setpoints lost -> posctl")
        if self.on_ground:
            if not self._flown and now - self._armed_at > p.disarm_preflight_s:
                self._disarm("auto-disarm: no takeoff within COM_DISARM_PRFLT")
            elif self._flown:
                if self._landed_since is None:
                    self._landed_since = now
                elif now - self._landed_since > p.disarm_land_s:
                    self._disarm("auto-disarm: landed (COM_DISARM_LAND)")

    # ---- internals --------------------------------------------------------------------
    def _event(self, text: str) -> None:
        if self.on_event is not None:
            self.on_event(text)

    def _disarm(self, why: str) -> None:
        self.armed = False
        self._descending = False
        self._rtl_phase = ""
        self._event(why)

    def _enter(self, name: str) -> None:
        """Anchor a mode at the current state (PX4 holds where the mode was entered)."""
        p = self.pos
        self._descending = name == "land"
        self._rtl_phase = ""
        if name == "takeoff":
            self._target = np.array([p[0], p[1], max(self._takeoff_z, p[2])])
        elif name == "rtl":
            self._rtl_phase = "climb"
            self._rtl_z = max(p[2], self.home[2] + self.params.rtl_alt)
            self._target = np.array([p[0], p[1], self._rtl_z])
        else:
            self._target = p.copy()

    def _toward(self, target: np.ndarray, speed_xy: float) -> np.ndarray:
        v = self.params.position_gain * (target - self.pos)
        n = math.hypot(float(v[0]), float(v[1]))
        if n > speed_xy:
            v[:2] *= speed_xy / n
        return v

    def _velocity_command(self) -> np.ndarray | None:
        if not self.armed:
            return None
        p = self.params
        if self.mode == "offboard":
            return self._sp.vel.copy() if self._sp is not None else np.zeros(3)
        v = self._toward(self._target, p.cruise_speed)
        if self.mode == "takeoff":
            v[2] = min(v[2], p.takeoff_speed)
        elif self._descending:
            v[2] = -p.land_speed
        return v

    def _mode_progress(self) -> None:
        if not self.armed:
            return
        p = self.pos
        if self.mode == "takeoff" and self._target[2] - p[2] < 0.1:
            self.mode = "hold"  # PX4 loiters at the takeoff altitude (target kept)
            self._event("takeoff complete -> hold")
        elif self.mode == "rtl":
            if self._rtl_phase == "climb" and abs(self._rtl_z - p[2]) < 0.2:
                self._rtl_phase = "return"
                self._target = np.array([self.home[0], self.home[1], self._rtl_z])
            elif self._rtl_phase == "return" and math.hypot(*(self.home[:2] - p[:2])) < 0.3:
                self._rtl_phase = "land"
                self._descending = True
                self._target = self.home.copy()

    def _update_heading(self, h: float) -> None:
        rate = 0.0
        sp = self._sp
        if self.armed and not self.on_ground and self.mode == "offboard" and sp is not None:
            if sp.yaw is not None:
                rate = _wrap(sp.yaw - self.heading) / self.params.yaw_tau
            elif sp.yaw_rate is not None:
                rate = sp.yaw_rate
        rate = min(max(rate, -self.params.max_yaw_rate), self.params.max_yaw_rate)
        self.yaw_rate = rate
        self.heading = _wrap(self.heading + rate * h)
