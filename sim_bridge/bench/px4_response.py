"""`swarm-companion bench px4-response`: swarm-sim's closed-loop response next to PX4 SIH's.

Flies the reference manoeuvre of `../shared/px4-sih/reference` (README there) on a real
`swarm-sim --vehicles 1` process over MAVLink, as the recordings were made on PX4 v1.16.0
SIH: arm, MAV_CMD_NAV_TAKEOFF to 5 m, then offboard velocity-only SET_POSITION_TARGET_LOCAL_NED
(type_mask 0x0DC7) at 20 Hz through the legs of `step_response.LEGS`. swarm-sim's ground truth
(its --truth-log) gives the figures, and the table sets them beside the reference's medians
(`$PX4_SIH_DIR/reference/summary.json`, default `<repo>/../shared/px4-sih`), with the
takeoff time (command to 0.1 m from 5 m) beside PX4's. About 80 s of wall time.
"""

from __future__ import annotations

import argparse
import csv
import os
import selectors
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from pymavlink import mavutil

from companion.errors import UserError
from companion.link import px4
from companion.scenario import SCENARIO_DIR
from sim_bridge.scoring.step_response import LEGS, Check, LegFigures, Sample, compare, leg_figures, load_summary

mav = mavutil.mavlink
TAKEOFF_M = 5.0
SETTLED_M = 0.1  # the takeoff is done when the true height stays this close to TAKEOFF_M
SETPOINT_S = 0.05  # 20 Hz, as the reference
TYPE_MASK = 0x0DC7  # velocity only
PRIME_S = 1.0  # setpoints streamed before asking for offboard
TAKEOFF_TIMEOUT_S = 40.0
READY_TIMEOUT_S = 20.0
PX4_TAKEOFF_S = (9.0, 16.0)  # PX4 SIH, command to settled at 5 m (../shared/px4-sih/README.md)


def reference_dir() -> Path:
    """`$PX4_SIH_DIR/reference`, default the shared PX4 SIH directory beside the repository."""
    root = os.environ.get("PX4_SIH_DIR") or str(Path(__file__).resolve().parents[2].parent / "shared" / "px4-sih")
    return Path(root) / "reference"


def px4_median() -> dict:
    """The reference's per-leg medians; a UserError naming the path when it is missing."""
    path = reference_dir() / "summary.json"
    if not path.is_file():
        raise UserError(f"PX4 SIH reference {path} not found: set PX4_SIH_DIR to the unpacked shared/px4-sih directory")
    median: dict = load_summary(path)["median"]
    return median


@dataclass(frozen=True)
class Flight:
    """swarm-sim's ground truth through the legs (NED, wall clock), when each leg began, and the takeoff time."""

    samples: list[Sample]
    leg_start: dict[str, float]
    takeoff_s: float

    def figures(self) -> dict[str, LegFigures]:
        return leg_figures(self.samples, self.leg_start)


class _Link:
    """A companion-like MAVLink client of vehicle 1: reads what it sends, streams one setpoint at 20 Hz."""

    def __init__(self, port: int) -> None:
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=245, source_component=191)
        self.latest: dict[str, object] = {}
        self.cmd_ned = (0.0, 0.0, 0.0)
        self.streaming = False
        self._next = 0.0

    def command_velocity(self, cmd_ned: tuple[float, float, float]) -> None:
        """Stream this velocity from now on, its first setpoint at once."""
        self.cmd_ned, self.streaming, self._next = cmd_ned, True, 0.0

    def pump(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while (now := time.monotonic()) < end:
            if self.streaming and now >= self._next:
                vn, ve, vd = self.cmd_ned
                self.conn.mav.set_position_target_local_ned_send(
                    0, 1, 1, mav.MAV_FRAME_LOCAL_NED, TYPE_MASK, 0, 0, 0, vn, ve, vd, 0, 0, 0, 0, 0
                )
                self._next = max(self._next + SETPOINT_S, now)
            m = self.conn.recv_match(blocking=True, timeout=min(0.01, end - now))
            while m is not None:
                self.latest[m.get_type()] = m
                m = self.conn.recv_match(blocking=False)

    def wait(self, what: str, ok: object, timeout: float) -> None:
        end = time.monotonic() + timeout
        while not ok():  # type: ignore[operator]
            if time.monotonic() > end:
                raise RuntimeError(f"swarm-sim: timed out after {timeout:.0f} s waiting for {what}")
            self.pump(0.02)

    def command(self, cmd: int, *params: float) -> None:
        self.latest.pop("COMMAND_ACK", None)
        p = [*params, *[0.0] * (7 - len(params))]
        self.conn.mav.command_long_send(1, 1, cmd, 0, *p)
        self.wait(f"COMMAND_ACK of {cmd}", lambda: "COMMAND_ACK" in self.latest, 3.0)
        ack = self.latest["COMMAND_ACK"]
        if ack.result != mav.MAV_RESULT_ACCEPTED:  # type: ignore[attr-defined]
            raise RuntimeError(f"swarm-sim refused command {cmd}: result {ack.result}")  # type: ignore[attr-defined]

    def mode(self) -> str:
        hb = self.latest.get("HEARTBEAT")
        return px4.mode_name(hb.custom_mode) if hb is not None else "none"  # type: ignore[attr-defined]


def _start(workdir: Path, base_port: int) -> subprocess.Popen:
    scenario = SCENARIO_DIR / "open-field.toml"
    args = [sys.executable, "-m", "sim_bridge.sim.main", "--vehicles", "1", "--scenario", str(scenario),
            "--base-port", str(base_port), "--truth-log", str(workdir / "truth.csv")]  # fmt: skip
    with (workdir / "sim-stderr.log").open("w") as err:
        proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=err, text=True)
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)  # type: ignore[arg-type]
    ready = sel.select(READY_TIMEOUT_S)
    sel.close()
    line = proc.stdout.readline() if ready else ""  # type: ignore[union-attr]
    if not line.startswith("swarm-sim ready"):
        _stop(proc)
        raise RuntimeError(f"swarm-sim did not start: {line!r}; {(workdir / 'sim-stderr.log').read_text()}")
    return proc


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=10.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _truth(path: Path) -> list[tuple[float, tuple[float, float, float], tuple[float, float, float]]]:
    """Vehicle 0's rows of a truth log: (t, position NED, velocity NED)."""
    with path.open(newline="", encoding="utf-8") as f:
        rows = [r for r in csv.DictReader(f) if r["id"] == "0"]
    return [
        (
            float(r["t"]),
            (float(r["y"]), float(r["x"]), -float(r["z"])),
            (float(r["vy"]), float(r["vx"]), -float(r["vz"])),
        )
        for r in rows
    ]


