"""Test helpers for the simulator: start `swarm-sim` as a real process, talk to it as a MAVLink client."""

from __future__ import annotations

import os
import selectors
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from companion.link import px4  # noqa: E402
from companion.link.dialect import Dialect  # noqa: E402

mav = mavutil.mavlink
READY_TIMEOUT_S = 20.0


def start_sim(tmp_path: Path, scenario: Path, vehicles: int, base_port: int, *extra: str) -> subprocess.Popen:
    """Start the simulator and wait for its ready line; stderr goes to tmp_path/sim-stderr.log."""
    args = [sys.executable, "-m", "sim_bridge.sim.main", "--vehicles", str(vehicles), "--scenario", str(scenario),
            "--base-port", str(base_port), *extra]  # fmt: skip
    err = (tmp_path / "sim-stderr.log").open("w")
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=err, text=True)
    err.close()
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)  # type: ignore[arg-type]
    ready = sel.select(READY_TIMEOUT_S)
    sel.close()
    line = proc.stdout.readline() if ready else ""  # type: ignore[union-attr]
    if not line.startswith("swarm-sim ready"):
        stop_sim(proc)
        raise AssertionError(f"simulator not ready: {line!r}; stderr: {(tmp_path / 'sim-stderr.log').read_text()}")
    proc.ready_line = line.strip()  # type: ignore[attr-defined]
    return proc


def stop_sim(proc: subprocess.Popen) -> int:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


class Client:
    """A GCS/companion-like MAVLink 2 client for one vehicle, streaming offboard setpoints on request.

    `dialect` decodes and sets modes and gives the setpoints' type_mask (PX4's by default)."""

    def __init__(self, port: int, target_system: int = 1, dialect: Dialect = px4.DIALECT) -> None:
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=245, source_component=191)
        self.target = target_system
        self.dialect = dialect
        self.latest: dict[str, object] = {}
        self.acks: list[object] = []
        self.setpoint: tuple[float, float, float, float] | None = None  # vn, ve, vd, yaw
        self._next_sp = 0.0

    def close(self) -> None:
        self.conn.close()

    def _store(self, m: object) -> None:
        kind = m.get_type()  # type: ignore[attr-defined]
        if kind == "BAD_DATA" or m.get_srcSystem() != self.target:  # type: ignore[attr-defined]
            return
        if kind == "COMMAND_ACK":
            self.acks.append(m)
        self.latest[kind] = m

    def pump(self, duration: float) -> None:
        """Read for `duration` seconds, sending the current setpoint at 20 Hz meanwhile."""
        end = time.monotonic() + duration
        while True:
            now = time.monotonic()
            if self.setpoint is not None and now >= self._next_sp:
                vn, ve, vd, yaw = self.setpoint
                mask = self.dialect.velocity_type_mask
                self.conn.mav.set_position_target_local_ned_send(
                    0, self.target, 1, mav.MAV_FRAME_LOCAL_NED, mask, 0, 0, 0, vn, ve, vd, 0, 0, 0, yaw, 0
                )
                self._next_sp = now + 0.05
            left = end - now
            if left <= 0:
                return
            m = self.conn.recv_match(blocking=True, timeout=min(0.01, left))
            while m is not None:
                self._store(m)
                m = self.conn.recv_match(blocking=False)

    def wait_for(self, what: str, pred: Callable[[], bool], timeout: float) -> float:
        """Pump until pred() holds; returns the seconds it took."""
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            try:
                if pred():
                    return time.monotonic() - t0
            except KeyError:
                pass
            self.pump(0.02)
        raise AssertionError(
            f"timed out after {timeout} s waiting for {what}; mode {self.mode()}, latest {sorted(self.latest)}"
        )

    def msg(self, kind: str):  # noqa: ANN201 - a pymavlink message
        return self.latest[kind]

    def mode(self) -> str:
        hb = self.latest.get("HEARTBEAT")
        return self.dialect.decode_mode(hb.custom_mode)[1] if hb is not None else "none"  # type: ignore[attr-defined]

    def armed(self) -> bool:
        return bool(self.msg("HEARTBEAT").base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)

    def command(self, cmd: int, *params: float, timeout: float = 3.0) -> int:
        """COMMAND_LONG to the vehicle; returns the MAV_RESULT of its COMMAND_ACK."""
        p = list(params) + [0.0] * (7 - len(params))
        seen = len(self.acks)
        self.conn.mav.command_long_send(self.target, 1, cmd, 0, *p)
        self.wait_for(f"COMMAND_ACK for {cmd}", lambda: any(a.command == cmd for a in self.acks[seen:]), timeout)
        ack = next(a for a in self.acks[seen:] if a.command == cmd)
        assert ack.target_system == 245 and ack.target_component == 191  # answered to the sender
        return ack.result

    def set_mode(self, name: str) -> int:
        return self.command(mav.MAV_CMD_DO_SET_MODE, *self.dialect.mode_params(name))


def wait_first_heartbeat(client: Client, timeout: float = 5.0) -> None:
    client.wait_for("a HEARTBEAT", lambda: "HEARTBEAT" in client.latest, timeout)
