"""One simulated vehicle's MAVLink endpoint on a real UDP socket, driven on an explicit clock.

No simulator loop and no physics: the test sets `vehicle.body` by hand, sends MAVLink 2
frames from a real client socket (system 245, component 191, like a companion), pumps
`receive` / `send_due` itself and reads what the endpoint sent back over UDP.
"""

from __future__ import annotations

import select
import socket

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from companion.frames import GeoOrigin
from sim_bridge.sim.lidar import Lidar
from sim_bridge.sim.mavlink_endpoint import VehicleEndpoint
from sim_bridge.sim.vehicle import Vehicle

MAV = mavlink
GEO = GeoOrigin(46.5, 6.6, 420.0)
HOME = (3.0, -2.0)
CLIENT_SYSID, CLIENT_COMPID = 245, 191


class _Null:
    def write(self, buf: bytes) -> None:
        pass


class Rig:
    """Endpoint for vehicle `index` (system id index + 1) on ports base + 40 + index -> base + index."""

    def __init__(self, base_port: int, index: int = 0, heading: float = 0.0) -> None:
        self.vehicle = Vehicle(HOME, heading=heading)
        self.log: list[str] = []
        self.ep = VehicleEndpoint(index, self.vehicle, Lidar([], 10.0), GEO, base_port, 0.0, on_event=self.log.append)
        self.vehicle.on_event = self.ep.vehicle_event  # as the simulator wires it
        self.client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.client.bind(self.ep.remote)
        self.ep.open()
        self.enc = mavlink.MAVLink(_Null(), srcSystem=CLIENT_SYSID, srcComponent=CLIENT_COMPID)
        self.dec = mavlink.MAVLink(None)
        self.dec.robust_parsing = True
        self.now = 0.0
        self._sent = False

    def close(self) -> None:
        self.ep.close()
        self.client.close()

    def send_raw(self, data: bytes) -> None:
        self.client.sendto(data, self.ep.local)
        self._sent = True

    def send(self, msg: mavlink.MAVLink_message, sysid: int = CLIENT_SYSID) -> None:
        self.enc.srcSystem = sysid
        self.send_raw(msg.pack(self.enc))
        self.enc.srcSystem = CLIENT_SYSID

    def pump(self, dt: float = 0.0, streams: bool = False) -> list[mavlink.MAVLink_message]:
        """Advance the clock by dt, let the endpoint receive (and send its streams), return what came back."""
        self.now += dt
        if self._sent:  # loopback delivers at once; the wait only guards a slow machine
            select.select([self.ep.sock], [], [], 0.2)
            self._sent = False
        self.ep.receive(self.now)
        if streams:
            self.ep.send_due(self.now)
        return self.read()

    def read(self, wait: float = 0.002) -> list[mavlink.MAVLink_message]:
        out: list[mavlink.MAVLink_message] = []
        while select.select([self.client], [], [], wait)[0]:
            data = self.client.recv(65535)
            out.extend(m for m in self.dec.parse_buffer(data) or [] if m.get_type() != "BAD_DATA")
            wait = 0.0
        return out

    def exchange(self, msg: mavlink.MAVLink_message) -> list[mavlink.MAVLink_message]:
        self.send(msg)
        return self.pump()

    def command(self, cmd: int, *params: float, use_int: bool = False) -> tuple[int, list[mavlink.MAVLink_message]]:
        """Send COMMAND_LONG (or COMMAND_INT); returns the ACK's MAV_RESULT and everything that came back."""
        p = list(params) + [0.0] * (7 - len(params))
        if use_int:
            msg = self.enc.command_int_encode(1, 1, 0, cmd, 0, 0, *p[:4], int(p[4]), int(p[5]), p[6])
        else:
            msg = self.enc.command_long_encode(1, 1, cmd, 0, *p)
        back = self.exchange(msg)
        acks = [m for m in back if m.get_type() == "COMMAND_ACK" and m.command == cmd]
        assert len(acks) == 1, back
        assert (acks[0].target_system, acks[0].target_component) == (CLIENT_SYSID, CLIENT_COMPID)
        return acks[0].result, back

    def texts(self, msgs: list[mavlink.MAVLink_message]) -> list[tuple[int, str]]:
        """(severity, text) of the STATUSTEXTs, chunks of one id joined as a client does."""
        out: list[tuple[int, str]] = []
        last_id = 0
        for m in of_kind(msgs, "STATUSTEXT"):
            if m.id != 0 and m.id == last_id:
                out[-1] = (out[-1][0], out[-1][1] + m.text)
            else:
                out.append((m.severity, m.text))
            last_id = m.id
        return out

    def place(self, pos_enu: tuple[float, float, float], heading: float = 0.0, on_ground: bool = False) -> None:
        """Put the vehicle somewhere, as the physics would report it."""
        self.vehicle.body.pos = np.array(pos_enu, dtype=float)
        self.vehicle.body.att = np.array([0.0, 0.0, heading])
        self.vehicle.body.on_ground = on_ground


def of_kind(msgs: list[mavlink.MAVLink_message], kind: str) -> list[mavlink.MAVLink_message]:
    return [m for m in msgs if m.get_type() == kind]
