"""The autopilot link over MAVSDK (native 4.x binding): the same interface as `MavlinkLink`.

Threading: MAVSDK's C++ core owns its I/O and callback threads. Its subscriptions feed
one `Telemetry` under a lock, through the same setters (and checks) as pymavlink's messages;
commands use the blocking API, on the daemon's command worker, never on the tick. A
small attach thread waits for the autopilot, so opening the link never blocks the
daemon: until then the snapshot has no heartbeat and commands answer "no COMMAND_ACK".

Which MAVSDK part does what, and why:
- Telemetry plugin: position (lat/lon/AMSL, home = AMSL - relative as with
  GLOBAL_POSITION_INT; it has no timestamp, so `vehicle_time` stays None and a daemon on
  `flight.clock = "vehicle"` ticks on the wall clock), NED velocity, yaw, landed state, battery.
- Action plugin: arm, disarm, takeoff (MAVSDK takes the altitude above home and sets the
  autopilot's takeoff altitude itself, per autopilot, so the dialect's param7 is not
  needed), land. ActionResult is mapped back to a MAV_RESULT name; a timeout is "no
  COMMAND_ACK", as in `MavlinkLink`.
- MavlinkDirect (raw MAVLink): HEARTBEAT, OBSTACLE_DISTANCE, ODOMETRY and ESTIMATOR_STATUS
  (the estimate's accuracy, read from the same fields as with pymavlink), DO_SET_MODE,
  and the velocity setpoints.
  * Modes: the HEARTBEAT's custom_mode goes to the dialect verbatim, as with pymavlink.
    MAVSDK's FlightMode enum is its own lossy decoding of that same number (modes it
    does not know come out as UNKNOWN), so mapping it back would need a second,
    per-autopilot table that can disagree with the dialect; the heartbeat also gives the
    arrival time the daemon's link watchdog needs. DO_SET_MODE takes the dialect's parameters, since
    Action has no "set any mode" and Offboard.start() needs its own setpoint stream.
  * OBSTACLE_DISTANCE: its JSON fields go to the same conversion as pymavlink's message.
  * Setpoints: one SET_POSITION_TARGET_LOCAL_NED per `send_velocity` call, nothing
    else. The Offboard plugin is not used: it resends the last setpoint at 20 Hz by
    itself and offers no way to stop that without `stop()` (a mode change). Measured
    against swarm-sim: after a pilot switched to hold it kept sending for 1.15 s (24
    setpoints; it stops only on a non-offboard heartbeat, and not within 3 s of
    start()), and with no heartbeat at all (link lost) nothing would stop it. Raw
    setpoints stop the moment the daemon stops calling, so the autopilot's own
    offboard-loss failsafe stays meaningful. A raw send takes 0.03 ms (median).
"""

from __future__ import annotations

import json
import math
import re
import socket
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from mavsdk import ComponentType, Configuration, ConnectionResult, LogLevel, Mavsdk, log_subscribe
from mavsdk.plugins.action import Action, ActionError, ActionResult
from mavsdk.plugins.mavlink_direct import MavlinkDirect, MavlinkDirectError, MavlinkMessage
from mavsdk.plugins.telemetry import LandedState
from mavsdk.plugins.telemetry import Telemetry as TelemetryPlugin

from companion.errors import UserError
from companion.flight.state import FlightMode, VehicleState
from companion.frames import GeoOrigin, enu_to_ned, heading_ned
from companion.link.dialect import Dialect
from companion.link.mavlink_link import mav, result_name
from companion.link.protocol import CommandResult, LinkCounters
from companion.link.telemetry import Telemetry

ATTACH_POLL_S = 0.5  # how long one wait for the autopilot blocks (bounds close())
CLOSE_WAIT_S = 5.0  # close() waits this long for a command in flight before destroying MAVSDK
DEFAULT_BAUD = 115200  # as pymavlink, when a serial device comes without a baud rate

