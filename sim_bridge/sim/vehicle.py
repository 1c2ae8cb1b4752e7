"""A PX4-like vehicle without sockets: arming, flight modes and failsafes as PX4 v1.16 does them.

This is PX4's commander and navigator: it decides what the vehicle should do and says it
as a `Target` (PX4's trajectory setpoint) for the cascaded controller; the physics
(`sim_bridge.sim.fleet`) flies it and writes the resulting `BodyState` back. Modelled:
arming checks, auto-disarm (COM_DISARM_PRFLT, COM_DISARM_LAND), takeoff to an
AMSL-derived height then Hold, Land with disarm on touchdown (then Hold, a mode that
allows arming again, as PX4's user-mode intention does after a landing), a simple RTL,
Offboard with PX4's admission rule (a setpoint must be recent) and loss failsafe
(COM_OF_LOSS_T -> COM_OBL_RC_ACT), injected failures (GPS, motors, lidar) and crashes.
Mode names are the ones of `companion.link.px4`, so the encoding into
HEARTBEAT.custom_mode has one implementation. `update(now)` runs on an explicit clock,
so the state machine is unit-testable without real time.

A `Personality` (`sim_bridge.sim.personality`) makes the same commander an ArduPilot Copter:
`mode` stays the behaviour (PX4's names), `autopilot_mode` is what HEARTBEAT reports,
and a few hooks below (marked "personality") apply ArduPilot's GUIDED and boot rules.

Frames: position and velocity are shared ENU; `heading` is the NED yaw (0 north,
clockwise positive) because that is what MAVLink reports and commands.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

from companion.frames import enu_to_ned
from sim_bridge.sim.battery import Battery
from sim_bridge.sim.estimate import GRADES, EstimateError
from sim_bridge.sim.params import Params
from sim_bridge.sim.personality import PX4, Personality
from sim_bridge.sim.setpoint import Target

GROUND_Z = 0.0  # the ground plane of the shared frame
MOTORS = 4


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


@dataclass
class BodyState:
    """What the physics reports after each tick (the fleet writes it): shared ENU, NED attitude."""

    pos: np.ndarray
    vel: np.ndarray = field(default_factory=lambda: np.zeros(3))
    acc: np.ndarray = field(default_factory=lambda: np.zeros(3))
    att: np.ndarray = field(default_factory=lambda: np.zeros(3))  # roll, pitch, yaw (NED heading), rad
    rates: np.ndarray = field(default_factory=lambda: np.zeros(3))  # body p, q, r, rad/s
    on_ground: bool = True
    thrust: float = 0.0  # collective, fraction of the motors' maximum


# Modes the vehicle can fly while armed (no RC, no mission: manual-style modes are refused).
_FLYABLE = {"hold", "posctl", "altctl", "takeoff", "land", "rtl", "offboard"}
_NEEDS_POSITION = {"hold", "posctl", "takeoff", "rtl", "offboard"}
# COM_OBL_RC_ACT -> the mode offboard loss falls back to (no RC here: manual falls back to position)
_OFFBOARD_LOSS_MODE = {0: "posctl", 1: "altctl", 2: "posctl", 3: "rtl", 4: "land", 5: "hold"}
FAILURE_UNITS = ("gps", "lidar", "motor")


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


class Vehicle:
    """One simulated PX4 multirotor; its local origin (EKF origin) is its start point."""

    def __init__(
        self,
        home_xy: tuple[float, float] | np.ndarray,
        params: Params | None = None,
        heading: float = 0.0,
        on_event: Callable[[str], None] | None = None,
        personality: Personality = PX4,
        boot_time: float = 0.0,
        estimate: EstimateError | None = None,
    ) -> None:
        """`estimate`: the error of what it reports about its position (None: none, geometry tests)."""
        self.home = np.array([float(home_xy[0]), float(home_xy[1]), GROUND_Z])
        self.body = BodyState(self.home.copy(), att=np.array([0.0, 0.0, _wrap(heading)]))
        self.params = params or Params(autopilot=personality.name)
        self.personality = personality
        self.armed = False
        self.crashed = False
        self.mode = "hold"  # the commander's behaviour
        self._reported: str | None = None  # the autopilot's mode when it differs in kind (ArduPilot); None: `mode`
        self._boot_time = boot_time
        self._booted = not personality.boots
        if personality.boots:
            self._reported = personality.initial_mode(int(self.params.initial_mode))
            self.mode = personality.behaviours[self._reported]
        self.failures: set[str] = set()  # "gps", "lidar", "motor1".."motor4"
        self.battery = Battery()
        self.estimate = estimate or EstimateError(GRADES["ideal"], 0)
        self.on_event = on_event
        self._battery_warned = ""  # "", "low", "critical": what was already announced
        self._last_update: float | None = None
        self._target = self.home.copy()  # anchor of hold / takeoff / land
        self._yaw_hold = self.heading
        self._descending = False  # in a landing descent: disarm on touchdown
        self._rtl_phase = ""
        self._rtl_z = 0.0
        self._takeoff_z = self.home[2] + self.params.takeoff_alt
        self._armed_at = 0.0
        self._flown = False  # left the ground since arming
        self._landed_since: float | None = None
        self._sp: Target | None = None
        self._sp_t = -math.inf

    # ---- observation -------------------------------------------------------------
    @property
    def pos(self) -> np.ndarray:
        return self.body.pos

    @property
    def vel(self) -> np.ndarray:
        return self.body.vel

    @property
    def reported_pos(self) -> np.ndarray:
        """Where its estimator says it is (MAVLink reports this; the truth log and the physics keep `pos`)."""
        return self.body.pos + self.estimate.position

    @property
    def reported_vel(self) -> np.ndarray:
        return self.body.vel + self.estimate.velocity

    @property
    def heading(self) -> float:
        return float(self.body.att[2])

    @property
    def yaw_rate(self) -> float:
        return float(self.body.rates[2])

    @property
    def on_ground(self) -> bool:
        return self.body.on_ground

    @property
    def position_fix(self) -> bool:
        return "gps" not in self.failures

    @property
    def autopilot_mode(self) -> str:
        """The mode HEARTBEAT reports, in the personality's names (PX4: the behaviour itself)."""
        return self._reported if self._reported is not None else self.mode

    @property
    def custom_mode(self) -> int:
        return self.personality.custom_mode_of(self.autopilot_mode)

    @property
    def guided(self) -> bool:
        """In ArduPilot's GUIDED (personality): takeoff and velocity setpoints are taken only here."""
        return self.personality.guided is not None and self._reported == self.personality.guided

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
        """LOCAL_POSITION_NED: the estimate relative to this vehicle's own start point, and its velocity."""
        return enu_to_ned(self.reported_pos - self.home), enu_to_ned(self.reported_vel)

    def attitude(self) -> tuple[float, float, float]:
        roll, pitch, yaw = (float(a) for a in self.body.att)
        return roll, pitch, yaw

    def motors_failed(self) -> list[int]:
        """0-based indices of the motors injected off."""
        return [i for i in range(MOTORS) if f"motor{i + 1}" in self.failures]

    def stream_ok(self, now: float) -> bool:
        """PX4's offboard admission (OffboardChecks, v1.14+): a setpoint within the last COM_OF_LOSS_T.

        PX4's guide asks for a stream of about a second before switching (our companion primes
        1 s); the check itself only wants a recent one, which is what MAVSDK's Offboard.start relies on."""
        return now - self._sp_t <= self.params.offboard_loss_s

    # ---- commands ------------------------------------------------------------------
    def preflight_failure(self) -> str | None:
        """Why the preflight checks fail (SYS_STATUS PREARM_CHECK unhealthy), None when they pass."""
        if self.crashed:
            return "vehicle crashed"
        if not self.position_fix:
            return "no GPS fix"
        if self.battery.remaining < self.params.battery_critical:
            return f"battery critical ({self.battery.remaining * 100:.0f} %)"
        return None

    def ekf_uses_gps(self, now: float) -> bool:
        """ArduPilot (personality): the EKF takes GPS only SIM_EKF_GPS_TIME after start, never before boot ends."""
        p = self.params
        return not self.personality.boots or now >= self._boot_time + max(p.boot_s, p.ekf_gps_s)

    def arming_blocker(self, now: float) -> str | None:
        """Why arming would be refused now (PX4 says it in "Arming denied: ...", ArduPilot in "PreArm: ..."),
        None when it would not."""
        why = self.preflight_failure()
        if why is None and not self.ekf_uses_gps(now):
            why = "Need Position Estimate"
        if why is None and self.autopilot_mode not in self.personality.armable:
            why = f"cannot arm in mode {self.autopilot_mode}"
        if why is None and self.mode == "offboard" and not self.stream_ok(now):
            why = "offboard setpoints not streaming"
        return why

    def arm(self, now: float, force: bool = False) -> Result:
        if self.armed:
            return Result.ACCEPTED
        if self.crashed or (not force and self.arming_blocker(now) is not None):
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
        """Enter the personality's mode `name` (PX4: "hold", ...; ArduPilot: "guided", ...)."""
        behaviour = self.personality.behaviour(name)
        if behaviour is None:
            return Result.DENIED
        if behaviour == "takeoff":
            return self.takeoff(now)
        reported = name if self._reported is not None else None
        if reported is not None and reported == self._reported:
            return Result.ACCEPTED  # ArduPilot: already in it, nothing re-initialised
        if not self.armed:  # PX4 and ArduPilot accept any mode change while disarmed
            self.mode, self._reported = behaviour, reported
            self._enter(behaviour)
            return Result.ACCEPTED
        if behaviour not in _FLYABLE:
            return Result.DENIED
        if behaviour in _NEEDS_POSITION and not self.position_fix:
            return Result.DENIED
        if behaviour == "offboard" and not self.stream_ok(now):
            return Result.TEMPORARILY_REJECTED
        if behaviour == "rtl" and self.on_ground:
            return Result.DENIED
        self._switch(behaviour, reported=reported)
        return Result.ACCEPTED

    def takeoff(self, now: float, target_z: float | None = None) -> Result:
        """MAV_CMD_NAV_TAKEOFF; target_z is shared-frame height (None/NaN: MIS_TAKEOFF_ALT above home).

        ArduPilot (personality) takes off only in GUIDED, armed and on the ground, and stays in GUIDED."""
        if target_z is None or not math.isfinite(target_z):
            target_z = self.home[2] + self.params.takeoff_alt
        if target_z < GROUND_Z + 0.3 or not self.position_fix or self.crashed:
            return Result.DENIED
        if self.personality.guided is not None and not (self.guided and self.armed and self.on_ground):
            return Result.DENIED
        self._takeoff_z = target_z
        self.mode = "takeoff"
        self._enter("takeoff")
        self._event(f"takeoff to z={target_z:.2f}")
        return Result.ACCEPTED

    def offboard_setpoint(self, now: float, target: Target) -> bool:
        """An offboard setpoint (already decoded to ENU); False if ignored.

        PX4 counts it for the stream whatever the mode. ArduPilot (personality) takes it only in
        GUIDED, armed and with the takeoff complete, and flies it at once (no mode switch)."""
        if self.personality.guided is not None:
            if not (self.guided and self.armed and self.mode in ("hold", "offboard") and self._flown):
                return False
            self.mode = "offboard"
        self._sp, self._sp_t = target, now
        return True

    def velocity_setpoint(self, now: float, vel_enu: np.ndarray, yaw: float | None = None) -> None:
        """Shorthand for a velocity (+ optional heading) offboard setpoint."""
        self.offboard_setpoint(now, Target.velocity(vel_enu, yaw=math.nan if yaw is None else yaw))

    def inject_failure(self, unit: str, off: bool, instance: int = 0) -> Result:
        """MAV_CMD_INJECT_FAILURE: `unit` in FAILURE_UNITS; for motors `instance` 1..4 (0: all)."""
        if unit not in FAILURE_UNITS:
            return Result.UNSUPPORTED
        if unit == "motor":
            if not 0 <= instance <= MOTORS:
                return Result.DENIED
            names = [f"motor{i}" for i in (range(1, MOTORS + 1) if instance == 0 else (instance,))]
        else:
            names = [unit]
        for name in names:
            (self.failures.add if off else self.failures.discard)(name)
        self._event(f"failure injected: {', '.join(names)} {'off' if off else 'ok'}")
        return Result.ACCEPTED

    def crash(self, why: str) -> None:
        """A collision: the motors stop for good (the vehicle falls and stays down)."""
        if self.crashed:
            return
        self.crashed = True
        self._sp = None
        self._disarm(f"crashed: {why}")

    # ---- time ------------------------------------------------------------------------
    def update(self, now: float) -> None:
        """The commander's tick, after the physics wrote `body`: failsafes, landing, mode progress."""
        if self._last_update is not None:
            p = self.params
            dt = max(0.0, now - self._last_update)
            self.battery.step(dt, self.body.thrust, self.armed, p.battery_drain_s, p.battery_min_pct)
            self.estimate.step(dt)
        self._last_update = now
        if not self._booted and now >= self._boot_time + self.params.boot_s:  # personality: boot ends
            self._booted = True
            initial = self.personality.initial_mode(int(self.params.initial_mode))
            self._switch(self.personality.behaviours[initial], "initialised", reported=initial)
        self._failsafes(now)
        if not self.on_ground:
            self._flown = True
            self._landed_since = None
        elif self.armed and self._flown and self._descending:
            self._disarm("landed")
            if self.personality.landed_mode is not None:
                self.mode = self.personality.landed_mode
                self._enter(self.mode)
        self._mode_progress()

    def target(self) -> Target | None:
        """What the cascaded controller should fly now; None: motors off."""
        if not self.armed:
            return None
        p = self.params
        if self.mode == "offboard":
            return self._sp if self._sp is not None else Target.velocity(np.zeros(3))
        if not self.position_fix:  # no position: level, no horizontal command, descend
            return Target.velocity(np.array([0.0, 0.0, -p.land_speed]), yaw=self._yaw_hold)
        if self._descending:
            pos = np.array([self._target[0], self._target[1], math.nan])
            return Target(pos=pos, vel=np.array([math.nan, math.nan, -p.land_speed]), yaw=self._yaw_hold)
        return Target(
            pos=self._target.copy(),
            yaw=self._yaw_hold,
            max_speed_xy=p.cruise_speed,
            max_speed_up=(p.takeoff_speed if self.mode == "takeoff" else p.auto_speed_up),
        )

    def _failsafes(self, now: float) -> None:
        p = self.params
        if not self.armed:
            return
        if self.mode == "offboard" and self.personality.guided is not None:  # personality: GUID_TIMEOUT
            sp = self._sp  # a stale velocity/acceleration target times out, a position one does not
            if sp is not None and now - self._sp_t > p.guided_timeout_s and np.all(np.isnan(sp.pos)):
                if not np.all(sp.vel == 0.0):
                    self._sp = Target.velocity(np.zeros(3), yaw=sp.yaw)  # stop, stay in GUIDED
        elif self.mode == "offboard" and now - self._sp_t > p.offboard_loss_s:
            fallback = _OFFBOARD_LOSS_MODE.get(int(p.offboard_loss_action), "posctl")
            self._switch(fallback, "offboard setpoints lost")
        if not self.position_fix and self.mode in _NEEDS_POSITION and not self.on_ground:
            self._switch("land", "position lost")
        self._battery_failsafe()
        if self.on_ground:
            if not self._flown and now - self._armed_at > p.disarm_preflight_s:
                self._disarm("auto-disarm: no takeoff within COM_DISARM_PRFLT")
            elif self._flown:
                if self._landed_since is None:
                    self._landed_since = now
                elif now - self._landed_since > p.disarm_land_s:
                    self._disarm("auto-disarm: landed (COM_DISARM_LAND)")

    def _battery_failsafe(self) -> None:
        p, left = self.params, self.battery.remaining
        level = "critical" if left < p.battery_critical else "low" if left < p.battery_low else ""
        if level and level != self._battery_warned:
            self._battery_warned = level
            self._event(f"battery {level}: {left * 100:.0f} % left")
            action = {2: "land", 3: "rtl"}.get(int(p.battery_action))
            if level == "critical" and action and not self.on_ground and self.mode != "land":
                self._switch(action, "battery critical")

    # ---- internals --------------------------------------------------------------------
    def _event(self, text: str) -> None:
        if self.on_event is not None:
            self.on_event(text)

    def _switch(self, name: str, why: str = "", reported: str | None = None) -> None:
        """Enter behaviour `name`; with a personality of its own mode names, report `reported`
        (None: the personality's mode for a failsafe's behaviour)."""
        before = self.autopilot_mode
        if self._reported is not None:
            self._reported = reported or self.personality.failsafe_modes[name]
        if name != self.mode or self.autopilot_mode != before:
            self.mode = name
            self._enter(name)
            shown = self.autopilot_mode
            self._event(f"{why} -> {shown}" if why else f"mode {shown}")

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
        self._yaw_hold = self.heading
        if name == "takeoff":
            self._target = np.array([p[0], p[1], max(self._takeoff_z, p[2])])
        elif name == "rtl":
            self._rtl_phase = "climb"
            self._rtl_z = max(p[2], self.home[2] + self.params.rtl_alt)
            self._target = np.array([p[0], p[1], self._rtl_z])
        else:
            self._target = p.copy()

    def _mode_progress(self) -> None:
        if not self.armed:
            return
        p = self.pos
        done = self.personality.takeoff_done_m
        if self.mode == "takeoff" and self._target[2] - p[2] < (self.params.takeoff_alt_rad if done is None else done):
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
