"""SIH's ground truth of N PX4 SITL instances, as the truth.csv the scoring reads (`python -m` child of the launcher).

PX4 instance i sends HIL_STATE_QUATERNION (25 Hz of its own time: lat/lon 1e-7 deg, alt mm AMSL,
velocity cm/s NED) and its HEARTBEAT to UDP 19410+i. Every 0.05 s of wall time the latest state
of each drone is written, converted to the scenario origin's shared ENU frame, in the columns and
on the wall clock of swarm-sim's truth log (sim_bridge.sim.truth_log), so scoring, report and
metrics read both alike; rows only once every drone has been heard. Every sample also goes to a
raw log with PX4's clock, from which the launcher computes PX4's real-time factor. SIH leaves
HIL_STATE_QUATERNION.time_usec 0; the HIL_ACTUATOR_CONTROLS on the same link (PX4's loop rate)
carry PX4's time: frames are sorted by message id from their header, and of those only one in
25 is decoded, the rest of the traffic not at all.
"""

from __future__ import annotations

import argparse
import csv
import select
import signal
import socket
import sys
import time
from collections.abc import Iterator
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink2

from companion.frames import GeoOrigin
from companion.link.px4 import mode_name
from sim_bridge.sil.px4_sitl import TRUTH_PORT_BASE
from sim_bridge.sim.truth_log import COLUMNS, FLUSH_S, PERIOD_S

READY = "px4-truth ready"
_HEARTBEAT, _HIL_STATE_QUATERNION, _HIL_ACTUATOR_CONTROLS = 0, 115, 93
_WANTED = {_HEARTBEAT, _HIL_STATE_QUATERNION, _HIL_ACTUATOR_CONTROLS}
_CLOCK_EVERY = 25  # of HIL_ACTUATOR_CONTROLS decoded for PX4's time
_SAFETY_ARMED = 128
_AUTOPILOT_COMPONENT = 1


def frames(datagram: bytes) -> Iterator[tuple[int, bytes]]:
    """(message id, frame) of each MAVLink 1 or 2 frame in a datagram, read from the headers alone."""
    k = 0
    while k < len(datagram):
        magic = datagram[k]
        if magic == 0xFD and k + 10 <= len(datagram):  # v2: len, incompat flags (1: signed, 13 bytes more)
            length, signed = datagram[k + 1], datagram[k + 2] & 1
            msgid = int.from_bytes(datagram[k + 7 : k + 10], "little")
            end = k + 12 + length + 13 * signed
        elif magic == 0xFE and k + 6 <= len(datagram):
            length, msgid = datagram[k + 1], datagram[k + 5]
            end = k + 8 + length
        else:
            k += 1
            continue
        yield msgid, datagram[k:end]
        k = end


class Recorder:
    def __init__(self, n: int, origin: GeoOrigin, truth: Path, raw: Path, port_base: int) -> None:
        self.n, self.origin = n, origin
        self.socks = []
        for i in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", port_base + i))
            s.setblocking(False)
            self.socks.append(s)
        self.parsers = [mavlink2.MAVLink(None) for _ in range(n)]
        for p in self.parsers:
            p.robust_parsing = True
        self.latest: list[tuple | None] = [None] * n  # (x, y, z, vx, vy, vz) ENU
        self.mode = ["unknown"] * n
        self.armed = [0] * n
        self.clock: list[int | None] = [None] * n  # PX4's time, us
        self._actuators = [0] * n
        self._truth_f = truth.open("w", newline="", encoding="utf-8")
        self._raw_f = raw.open("w", newline="", encoding="utf-8")
        self.truth, self.raw = csv.writer(self._truth_f), csv.writer(self._raw_f)
        self.truth.writerow(COLUMNS)
        self.raw.writerow(("t", "id", "time_usec", "x", "y", "z", "vx", "vy", "vz"))
        self.stop = False

    def take(self, i: int, msg, now: float) -> None:
        kind = msg.get_type()
        if kind == "HIL_STATE_QUATERNION":
            p = self.origin.to_enu(msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3)
            state = (p[0], p[1], p[2], msg.vy * 0.01, msg.vx * 0.01, -msg.vz * 0.01)  # NED cm/s -> ENU m/s
            self.latest[i] = state
            if self.clock[i] is not None:
                self.raw.writerow((f"{now:.4f}", i, self.clock[i], *(f"{v:.4f}" for v in state)))
        elif kind == "HIL_ACTUATOR_CONTROLS":
            self.clock[i] = msg.time_usec
        elif kind == "HEARTBEAT" and msg.get_srcComponent() == _AUTOPILOT_COMPONENT:
            self.mode[i] = mode_name(msg.custom_mode)
            self.armed[i] = int(bool(msg.base_mode & _SAFETY_ARMED))

    def receive(self, timeout: float) -> None:
        try:
            ready, _, _ = select.select(self.socks, [], [], timeout)
        except InterruptedError:
            return
        for s in ready:
            i = self.socks.index(s)
            while True:
                try:
                    data = s.recv(65536)
                except BlockingIOError:
                    break
                now = time.time()
                for msgid, frame in frames(data):
                    if msgid == _HIL_ACTUATOR_CONTROLS:
                        self._actuators[i] += 1
                        if self._actuators[i] % _CLOCK_EVERY != 1:
                            continue
                    if msgid in _WANTED:
                        for msg in self.parsers[i].parse_buffer(frame) or []:
                            self.take(i, msg, now)

    def write(self, t: float) -> None:
        if any(s is None for s in self.latest):
            return
        for i, s in enumerate(self.latest):
            assert s is not None
            self.truth.writerow((f"{t:.3f}", i, *(f"{v:.3f}" for v in s), self.mode[i], self.armed[i]))

    def run(self) -> None:
        next_row = flushed = time.time()
        while not self.stop:
            self.receive(max(0.0, next_row - time.time()))
            now = time.time()
            if now >= next_row:
                self.write(now)
                next_row = max(next_row + PERIOD_S, now)
            if now - flushed >= FLUSH_S:
                self._truth_f.flush()
                self._raw_f.flush()
                flushed = now
        self._truth_f.close()
        self._raw_f.close()
        for s in self.socks:
            s.close()


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="px4-truth", description=__doc__)
    ap.add_argument("--drones", type=int, required=True)
    ap.add_argument("--origin", required=True, help="LAT,LON,ALT of the shared ENU frame")
    ap.add_argument("--truth", type=Path, required=True)
    ap.add_argument("--raw", type=Path, required=True)
    ap.add_argument("--port-base", type=int, default=TRUTH_PORT_BASE)
    a = ap.parse_args(argv)
    lat, lon, alt = (float(x) for x in a.origin.split(","))
    rec = Recorder(a.drones, GeoOrigin(lat, lon, alt), a.truth, a.raw, a.port_base)

    def stop(*_: object) -> None:
        rec.stop = True

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    print(READY, flush=True)
    rec.run()
    sys.exit(0)


if __name__ == "__main__":
    main()
