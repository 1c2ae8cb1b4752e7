"""Carrying out `--fault`s during a SIL flight: the launcher's half (sim_bridge.sil.faults says who does what).

`GroundStation` is the launcher's MAVLink ground station on the simulator's GCS port, the way PX4
SITL's faults are driven (`param set SYS_FAILURE_EN 1`, then `failure gps off`): it sends
MAV_CMD_INJECT_FAILURE and PARAM_SET to one vehicle and waits for the answer. `FaultInjector` starts
and ends each fault on time, kills and restarts companions, and, acting as the operator, sends a
`start` to a drone that a fault left waiting in the air once that fault is over, so it rejoins.
"""

from __future__ import annotations

import socket
import time
from collections.abc import Callable

from pymavlink.dialects.v20 import common as mavlink

from companion.operator.client import SwarmControl
from sim_bridge.sil.faults import COMPANION_KINDS, TURBULENCE, Fault
from sim_bridge.sim.param_protocol import from_wire, to_wire
from sim_bridge.sim.params import Params

MAV = mavlink
HOST = "127.0.0.1"
ANSWER_S = 1.0  # wait this long for a COMMAND_ACK / PARAM_VALUE before sending again
TRIES = 3
# phases a fault can leave an airborne drone in, waiting for the operator: a restarted or re-linked
# companion (wait_start) or one held by its own failsafe (every neighbour lost in a partition)
REJOINABLE = frozenset({"wait_start", "failsafe"})
REJOIN_GIVE_UP_S = 30.0


class GroundStation:
    """MAVLink to each simulated vehicle from the GCS port (system 255, component 190, as QGroundControl)."""

    def __init__(self, gcs_port: int, vehicle_ports: list[int]) -> None:
        self.vehicle_ports = vehicle_ports
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((HOST, gcs_port))
        self.sock.setblocking(False)
        self.tx = mavlink.MAVLink(None, srcSystem=255, srcComponent=MAV.MAV_COMP_ID_MISSIONPLANNER)
        self.types = {name: meta["type"] for name, _attr, meta in Params().spec()}

    def close(self) -> None:
        self.sock.close()

    def _drain(self) -> None:
        """Throw away the telemetry that piled up (every vehicle streams to the GCS port)."""
        while True:
            try:
                self.sock.recv(65535)
            except (BlockingIOError, InterruptedError):
                return

    def _exchange(self, vehicle: int, msg: mavlink.MAVLink_message, answered: Callable[[object], bool]) -> bool:
        """Send `msg` to vehicle `vehicle` until an answer satisfies `answered`; False after TRIES."""
        sysid = vehicle + 1
        for _ in range(TRIES):
            self._drain()
            self.sock.sendto(msg.pack(self.tx), (HOST, self.vehicle_ports[vehicle]))
            end = time.monotonic() + ANSWER_S
            while time.monotonic() < end:
                try:
                    data = self.sock.recv(65535)
                except (BlockingIOError, InterruptedError):
                    time.sleep(0.005)
                    continue
                parser = mavlink.MAVLink(None)
                parser.robust_parsing = True
                for m in parser.parse_buffer(data) or []:
                    if m.get_srcSystem() == sysid and answered(m):
                        return True
        return False

    def command(self, vehicle: int, command: int, *params: float) -> int | None:
        """COMMAND_LONG; the MAV_RESULT of its COMMAND_ACK, None without one."""
        p = (list(params) + [0.0] * 7)[:7]
        msg = self.tx.command_long_encode(vehicle + 1, 1, command, 0, *p)
        result: list[int] = []

        def acked(m) -> bool:
            if m.get_type() == "COMMAND_ACK" and m.command == command:
                result.append(m.result)
                return True
            return False

        return result[0] if self._exchange(vehicle, msg, acked) else None

    def set_param(self, vehicle: int, name: str, value: float) -> bool:
        """PARAM_SET; True once the vehicle's PARAM_VALUE says `value` is in force."""
        kind = self.types[name]
        msg = self.tx.param_set_encode(vehicle + 1, 1, name.encode(), to_wire(value, kind), kind)

        def set_to(m) -> bool:
            return (
                m.get_type() == "PARAM_VALUE"
                and m.param_id == name
                and abs(from_wire(m.param_value, kind) - value) < 1e-3
            )

        return self._exchange(vehicle, msg, set_to)


