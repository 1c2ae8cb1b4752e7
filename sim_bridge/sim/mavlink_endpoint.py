"""One simulated autopilot's MAVLink 2 link: a UDP socket, commands with ACKs, setpoints, streams.

Ports follow PX4 SITL: vehicle i binds 127.0.0.1:(base + 40 + i) and sends to
127.0.0.1:(base + i), where the companion listens (`udpin:0.0.0.0:14540+i`). Like PX4 it
also answers whoever last sent it a valid packet, if that is another address, and with
a GCS port (PX4 SITL's 14550) it sends everything there too, so one ground station sees
every vehicle and can command each through the address its packets came from.
System id i + 1, component 1 (MAV_COMP_ID_AUTOPILOT1).

Encoding and parsing use pymavlink's generated MAVLink 2 class (the one
`mavutil.mavlink` is under MAVLINK20); it is imported directly so the wire version does
not depend on an environment variable. Each datagram is parsed on its own: malformed
bytes, truncated packets and messages for other systems are counted and dropped, and a
message whose fields are unusable is counted, never raised.

With a signing key (`companion.link.signing`, `swarm-sim --signing-key`) the vehicle signs
what it sends and acts only on what is signed with the key: an unsigned or badly signed
packet (a forged setpoint or command from anyone on the UDP port) is counted and dropped,
and does not even make its sender the peer the vehicle answers.

Served: COMMAND_LONG / COMMAND_INT (one decoding path) with COMMAND_ACK, offboard
setpoints (`setpoint_decode`), the parameter and mission protocols (`param_protocol`,
`mission_protocol`), TIMESYNC, the telemetry streams (`telemetry`) with
SET_MESSAGE_INTERVAL / REQUEST_MESSAGE, and every vehicle event as STATUSTEXT.
`cut_link` models a radio outage: nothing in or out for a while. MAV_CMD_INJECT_FAILURE of
FAILURE_UNIT_SYSTEM_MAVLINK_SIGNAL (PX4's `failure mavlink_signal off`) cuts only the companion's
link (the offboard port, base + i) until the matching OK, while a ground station on the GCS port,
which sent the command, keeps its own link to send that OK.
"""

from __future__ import annotations

import errno
import math
import socket
from collections import Counter
from collections.abc import Callable
from typing import NamedTuple

from pymavlink.dialects.v20 import common as mavlink

from companion.errors import UserError
from companion.frames import GeoOrigin
from companion.link import px4, signing
from sim_bridge.sim import mission_protocol, param_protocol, setpoint_decode
from sim_bridge.sim.lidar import Lidar
from sim_bridge.sim.telemetry import Telemetry
from sim_bridge.sim.vehicle import Result, Vehicle

MAV = mavlink
HOST = "127.0.0.1"
FORCE_MAGIC = 21196  # MAV_CMD_COMPONENT_ARM_DISARM param2: force (arm/disarm in any state)
STATUSTEXT_LEN = 50  # characters per STATUSTEXT; longer texts go out in chunks
SIGNING_LINK_ID = 0  # the vehicle's one link (PX4 signs with its MAVLink instance's channel)
# MAV_CMD_INJECT_FAILURE param1 -> the vehicle's failure unit
FAILURE_UNITS = {
    MAV.FAILURE_UNIT_SENSOR_GPS: "gps",
    MAV.FAILURE_UNIT_SENSOR_DISTANCE_SENSOR: "lidar",
    MAV.FAILURE_UNIT_SYSTEM_MOTOR: "motor",
    MAV.FAILURE_UNIT_SYSTEM_MAVLINK_SIGNAL: "mavlink",
}
# Vehicle event texts -> STATUSTEXT severity (first match; otherwise INFO)
_SEVERITY = (
    ("crashed", MAV.MAV_SEVERITY_CRITICAL),
    ("critical", MAV.MAV_SEVERITY_CRITICAL),
    ("lost", MAV.MAV_SEVERITY_WARNING),
    ("battery", MAV.MAV_SEVERITY_WARNING),
    ("failure injected", MAV.MAV_SEVERITY_WARNING),
)

