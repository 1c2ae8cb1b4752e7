"""One simulated autopilot's MAVLink 2 link: a UDP socket, commands with ACKs, setpoints, streams.

Ports follow PX4 SITL: vehicle i binds 127.0.0.1:(base + 40 + i) and sends to
127.0.0.1:(base + i), where the companion listens (`udpin:0.0.0.0:14540+i`). Like PX4 it
also answers whoever last sent it a valid packet, if that is another address.
System id i + 1, component 1 (MAV_COMP_ID_AUTOPILOT1).

Encoding and parsing use pymavlink's generated MAVLink 2 class (the one
`mavutil.mavlink` is under MAVLINK20); it is imported directly so the wire version does
not depend on an environment variable. Each datagram is parsed on its own: malformed
bytes, truncated packets and messages for other systems are counted and dropped.
"""

from __future__ import annotations

import errno
import math
import socket
from collections import Counter
from collections.abc import Callable

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from companion.errors import UserError
from companion.frames import GeoOrigin, ned_to_enu
from companion.link import px4
from sim_bridge.lidar import Lidar
from sim_bridge.telemetry import Telemetry
from sim_bridge.vehicle import Result, Vehicle

MAV = mavlink
HOST = "127.0.0.1"
FORCE_MAGIC = 21196  # MAV_CMD_COMPONENT_ARM_DISARM param2: force (arm/disarm in any state)
MASK_VEL_YAW = 0x09C7  # velocity + yaw (MAVSDK's offboard velocity NED)
MASK_VEL_YAW_RATE = 0x05C7  # velocity + yaw rate

# Default stream intervals (s), as PX4's onboard MAVLink instance sends them here.
DEFAULT_INTERVALS = {
    MAV.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 0.05,
    MAV.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 0.05,
    MAV.MAVLINK_MSG_ID_ATTITUDE: 0.05,
    MAV.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 0.2,
    MAV.MAVLINK_MSG_ID_OBSTACLE_DISTANCE: 0.1,
}


class _Sender:
    """File-like sink for the encoder: each packet goes to the remote and to the last peer."""

    def __init__(self, endpoint: VehicleEndpoint) -> None:
        self.ep = endpoint

    def write(self, buf: bytes) -> None:
        self.ep.sendto(buf)