# ActionResult -> MAV_RESULT (named by `result_name`); None: no final COMMAND_ACK came back
_MAV_RESULT = {
    ActionResult.SUCCESS: mav.MAV_RESULT_ACCEPTED,
    ActionResult.COMMAND_DENIED: mav.MAV_RESULT_DENIED,
    ActionResult.COMMAND_DENIED_LANDED_STATE_UNKNOWN: mav.MAV_RESULT_DENIED,
    ActionResult.COMMAND_DENIED_NOT_LANDED: mav.MAV_RESULT_DENIED,
    ActionResult.BUSY: mav.MAV_RESULT_TEMPORARILY_REJECTED,
    ActionResult.UNSUPPORTED: mav.MAV_RESULT_UNSUPPORTED,
    ActionResult.NO_VTOL_TRANSITION_SUPPORT: mav.MAV_RESULT_UNSUPPORTED,
    ActionResult.FAILED: mav.MAV_RESULT_FAILED,
    ActionResult.PARAMETER_ERROR: mav.MAV_RESULT_FAILED,
    ActionResult.INVALID_ARGUMENT: mav.MAV_RESULT_DENIED,
    ActionResult.VTOL_TRANSITION_SUPPORT_UNKNOWN: mav.MAV_RESULT_FAILED,
    ActionResult.UNKNOWN: mav.MAV_RESULT_FAILED,
    ActionResult.TIMEOUT: None,
    ActionResult.NO_SYSTEM: None,
    ActionResult.CONNECTION_ERROR: None,
}
_LANDED = {  # MAVSDK LandedState -> MAV_LANDED_STATE
    LandedState.UNKNOWN: mav.MAV_LANDED_STATE_UNDEFINED,
    LandedState.ON_GROUND: mav.MAV_LANDED_STATE_ON_GROUND,
    LandedState.IN_AIR: mav.MAV_LANDED_STATE_IN_AIR,
    LandedState.TAKING_OFF: mav.MAV_LANDED_STATE_TAKEOFF,
    LandedState.LANDING: mav.MAV_LANDED_STATE_LANDING,
}


# --- connection strings -------------------------------------------------------------------
_SCHEMES = {"udpin": "udpin", "udp": "udpin", "udpout": "udpout", "tcp": "tcpout", "tcpin": "tcpin"}
_NATIVE = {"udpin", "udpout", "tcpin", "tcpout", "serial", "serial_flowcontrol"}
_HOST_PORT = re.compile(r"^(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9](?:[A-Za-z0-9.-]*[A-Za-z0-9])?):([0-9]{1,5})$")
_SERIAL = re.compile(r"^(/[^\s,:]+|COM[0-9]+)(?:[,:]([0-9]+))?$")


def mavsdk_url(url: str, baud: int | None = None) -> str:
    """The MAVSDK form of a pymavlink connection string: 'udpin:0.0.0.0:14540' -> 'udpin://0.0.0.0:14540'.

    tcp: (a client in pymavlink) becomes tcpout://; a serial device, with `baud` or a
    ',BAUD' suffix, becomes serial://DEVICE:BAUD. MAVSDK's own forms pass through.
    """

    def bad(why: str) -> UserError:
        return UserError(
            f"autopilot.url {url!r}: {why} (allowed: udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, "
            f"tcpin:HOST:PORT, a serial device such as /dev/ttyAMA0, or MAVSDK's udpin://HOST:PORT forms)"
        )

    if m := _SERIAL.match(url):
        return f"serial://{m[1]}:{int(m[2] or baud or DEFAULT_BAUD)}"
    scheme, sep, rest = url.partition("://")
    if sep:
        if scheme not in _NATIVE:
            raise bad(f"unknown scheme {scheme}://")
        if scheme.startswith("serial"):
            return url
    else:
        scheme, sep, rest = url.partition(":")
        if scheme not in _SCHEMES:
            raise bad("not a MAVLink connection string")
        scheme = _SCHEMES[scheme]
    m = _HOST_PORT.match(rest)
    if not m:
        raise bad("expected HOST:PORT after the scheme")
    if not 1 <= int(m[2]) <= 65535:
        raise bad(f"port {int(m[2])} is out of range (1 to 65535)")
    if scheme == "tcpout":  # MAVSDK accepts any TCP host and retries for ever: an unknown name is an error now
        try:
            socket.getaddrinfo(m[1].strip("[]"), int(m[2]), type=socket.SOCK_STREAM)
        except OSError as exc:
            raise UserError(f"autopilot.url {url!r}: host {m[1]!r} is unreachable ({exc})") from None
    return f"{scheme}://{m[1]}:{int(m[2])}"