# Default stream intervals (s), as PX4's onboard MAVLink instance sends them here.
DEFAULT_INTERVALS = {
    MAV.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 0.05,
    MAV.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 0.05,
    MAV.MAVLINK_MSG_ID_ATTITUDE: 0.05,
    MAV.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 0.2,
    MAV.MAVLINK_MSG_ID_OBSTACLE_DISTANCE: 0.1,
    MAV.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    MAV.MAVLINK_MSG_ID_BATTERY_STATUS: 1.0,
    MAV.MAVLINK_MSG_ID_GPS_RAW_INT: 0.2,
    MAV.MAVLINK_MSG_ID_ODOMETRY: 1.0 / 30.0,
    MAV.MAVLINK_MSG_ID_ESTIMATOR_STATUS: 1.0,
}


# Commands the vehicle may refuse (ArduPilot ACKs such a refusal FAILED, PX4 DENIED)
_VEHICLE_COMMANDS = (
    MAV.MAV_CMD_COMPONENT_ARM_DISARM,
    MAV.MAV_CMD_NAV_TAKEOFF,
    MAV.MAV_CMD_NAV_LAND,
    MAV.MAV_CMD_NAV_RETURN_TO_LAUNCH,
    MAV.MAV_CMD_DO_SET_MODE,
)


class Command(NamedTuple):
    """A COMMAND_LONG or COMMAND_INT, reduced to what the vehicle acts on."""

    command: int
    params: tuple[float, float, float, float, float, float, float]

    @staticmethod
    def of(msg: mavlink.MAVLink_message) -> Command:
        if msg.get_type() == "COMMAND_INT":  # x, y: lat/lon degE7 (unused by the commands served), z: altitude
            rest = (float(msg.x), float(msg.y), float(msg.z))
        else:
            rest = (msg.param5, msg.param6, msg.param7)
        return Command(msg.command, (msg.param1, msg.param2, msg.param3, msg.param4, *rest))


def severity_of(text: str) -> int:
    """The STATUSTEXT severity of a vehicle event: crashes critical, failsafes warnings."""
    return next((sev for word, sev in _SEVERITY if word in text), MAV.MAV_SEVERITY_INFO)


BUNDLE_BYTES = 1200  # a bundle of stream messages is sent before it grows past this (within one Ethernet frame)


class _Sender:
    """File-like sink for the encoder: each packet goes to the remote and to the last peer.

    While `bundle` is a list the packets collect in it instead, for one datagram (`VehicleEndpoint.send_due`)."""

    def __init__(self, endpoint: VehicleEndpoint) -> None:
        self.ep = endpoint
        self.bundle: list[bytes] | None = None
        self.size = 0

    def write(self, buf: bytes) -> None:
        if self.bundle is None:
            self.ep.sendto(buf)
            return
        if self.size + len(buf) > BUNDLE_BYTES:
            self.flush()
        self.bundle.append(buf)
        self.size += len(buf)

    def flush(self) -> None:
        if self.bundle:
            self.ep.sendto(b"".join(self.bundle), len(self.bundle))
            self.bundle.clear()
        self.size = 0