def _settled_at(rows: list, t_cmd: float, t_end: float) -> float:
    """When the true height came within SETTLED_M of TAKEOFF_M and stayed there until t_end, s after t_cmd."""
    settled = t_end
    for t, pos, _ in reversed([r for r in rows if t_cmd <= r[0] <= t_end]):
        if abs(-pos[2] - TAKEOFF_M) > SETTLED_M:
            break
        settled = t
    return settled - t_cmd


def fly(workdir: Path, base_port: int = px4.OFFBOARD_PORT_BASE) -> Flight:
    """Fly the reference manoeuvre on a fresh swarm-sim process; its truth log goes to workdir."""
    proc = _start(workdir, base_port)
    link = _Link(base_port)
    leg_start: dict[str, float] = {}
    try:
        link.wait("a position", lambda: "GLOBAL_POSITION_INT" in link.latest, READY_TIMEOUT_S)
        home_amsl = link.latest["GLOBAL_POSITION_INT"].alt / 1000.0  # type: ignore[attr-defined]
        link.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
        t_cmd = time.time()
        link.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, float("nan"), float("nan"), float("nan"), home_amsl + TAKEOFF_M)

        def settled() -> bool:
            lp = link.latest.get("LOCAL_POSITION_NED")
            return (
                link.mode() != "takeoff" and lp is not None and abs(-lp.z - TAKEOFF_M) < SETTLED_M and abs(lp.vz) < 0.1  # type: ignore[attr-defined]
            )

        link.wait("the takeoff to 5 m", settled, TAKEOFF_TIMEOUT_S)
        link.command_velocity((0.0, 0.0, 0.0))
        link.pump(PRIME_S)
        link.command(mav.MAV_CMD_DO_SET_MODE, *px4.set_mode_params("offboard"))
        t_takeoff_end = time.time()
        for leg in LEGS:
            link.command_velocity(leg.cmd_ned)
            leg_start[leg.name] = time.time()
            link.pump(leg.duration_s)
        t_end = time.time()
    finally:
        link.conn.close()
        _stop(proc)
    rows = _truth(workdir / "truth.csv")
    names = [leg.name for leg in LEGS]
    starts = [leg_start[n] for n in names] + [t_end]
    samples = [
        Sample(t, names[k], LEGS[k].cmd_ned, vel, pos)
        for k in range(len(LEGS))
        for t, pos, vel in rows
        if starts[k] <= t < starts[k + 1]
    ]
    return Flight(samples, leg_start, _settled_at(rows, t_cmd, t_takeoff_end))


def table(checks: list[Check]) -> str:
    return "\n".join(("PASS " if c.ok else "FAIL ") + c.line() for c in checks)


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="swarm-companion bench px4-response", description=__doc__.split("\n")[0])
    ap.add_argument("--base-port", type=int, default=px4.OFFBOARD_PORT_BASE, help="swarm-sim's --base-port")
    args = ap.parse_args(argv)
    median = px4_median()
    with tempfile.TemporaryDirectory() as tmp:
        flight = fly(Path(tmp), args.base_port)
    checks = compare(flight.figures(), median)
    print(table(checks))
    lo, hi = PX4_TAKEOFF_S
    print(
        f"takeoff to {TAKEOFF_M:.0f} m (command to within {SETTLED_M} m): ours {flight.takeoff_s:.1f} s, PX4 SIH {lo:.0f}-{hi:.0f} s"
    )
    failed = sum(not c.ok for c in checks)
    print(f"{len(checks) - failed} of {len(checks)} figures within tolerance")
    return 0 if failed == 0 else 1