def _number(values: list, index: int) -> float:
    """values[index] as a float; missing or not a number (MAVSDK writes NaN as null): NaN, which the setters count."""
    x = values[index] if index < len(values) else None
    return float(x) if isinstance(x, int | float) else math.nan


def _quiet_debug(level: LogLevel, _message: str, _file: str | None, _line: int) -> bool:
    """MAVSDK logs every message it sees at DEBUG to stdout; keep its info, warnings and errors."""
    return level == LogLevel.DEBUG


class MavsdkLink:
    """A connection to one autopilot speaking `dialect` through MAVSDK, e.g. url 'udpin:0.0.0.0:14540';
    positions relative to `origin`."""

    def __init__(
        self,
        url: str,
        source_system: int,
        dialect: Dialect,
        origin: GeoOrigin,
        source_component: int = mav.MAV_COMP_ID_ONBOARD_COMPUTER,
        tlog: Path | None = None,
        baud: int | None = None,
    ):
        if tlog is not None:  # MAVSDK hands out parsed messages, not the packets a .tlog records
            raise UserError('log.tlog: not available with autopilot.backend = "mavsdk" (use "pymavlink")')
        self.dialect, self.origin = dialect, origin
        self.url = mavsdk_url(url, baud)
        log_subscribe(_quiet_debug)
        config = Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)  # heartbeats, always
        config.system_id, config.component_id = source_system, source_component
        self._mavsdk = Mavsdk(config)
        config.destroy()
        result = self._mavsdk.add_any_connection(self.url)
        if result != ConnectionResult.SUCCESS:
            self._mavsdk.destroy()
            raise UserError(f"autopilot.url {url!r}: MAVSDK cannot open {self.url} ({result.name})")
        self._state_lock = threading.Lock()
        self._telemetry = Telemetry(origin, dialect)
        self.target_system = 0
        self._system = None  # the discovered autopilot: owns the plugins below
        self._tel: TelemetryPlugin | None = None
        self._action: Action | None = None
        self._direct: MavlinkDirect | None = None
        self._closing = threading.Event()
        self._calls = 0  # blocking MAVSDK calls in flight; close() waits for them
        self._calls_done = threading.Condition()
        self._attach = threading.Thread(target=self._attach_loop, name="mavsdk-attach", daemon=True)
        self._attach.start()

    # --- discovery and subscriptions -----------------------------------------------------
    def _attach_loop(self) -> None:
        while not self._closing.is_set():
            system = self._mavsdk.first_autopilot(ATTACH_POLL_S)
            if system is not None:
                if not self._closing.is_set():
                    self._subscribe(system)
                return

    def _subscribe(self, system) -> None:
        sysid = system.get_system_id()
        tel, action, direct = TelemetryPlugin(system), Action(system), MavlinkDirect(system)
        with self._state_lock:
            self.target_system = sysid
        direct.subscribe_message("HEARTBEAT", self._on_heartbeat)
        direct.subscribe_message("OBSTACLE_DISTANCE", self._on_obstacle)
        direct.subscribe_message("ODOMETRY", self._on_odometry)
        direct.subscribe_message("ESTIMATOR_STATUS", self._on_estimator_status)
        tel.subscribe_position(self._on_position)
        tel.subscribe_velocity_ned(self._on_velocity)
        tel.subscribe_attitude_euler(self._on_attitude)
        tel.subscribe_landed_state(self._on_landed)
        tel.subscribe_battery(self._on_battery)
        with self._state_lock:
            self._system, self._tel, self._action, self._direct = system, tel, action, direct

    def _fields(self, msg: MavlinkMessage) -> dict | None:
        """The message's fields, if it comes from our autopilot (component 1 of the target system)."""
        if msg.system_id != self.target_system or msg.component_id != mav.MAV_COMP_ID_AUTOPILOT1:
            return None
        try:
            return json.loads(msg.fields_json)
        except ValueError:
            with self._state_lock:
                self._telemetry.malformed += 1
            return None

    def _on_heartbeat(self, msg: MavlinkMessage, _ud) -> None:
        f = self._fields(msg)
        if f is None or f.get("type") == mav.MAV_TYPE_GCS:
            return
        with self._state_lock:
            self._telemetry.heartbeat(int(f["base_mode"]), int(f["custom_mode"]), time.monotonic())

    def _on_obstacle(self, msg: MavlinkMessage, _ud) -> None:
        f = self._fields(msg)
        if f is not None:
            with self._state_lock:
                self._telemetry.obstacle_distance(f, time.monotonic())

    def _on_odometry(self, msg: MavlinkMessage, _ud) -> None:
        f = self._fields(msg)
        if f is not None:
            cov = f.get("pose_covariance") or []
            with self._state_lock:
                self._telemetry.position_accuracy(_number(cov, 0), _number(cov, 6))

    def _on_estimator_status(self, msg: MavlinkMessage, _ud) -> None:
        f = self._fields(msg)
        if f is not None:
            with self._state_lock:
                self._telemetry.horizontal_accuracy(_number([f.get("pos_horiz_accuracy")], 0))

    def _on_position(self, p, _ud) -> None:
        home = p.absolute_altitude_m - p.relative_altitude_m
        with self._state_lock:
            self._telemetry.position(p.latitude_deg, p.longitude_deg, p.absolute_altitude_m, home)

    def _on_velocity(self, v, _ud) -> None:
        with self._state_lock:
            self._telemetry.velocity(np.array([v.north_m_s, v.east_m_s, v.down_m_s], dtype=float))

    def _on_attitude(self, e, _ud) -> None:
        with self._state_lock:
            self._telemetry.heading(math.radians(e.yaw_deg))

    def _on_landed(self, state, _ud) -> None:
        with self._state_lock:
            self._telemetry.landed_state(_LANDED.get(state, mav.MAV_LANDED_STATE_UNDEFINED))

    def _on_battery(self, b, _ud) -> None:
        with self._state_lock:
            self._telemetry.battery(b.remaining_percent)

    def state(self) -> VehicleState:
        with self._state_lock:
            return self._telemetry.state

    def counters(self) -> LinkCounters:
        with self._state_lock:
            return self._telemetry.counters()

    # --- commands --------------------------------------------------------------------------
    def _call(self, what: str, fn: Callable[[Action, MavlinkDirect], str]) -> CommandResult:
        """Run one blocking MAVSDK request, `fn` giving the MAV_RESULT name; every outcome is a CommandResult."""
        with self._calls_done:
            action, direct = self._action, self._direct
            if self._closing.is_set() or action is None or direct is None:
                why = "link closed" if self._closing.is_set() else "autopilot not discovered yet"
                return CommandResult(what, None, why)
            self._calls += 1
        try:
            return CommandResult(what, fn(action, direct))
        except ActionError as exc:
            code = _MAV_RESULT.get(exc.result, mav.MAV_RESULT_FAILED)
            return CommandResult(what, None if code is None else result_name(code), exc.result.name)
        except MavlinkDirectError as exc:
            return CommandResult(what, None, exc.result.name)
        except Exception as exc:  # noqa: BLE001 - a MAVSDK failure must reach the daemon as a result
            return CommandResult(what, None, f"{exc.__class__.__name__}: {exc}")
        finally:
            with self._calls_done:
                self._calls -= 1
                self._calls_done.notify_all()

    def _action_call(self, what: str, *steps: Callable[[Action], object]) -> CommandResult:
        """Action requests in turn; each raises ActionError unless the autopilot accepted it."""

        def run(action: Action, _direct: MavlinkDirect) -> str:
            for step in steps:
                step(action)
            return result_name(mav.MAV_RESULT_ACCEPTED)

        return self._call(what, run)

    def _command(self, what: str, command: int, *params: float) -> CommandResult:
        """COMMAND_LONG through MavlinkDirect (MAVSDK retries, waits past IN_PROGRESS); params finite (JSON)."""
        p = [float(x) for x in params] + [0.0] * (7 - len(params))

        def run(_action: Action, direct: MavlinkDirect) -> str:
            fields = {"target_system": self.target_system, "target_component": mav.MAV_COMP_ID_AUTOPILOT1,
                      "command": command, "confirmation": 0, **{f"param{i + 1}": x for i, x in enumerate(p)}}  # fmt: skip
            msg = MavlinkMessage(
                "COMMAND_LONG", 0, 0, self.target_system, mav.MAV_COMP_ID_AUTOPILOT1, json.dumps(fields)
            )
            return result_name(int(json.loads(direct.send_command(msg).fields_json)["result"]))

        return self._call(what, run)

    def arm(self) -> CommandResult:
        return self._action_call("arm", Action.arm)

    def disarm(self) -> CommandResult:
        return self._action_call("disarm", Action.disarm)

    def takeoff(self, altitude_up_m: float) -> CommandResult:
        """MAVSDK takes the altitude above home (its takeoff altitude), then MAV_CMD_NAV_TAKEOFF."""
        home_up = self.state().home_up
        if home_up is None:
            return CommandResult("takeoff", None, "home altitude not known yet")
        above_home = altitude_up_m - home_up
        return self._action_call("takeoff", lambda a: a.set_takeoff_altitude(above_home), Action.takeoff)

    def land(self) -> CommandResult:
        return self._action_call("land", Action.land)

    def set_mode(self, mode: FlightMode) -> CommandResult:
        name, params = self.dialect.mode_command(mode)
        return self._command(f"set_mode {name}", mav.MAV_CMD_DO_SET_MODE, *params)

    def send_velocity(self, velocity_enu: np.ndarray, yaw_enu: float) -> None:
        """One offboard velocity setpoint, sent once (see the module docstring: no resending behind the daemon)."""
        direct = self._direct
        if direct is None or self._closing.is_set():
            return
        v = enu_to_ned(velocity_enu)
        fields = {
            "time_boot_ms": int(time.monotonic() * 1000) & 0xFFFFFFFF,
            "target_system": self.target_system, "target_component": mav.MAV_COMP_ID_AUTOPILOT1,
            "coordinate_frame": mav.MAV_FRAME_LOCAL_NED, "type_mask": self.dialect.velocity_type_mask,
            "x": 0.0, "y": 0.0, "z": 0.0, "vx": float(v[0]), "vy": float(v[1]), "vz": float(v[2]),
            "afx": 0.0, "afy": 0.0, "afz": 0.0,
            "yaw": heading_ned(yaw_enu), "yaw_rate": 0.0,
        }  # fmt: skip
        msg = MavlinkMessage("SET_POSITION_TARGET_LOCAL_NED", 0, 0, self.target_system, 1, json.dumps(fields))
        try:
            direct.send_message(msg)
        except (MavlinkDirectError, RuntimeError):
            pass  # link down or closing: the daemon's heartbeat watchdog notices

    def close(self) -> None:
        """Stop discovery, let a command in flight finish (bounded), then release MAVSDK. Idempotent."""
        with self._calls_done:
            if self._closing.is_set():
                return
            self._closing.set()
            self._calls_done.wait_for(lambda: self._calls == 0, timeout=CLOSE_WAIT_S)
        self._attach.join(timeout=ATTACH_POLL_S * 4)
        with self._state_lock:
            self._action = self._direct = None
        self._mavsdk.destroy()