class VehicleEndpoint:
    """The MAVLink side of one vehicle; the simulator loop calls `receive` and `send_due`.

    `on_event` is the simulator's log; the vehicle's own events come in through
    `vehicle_event`, which logs them and sends them as STATUSTEXT.
    """

    def __init__(
        self,
        index: int,
        vehicle: Vehicle,
        lidar: Lidar,
        geo: GeoOrigin,
        base_port: int,
        boot_time: float,
        on_event: Callable[[str], None] | None = None,
        gcs_port: int | None = None,
        signing_key: bytes | None = None,
    ) -> None:
        self.sysid = index + 1
        self.local = (HOST, base_port + px4.VEHICLE_PORT_OFFSET + index)
        self.remote = (HOST, base_port + index)
        self._fixed = (self.remote,) if gcs_port is None else (self.remote, (HOST, gcs_port))  # always sent to
        self.vehicle = vehicle
        self.geo = geo
        self.boot = boot_time
        self.on_event = on_event
        self.sock: socket.socket | None = None
        self.peer: tuple[str, int] | None = None
        self.stats: Counter[str] = Counter()
        self._sender = _Sender(self)
        self.tx = mavlink.MAVLink(self._sender, srcSystem=self.sysid, srcComponent=MAV.MAV_COMP_ID_AUTOPILOT1)
        self._key = signing_key
        self._streams_seen: dict = {}  # signing: the last timestamp per sender stream, kept over parser resets
        if signing_key is not None:
            signing.enable(self.tx, signing_key, SIGNING_LINK_ID)
        self.rx = self._parser()
        self.telemetry = Telemetry(self.tx, vehicle, geo, lidar, boot_time)
        self.param_server = param_protocol.ParamServer(self.tx, vehicle.params, self.stats, self.say)
        self.mission_server = mission_protocol.MissionServer(self.tx, self.stats, self.say)
        stagger = (index % 2) * 0.025  # spread vehicles' 20 Hz bursts over the two 40 Hz ticks
        self._streams = {mid: [dt, boot_time + stagger] for mid, dt in DEFAULT_INTERVALS.items()}
        self._reported = (vehicle.custom_mode, vehicle.armed)  # what the last HEARTBEAT said
        self._cuts: list[tuple[float, float]] = []  # link outages, [start, end)
        self._link_down = False
        self.companion_cut = False  # the companion's link cut by an injected mavlink_signal failure
        self._text_id = 0  # STATUSTEXT chunk sequence id

    def _parser(self) -> mavlink.MAVLink:
        p = mavlink.MAVLink(None, srcSystem=self.sysid, srcComponent=MAV.MAV_COMP_ID_AUTOPILOT1)
        p.robust_parsing = True
        if self._key is not None:
            signing.enable(p, self._key, SIGNING_LINK_ID, streams=self._streams_seen)
        return p

    # ---- socket --------------------------------------------------------------------------
    def open(self) -> None:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.bind(self.local)
        except OSError as exc:
            s.close()
            if exc.errno == errno.EADDRINUSE:
                raise UserError(
                    f"UDP port {self.local[1]} (vehicle {self.sysid}) is already in use: stop the other simulator "
                    f"or PX4 SITL using it, or pick another --base-port"
                ) from None
            raise UserError(
                f"cannot bind UDP {self.local[0]}:{self.local[1]} (vehicle {self.sysid}): {exc.strerror}"
            ) from None
        s.setblocking(False)
        self.sock = s

    def bound(self) -> socket.socket:
        """The socket open() bound (RuntimeError before it or after close())."""
        if self.sock is None:
            raise RuntimeError(f"vehicle {self.sysid}: endpoint not open")
        return self.sock

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None

    def cut_link(self, start: float, duration: float) -> None:
        """Drop everything in and out during [start, start + duration) (a radio outage; counted)."""
        self._cuts.append((start, start + duration))

    def _update_link(self, now: float) -> None:
        self._cuts = [c for c in self._cuts if now < c[1]]
        self._link_down = any(a <= now for a, _b in self._cuts)

    def sendto(self, buf: bytes, messages: int = 1) -> None:
        """Send one datagram of `messages` MAVLink packets (the counters count packets)."""
        if self.sock is None:
            return
        if self._link_down:
            self.stats["cut_tx"] += messages
            return
        for addr in self._fixed if self.peer is None or self.peer in self._fixed else (*self._fixed, self.peer):
            if self.companion_cut and addr == self.remote:
                self.stats["cut_tx"] += messages
                continue
            try:
                self.sock.sendto(buf, addr)
            except (BlockingIOError, ConnectionRefusedError):
                self.stats["send_dropped"] += messages  # nobody listening yet, or a full buffer: UDP drops too
            except OSError:
                self.stats["send_errors"] += messages

    def receive(self, now: float, budget: int = 256) -> None:
        """Drain up to `budget` datagrams from the socket."""
        self._update_link(now)
        sock = self.bound()
        for _ in range(budget):
            try:
                data, addr = sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # e.g. ICMP port unreachable from an earlier send
                self.stats["recv_errors"] += 1
                continue
            if self._link_down or (self.companion_cut and addr == self.remote):
                self.stats["cut_rx"] += 1
                continue
            self.handle_datagram(data, addr, now)

    # ---- inbound ---------------------------------------------------------------------------
    def handle_datagram(self, data: bytes, addr: tuple[str, int], now: float) -> None:
        self._keep_signing_time()
        try:
            msgs = self.rx.parse_buffer(data) or []
        except Exception:  # noqa: BLE001 - a parser bug must not take the simulator down
            msgs = []
            self.stats["malformed"] += 1
            self.rx = self._parser()
        if self.rx.buf_len() > 0:  # a truncated packet: drop it rather than splice it with the next datagram
            self.stats["malformed"] += 1
            self.rx = self._parser()
        for msg in msgs:
            kind = msg.get_type()
            if kind == "BAD_DATA":
                self._drop(msg, addr)
                continue
            if isinstance(msg, mavlink.MAVLink_unknown):  # an id outside common.xml (its CRC cannot be checked)
                self.stats["unknown_id"] += 1
                continue
            self.peer = addr  # answer whoever sent this valid packet, the ACK it is about to get included
            self.stats["received"] += 1
            try:
                self._dispatch(kind, msg, now)
            except (ValueError, TypeError, OverflowError, ArithmeticError) as exc:
                self.stats["bad_fields"] += 1
                self._event(f"dropped {kind} with unusable fields ({exc.__class__.__name__})")

    def _drop(self, msg: mavlink.MAVLink_message, addr: tuple[str, int]) -> None:
        """Count a packet that did not parse or that signing rejected; the first rejection of each kind is logged."""
        why = signing.rejection(msg)
        self.stats[why or "malformed"] += 1
        if why is not None and self.stats[why] == 1:
            fix = (
                "not signed with --signing-key (a forgery or another key)"
                if why == "bad_signature"
                else "signing is required"
            )
            self._event(f"dropped {signing.describe(msg)} at {addr[0]}:{addr[1]}: {fix}; further drops are counted")

    def _keep_signing_time(self) -> None:
        if self._key is not None:
            signing.keep_time(self.tx)
            signing.keep_time(self.rx)

    def _addressed(self, msg: mavlink.MAVLink_message, broadcast: bool) -> bool:
        """Meant for this autopilot (system id, or 0 where the protocol allows broadcast); counted if not."""
        system_ok = msg.target_system == self.sysid or (broadcast and msg.target_system == 0)
        if system_ok and msg.target_component in (0, MAV.MAV_COMP_ID_AUTOPILOT1):
            return True
        self.stats["other_system"] += 1
        return False

    def _dispatch(self, kind: str, msg: mavlink.MAVLink_message, now: float) -> None:
        if kind in ("COMMAND_LONG", "COMMAND_INT"):
            if self._addressed(msg, broadcast=True):
                self._command(Command.of(msg), msg, now)
        elif kind in ("SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_GLOBAL_INT"):
            if self._addressed(msg, broadcast=False):
                self._setpoint(msg, now)
        elif kind in param_protocol.KINDS:
            if self._addressed(msg, broadcast=False):
                self.param_server.handle(kind, msg)
        elif kind in mission_protocol.KINDS:
            if self._addressed(msg, broadcast=False):
                self.mission_server.handle(kind, msg)
        elif kind == "TIMESYNC":
            self._timesync(msg, now)
        else:
            self.stats["unhandled"] += 1  # heartbeats, telemetry of other systems, unknown ids

    def _setpoint(self, msg: mavlink.MAVLink_message, now: float) -> None:
        d = setpoint_decode.decode(msg, self.vehicle, self.geo)
        if d.target is None:
            self.stats[f"setpoint_ignored_{d.dropped}"] += 1
            return
        if d.clamped:
            self.stats["setpoint_clamped"] += 1
        if not self.vehicle.offboard_setpoint(now, d.target):
            self.stats["setpoint_ignored_mode"] += 1  # ArduPilot: not in GUIDED, or taking off
            return
        self.stats["setpoints"] += 1

    def _timesync(self, msg: mavlink.MAVLink_message, now: float) -> None:
        """Answer a request (tc1 == 0) with our clock in ns, echoing ts1; replies to others are not ours."""
        if msg.tc1 != 0:
            self.stats["timesync_ignored"] += 1
            return
        self.stats["timesync"] += 1
        self.tx.send(self.tx.timesync_encode(int((now - self.boot) * 1e9), msg.ts1))

    # ---- commands --------------------------------------------------------------------------
    def _command(self, cmd: Command, msg: mavlink.MAVLink_message, now: float) -> None:
        if any(math.isinf(p) for p in cmd.params):  # NaN may mean "default"; infinity never means anything
            self.stats["command_bad_params"] += 1
            result = Result.DENIED
        else:
            result = self._execute(cmd, now)
        self.stats["commands"] += 1
        ack = self.tx.command_ack_encode(
            cmd.command, int(result), target_system=msg.get_srcSystem(), target_component=msg.get_srcComponent()
        )
        self.tx.send(ack)
        self._after_ack(cmd, result, now)

    def _execute(self, cmd: Command, now: float) -> Result:
        v, p = self.vehicle, cmd.params
        if cmd.command in _VEHICLE_COMMANDS:
            result = self._vehicle_command(cmd, now)
            refused = v.personality.refused  # ArduPilot ACKs every refusal FAILED
            return (
                Result(refused)
                if refused is not None and result not in (Result.ACCEPTED, Result.UNSUPPORTED)
                else result
            )
        if cmd.command == MAV.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._set_interval(p[0], p[1])
        if cmd.command == MAV.MAV_CMD_REQUEST_MESSAGE:
            mid = _msg_id(p[0])
            return Result.ACCEPTED if mid is not None and self.telemetry.available(mid) else Result.DENIED
        if cmd.command in (MAV.MAV_CMD_GET_HOME_POSITION, MAV.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            return Result.ACCEPTED
        if cmd.command == MAV.MAV_CMD_INJECT_FAILURE:
            return self._inject_failure(p)
        return Result.UNSUPPORTED

    def _vehicle_command(self, cmd: Command, now: float) -> Result:
        v, p = self.vehicle, cmd.params
        if cmd.command == MAV.MAV_CMD_COMPONENT_ARM_DISARM:
            force = p[1] == FORCE_MAGIC
            if p[0] == 1.0:
                return self._arm(now, force)
            if p[0] == 0.0:
                return v.disarm(now, force)
            return Result.DENIED
        if cmd.command == MAV.MAV_CMD_NAV_TAKEOFF:  # param7: altitude AMSL, ArduPilot: above home (NaN: default)
            above = v.home[2] if v.personality.takeoff_above_home else -self.geo.alt_m
            return v.takeoff(now, p[6] + above if math.isfinite(p[6]) else None)
        if cmd.command == MAV.MAV_CMD_NAV_LAND:
            return v.set_mode("land", now)
        if cmd.command == MAV.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return v.set_mode("rtl", now)
        return self._set_mode(p, now)

    def _arm(self, now: float, force: bool) -> Result:
        """Arm; a denial is explained in a STATUSTEXT, as PX4 ("Arming denied: ...") and ArduPilot ("PreArm: ...") do."""
        why = self.vehicle.arming_blocker(now)
        result = self.vehicle.arm(now, force)
        if result != Result.ACCEPTED:
            self.say(
                f"{self.vehicle.personality.arm_refusal_prefix}{why or 'vehicle crashed'}", MAV.MAV_SEVERITY_CRITICAL
            )
        return result

    def _inject_failure(self, p: tuple[float, ...]) -> Result:
        """MAV_CMD_INJECT_FAILURE as PX4: DENIED unless SYS_FAILURE_EN is 1; only OK/OFF of GPS, lidar, motors, link."""
        if self.vehicle.params.failure_injection != 1:
            return Result.DENIED
        if not all(math.isfinite(x) for x in p[:3]):
            return Result.DENIED
        unit = FAILURE_UNITS.get(int(p[0]))
        kind = int(p[1])
        if unit is None or kind not in (MAV.FAILURE_TYPE_OK, MAV.FAILURE_TYPE_OFF):
            return Result.UNSUPPORTED
        if unit == "mavlink":
            self.companion_cut = kind == MAV.FAILURE_TYPE_OFF
            self._event(f"failure injected: companion mavlink link {'off' if self.companion_cut else 'ok'}")
            return Result.ACCEPTED
        return self.vehicle.inject_failure(unit, kind == MAV.FAILURE_TYPE_OFF, int(p[2]))

    def _after_ack(self, cmd: Command, result: Result, now: float) -> None:
        """Requested messages follow their ACK, as PX4 sends them."""
        if result != Result.ACCEPTED:
            return
        wanted = {
            MAV.MAV_CMD_REQUEST_MESSAGE: _msg_id(cmd.params[0]),
            MAV.MAV_CMD_GET_HOME_POSITION: MAV.MAVLINK_MSG_ID_HOME_POSITION,
            MAV.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: MAV.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
        }.get(cmd.command)
        if wanted is not None:
            self.tx.send(self.telemetry.producers[wanted](now))

    def _set_mode(self, p: tuple[float, ...], now: float) -> Result:
        if not all(math.isfinite(x) for x in p[:3]):
            return Result.DENIED
        if not int(p[0]) & MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return Result.UNSUPPORTED  # only custom modes (PX4's, ArduPilot's) are modelled
        name = self.vehicle.personality.decode_set_mode(p[1], p[2])
        if name.startswith("unknown"):
            return Result.DENIED
        return self.vehicle.set_mode(name, now)

    def _set_interval(self, param1: float, param2: float) -> Result:
        mid = _msg_id(param1)
        if mid not in self.telemetry.producers or not math.isfinite(param2):
            return Result.DENIED
        if param2 < 0:  # -1: stop the stream
            self._streams.pop(mid, None)
        else:
            dt = DEFAULT_INTERVALS.get(mid, 1.0) if param2 == 0 else max(param2 * 1e-6, 0.005)
            due = self._streams.get(mid, [dt, 0.0])[1]
            self._streams[mid] = [dt, due]
        return Result.ACCEPTED

    # ---- outbound ----------------------------------------------------------------------------
    def send_due(self, now: float) -> None:
        """Send every stream whose time has come (one message per stream per call).

        A mode or arming change also sends a HEARTBEAT at once (on top of the 1 Hz ones), so a
        client sees a failsafe within a tick rather than up to a second later. Streams of a
        failed sensor keep their schedule but send nothing.

        What one call sends goes out together, several messages to a datagram, as PX4's MAVLink
        module sends what one iteration of its loop wrote: a datagram per tick instead of one per
        message (a third of the sendto calls, and of the client's wake-ups).
        """
        self._update_link(now)
        self._keep_signing_time()
        self._sender.bundle = []
        try:
            state = (self.vehicle.custom_mode, self.vehicle.armed)
            if state != self._reported and MAV.MAVLINK_MSG_ID_HEARTBEAT in self._streams:
                self.tx.send(self.telemetry.heartbeat(now))
                self._reported = state
            for mid, slot in self._streams.items():
                dt, due = slot
                if now >= due:
                    if self.telemetry.available(mid):
                        self.tx.send(self.telemetry.producers[mid](now))
                    if mid == MAV.MAVLINK_MSG_ID_HEARTBEAT:
                        self._reported = (self.vehicle.custom_mode, self.vehicle.armed)
                    slot[1] = due + dt if due + dt > now else now + dt  # no catch-up burst after a stall
            self._sender.flush()
        finally:
            self._sender.bundle = None

    def vehicle_event(self, text: str) -> None:
        """The vehicle's `on_event`: to the simulator log and to the client as STATUSTEXT."""
        self.say(text, severity_of(text))

    def say(self, text: str, severity: int) -> None:
        """Log `text` and send it as STATUSTEXT (in 50-character chunks sharing an id if longer)."""
        self._event(text)
        raw = text.encode("utf-8", errors="replace")
        stop = len(raw) + 1 if len(raw) > STATUSTEXT_LEN else 1  # a full last chunk is followed by an empty one
        chunks = [raw[i : i + STATUSTEXT_LEN] for i in range(0, stop, STATUSTEXT_LEN)]
        text_id = 0
        if len(chunks) > 1:
            self._text_id = self._text_id % 0xFFFF + 1
            text_id = self._text_id
        for seq, chunk in enumerate(chunks):
            self.tx.send(self.tx.statustext_encode(severity, chunk, id=text_id, chunk_seq=seq))
        self.stats["statustext"] += 1

    def _event(self, text: str) -> None:
        if self.on_event is not None:
            self.on_event(text)


def _msg_id(param: float) -> int | None:
    return int(param) if math.isfinite(param) else None