class FaultInjector:
    """Starts and ends each fault at its time after the swarm's start; keeps a log of what it did."""

    def __init__(
        self,
        faults: tuple[Fault, ...],
        drones: int,
        gcs: GroundStation | None,
        kill: Callable[[int], None],
        restart: Callable[[int], None],
    ) -> None:
        self.faults = faults
        self.drones = drones
        self.gcs = gcs
        self._kill, self._restart = kill, restart
        self.started_at: float | None = None  # wall clock of the swarm's start
        self._begun: set[int] = set()
        self._ended: set[int] = set()
        self._rejoin: dict[int, tuple[int, float]] = {}  # drone -> (the fault's index, since when it may rejoin)
        self.events: list[dict] = []

    def start(self, wall: float) -> None:
        self.started_at = wall

    def _event(self, fault: Fault | None, what: str, drone: int | None = None, **info) -> None:
        t = time.time()
        since = round(t - self.started_at, 2) if self.started_at is not None else None
        self.events.append({"t": t, "since_start_s": since, "fault": fault.spec if fault else None,
                            "what": what, "drone": drone, **info})  # fmt: skip

    def poll(self, ctl: SwarmControl, statuses: dict | None) -> None:
        """Begin and end what is due; re-start (as the operator) the drones a finished fault left waiting."""
        if self.started_at is None:
            return
        t = time.time() - self.started_at
        for k, f in enumerate(self.faults):
            if k not in self._begun and t >= f.at_s:
                self._begun.add(k)
                self._apply(f, on=True)
            if k in self._begun and k not in self._ended and t >= f.end_s:
                self._ended.add(k)
                self._apply(f, on=False)
                if f.kind in ("kill", "mavlink", "partition"):
                    self._rejoin.update({d: (k, time.monotonic()) for d in f.targets(self.drones)})
        if statuses is not None:
            self._rejoin_waiting(ctl, statuses)

    def _apply(self, f: Fault, on: bool) -> None:
        what = "begin" if on else "end"
        if f.kind == "kill":
            (self._kill if on else self._restart)(f.one_drone())
            self._event(f, "companion killed (SIGKILL)" if on else "companion restarted", f.drone)
        elif f.kind in COMPANION_KINDS:
            self._event(f, f"{what} (in the companion)", f.drone)
        elif self.gcs is None:  # the launcher opens one whenever there are simulator faults
            raise RuntimeError(f"{f.spec}: a simulator fault without a ground station")
        elif f.kind == "gust":
            turb = TURBULENCE.index(str(f.params.get("turbulence", "none")))
            values = {"SIM_GUST_SPD": f.params["speed"], "SIM_GUST_DIR": f.params.get("from_deg", 0.0),
                      "SIM_GUST_TURB": turb} if on else {"SIM_GUST_SPD": 0.0, "SIM_GUST_TURB": 0}  # fmt: skip
            for d in f.targets(self.drones):
                ok = all(self.gcs.set_param(d, name, float(v)) for name, v in values.items())
                self._event(f, what, d, accepted=ok)
        else:
            unit, instance = {
                "gps": (MAV.FAILURE_UNIT_SENSOR_GPS, 0),
                "motor": (MAV.FAILURE_UNIT_SYSTEM_MOTOR, int(f.params.get("motor", 1))),
                "mavlink": (MAV.FAILURE_UNIT_SYSTEM_MAVLINK_SIGNAL, 0),
            }[f.kind]
            kind = MAV.FAILURE_TYPE_OFF if on else MAV.FAILURE_TYPE_OK
            result = self.gcs.command(f.one_drone(), MAV.MAV_CMD_INJECT_FAILURE, unit, kind, instance)
            self._event(f, f"{what}: MAV_CMD_INJECT_FAILURE", f.drone, result=result)

    def _rejoin_waiting(self, ctl: SwarmControl, statuses: dict) -> None:
        for d, (k, since) in list(self._rejoin.items()):
            s = statuses.get(d)
            if s is not None and s.phase in REJOINABLE and s.armed and s.position and s.position[2] > 1.0:
                acks = ctl.send(ctl.command("start", [d]), {d}, timeout=2.0)
                ack = acks.get(d)
                self._event(self.faults[k], "operator start", d, accepted=bool(ack and ack.accepted),
                            why=ack.why if ack else "no answer")  # fmt: skip
                if ack is not None and ack.accepted:
                    del self._rejoin[d]
            elif s is not None and s.phase == "mission":
                del self._rejoin[d]  # back by itself (e.g. a partition that fired no failsafe)
            elif time.monotonic() - since > REJOIN_GIVE_UP_S:
                self._event(self.faults[k], "gave up waiting to rejoin", d, phase=s.phase if s else None)
                del self._rejoin[d]