class VehicleEndpoint:
    """The MAVLink side of one vehicle; the simulator loop calls `receive` and `send_due`."""

    def __init__(
        self,
        index: int,
        vehicle: Vehicle,
        lidar: Lidar,
        geo: GeoOrigin,
        base_port: int,
        boot_time: float,
        on_event: Callable[[str], None] | None = None,
    ) -> None:
        self.sysid = index + 1
        self.local = (HOST, base_port + px4.VEHICLE_PORT_OFFSET + index)
        self.remote = (HOST, base_port + index)
        self.vehicle = vehicle
        self.geo = geo
        self.on_event = on_event
        self.sock: socket.socket | None = None
        self.peer: tuple[str, int] | None = None
        self.stats: Counter[str] = Counter()
        self.tx = mavlink.MAVLink(_Sender(self), srcSystem=self.sysid, srcComponent=MAV.MAV_COMP_ID_AUTOPILOT1)
        self.rx = self._parser()
        self.telemetry = Telemetry(self.tx, vehicle, geo, lidar, boot_time)
        stagger = (index % 2) * 0.025  # spread vehicles' 20 Hz bursts over the two 40 Hz ticks
        self._streams = {mid: [dt, boot_time + stagger] for mid, dt in DEFAULT_INTERVALS.items()}
        self._reported = (vehicle.custom_mode, vehicle.armed)  # what the last HEARTBEAT said

    def _parser(self) -> mavlink.MAVLink:
        p = mavlink.MAVLink(None, srcSystem=self.sysid, srcComponent=MAV.MAV_COMP_ID_AUTOPILOT1)
        p.robust_parsing = True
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

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None

    def sendto(self, buf: bytes) -> None:
        if self.sock is None:
            return
        for addr in (self.remote, self.peer) if self.peer not in (None, self.remote) else (self.remote,):
            try:
                self.sock.sendto(buf, addr)
            except (BlockingIOError, ConnectionRefusedError):
                self.stats["send_dropped"] += 1  # nobody listening yet, or a full buffer: UDP drops too
            except OSError:
                self.stats["send_errors"] += 1

    def receive(self, now: float, budget: int = 256) -> None:
        """Drain up to `budget` datagrams from the socket."""
        for _ in range(budget):
            try:
                data, addr = self.sock.recvfrom(65535)  # type: ignore[union-attr]
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # e.g. ICMP port unreachable from an earlier send
                self.stats["recv_errors"] += 1
                continue
            self.handle_datagram(data, addr, now)

    # ---- inbound ---------------------------------------------------------------------------
    def handle_datagram(self, data: bytes, addr: tuple[str, int], now: float) -> None:
        try:
            msgs = self.rx.parse_buffer(data) or []
        except Exception:  # noqa: BLE001 - a parser bug must not take the simulator down
            msgs = []
            self.stats["malformed"] += 1
            self.rx = self._parser()
        if self.rx.buf_len() > 0:  # a truncated packet: drop it rather than splice it with the next datagram
            self.stats["malformed"] += 1
            self.rx = self._parser()
        good = False
        for msg in msgs:
            kind = msg.get_type()
            if kind == "BAD_DATA":
                self.stats["malformed"] += 1
                continue
            good = True
            self.stats["received"] += 1
            try:
                self._dispatch(kind, msg, now)
            except (ValueError, TypeError, OverflowError, ArithmeticError) as exc:
                self.stats["bad_fields"] += 1
                self._event(f"dropped {kind} with unusable fields ({exc.__class__.__name__})")
        if good:
            self.peer = addr

    def _dispatch(self, kind: str, msg: mavlink.MAVLink_message, now: float) -> None:
        if kind == "COMMAND_LONG":
            if msg.target_system not in (0, self.sysid) or msg.target_component not in (0, MAV.MAV_COMP_ID_AUTOPILOT1):
                self.stats["other_system"] += 1
                return
            result = self._command(msg, now)
            ack = self.tx.command_ack_encode(
                msg.command, int(result), target_system=msg.get_srcSystem(), target_component=msg.get_srcComponent()
            )
            self.tx.send(ack)
            self._after_ack(msg, result, now)
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            if msg.target_system != self.sysid:
                self.stats["other_system"] += 1
                return
            self._setpoint(msg, now)
        else:
            self.stats["unhandled"] += 1  # heartbeats, telemetry of other systems, unknown ids

    def _setpoint(self, msg: mavlink.MAVLink_message, now: float) -> None:
        vel = np.array([msg.vx, msg.vy, msg.vz], dtype=float)
        if msg.coordinate_frame != MAV.MAV_FRAME_LOCAL_NED or msg.type_mask not in (MASK_VEL_YAW, MASK_VEL_YAW_RATE):
            self.stats["setpoint_ignored"] += 1
            return
        yaw = float(msg.yaw) if msg.type_mask == MASK_VEL_YAW else None
        rate = float(msg.yaw_rate) if msg.type_mask == MASK_VEL_YAW_RATE else None
        angle = yaw if yaw is not None else rate
        if not np.all(np.isfinite(vel)) or angle is None or not math.isfinite(angle):
            self.stats["setpoint_ignored"] += 1
            return
        self.stats["setpoints"] += 1
        self.vehicle.velocity_setpoint(now, ned_to_enu(vel), yaw=yaw, yaw_rate=rate)

    def _command(self, msg: mavlink.MAVLink_message, now: float) -> Result:
        v, cmd = self.vehicle, msg.command
        if cmd == MAV.MAV_CMD_COMPONENT_ARM_DISARM:
            force = msg.param2 == FORCE_MAGIC
            if msg.param1 == 1.0:
                return v.arm(now, force)
            if msg.param1 == 0.0:
                return v.disarm(now, force)
            return Result.DENIED
        if cmd == MAV.MAV_CMD_NAV_TAKEOFF:  # param7: target altitude AMSL (NaN: default height)
            target = msg.param7 - self.geo.alt_m if math.isfinite(msg.param7) else None
            return v.takeoff(now, target)
        if cmd == MAV.MAV_CMD_NAV_LAND:
            return v.set_mode("land", now)
        if cmd == MAV.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return v.set_mode("rtl", now)
        if cmd == MAV.MAV_CMD_DO_SET_MODE:
            return self._set_mode(msg, now)
        if cmd == MAV.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._set_interval(msg.param1, msg.param2)
        if cmd == MAV.MAV_CMD_REQUEST_MESSAGE:
            return Result.ACCEPTED if _msg_id(msg.param1) in self.telemetry.producers else Result.DENIED
        if cmd in (MAV.MAV_CMD_GET_HOME_POSITION, MAV.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            return Result.ACCEPTED
        return Result.UNSUPPORTED

    def _after_ack(self, msg: mavlink.MAVLink_message, result: Result, now: float) -> None:
        """Requested messages follow their ACK, as PX4 sends them."""
        if result != Result.ACCEPTED:
            return
        wanted = {
            MAV.MAV_CMD_REQUEST_MESSAGE: _msg_id(msg.param1) if msg.command == MAV.MAV_CMD_REQUEST_MESSAGE else None,
            MAV.MAV_CMD_GET_HOME_POSITION: MAV.MAVLINK_MSG_ID_HOME_POSITION,
            MAV.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: MAV.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
        }.get(msg.command)
        if wanted is not None:
            self.tx.send(self.telemetry.producers[wanted](now))

    def _set_mode(self, msg: mavlink.MAVLink_message, now: float) -> Result:
        if not (math.isfinite(msg.param1) and math.isfinite(msg.param2) and math.isfinite(msg.param3)):
            return Result.DENIED
        if not int(msg.param1) & MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return Result.UNSUPPORTED  # only PX4 custom modes are modelled
        name = px4.mode_name(px4.encode_custom_mode(int(msg.param2) & 0xFF, int(msg.param3) & 0xFF))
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
        client sees a failsafe within a tick rather than up to a second later.
        """
        state = (self.vehicle.custom_mode, self.vehicle.armed)
        if state != self._reported and MAV.MAVLINK_MSG_ID_HEARTBEAT in self._streams:
            self.tx.send(self.telemetry.heartbeat(now))
            self._reported = state
        for mid, slot in self._streams.items():
            dt, due = slot
            if now >= due:
                self.tx.send(self.telemetry.producers[mid](now))
                if mid == MAV.MAVLINK_MSG_ID_HEARTBEAT:
                    self._reported = (self.vehicle.custom_mode, self.vehicle.armed)
                slot[1] = due + dt if due + dt > now else now + dt  # no catch-up burst after a stall

    def _event(self, text: str) -> None:
        if self.on_event is not None:
            self.on_event(text)


def _msg_id(param: float) -> int | None:
    return int(param) if math.isfinite(param) else None
