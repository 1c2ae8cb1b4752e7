"""`swarm-companion bench fuzz`: bad input, tried systematically; a measurement, not a test.

Four targets, N seeded cases each (`--cases`, `--seed`: the same seed gives the same cases):
- bus: random bytes and mutated valid state payloads through the bus decoder
  (`decode_neighbour`, what the receive path runs); each must decode to finite numbers or
  raise a WireError.
- mavlink: random bytes, valid frames with absurd fields (NaN/inf yaw, latitude past a pole,
  the largest velocities, OBSTACLE_DISTANCE with odd increments, offsets and ranges), and
  mutated frames, as UDP datagrams to the pymavlink connection the link opens, then into
  `Telemetry.apply` (once per dialect: their modes differ); the `VehicleState` the flight core
  would see (position, velocity, yaw, obstacle scan, mode, battery) must stay finite and in
  range. The same datagrams also go to a running `MavlinkLink`, which must still take a valid
  position afterwards.
- scenario / config: the bundled scenarios and the shipped field configs with 1 to 3
  mutations each (deleted keys, wrong types, out-of-range and non-finite numbers, unknown and
  misspelt keys, lists cut, grown or reordered, the text itself damaged), loaded from a file;
  each must load into finite values the daemon can use, or fail with a UserError of one line
  naming the file and the key.

One row per target: cases, accepted, rejected, crashes (any other exception, or a property
broken), distinct error lines (digits folded), seconds. Exit 1 if anything crashed.
"""

from __future__ import annotations

import argparse
import math
import random
import re
import select
import shutil
import socket
import tempfile
import time
import tomllib
import traceback
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

from companion.bus.wire import MAX_TRAJECTORY_LEN, StateMessage, WireError, decode_neighbour, encode_state
from companion.daemon.config import load_config, resolved_toml
from companion.errors import UserError, run_cli
from companion.flight.state import FlightMode, VehicleState
from companion.frames import GeoOrigin
from companion.link.factory import DIALECTS, dialect_named
from companion.link.mavlink_link import MavlinkLink, mav, mavutil
from companion.link.telemetry import Telemetry
from companion.scenario import SCENARIO_DIR, load_scenario
from sim_bridge.bench.mutate import (
    ODD_FLOATS,
    TEXT_MUTATIONS,
    mutate_text,
    mutate_tree,
    random_bytes,
    random_mutated,
    random_tree_mutation,
)

ROOT = Path(__file__).resolve().parents[2]
FIELD_DIR = ROOT / "configs" / "field"
TARGETS = ("bus", "mavlink", "scenario", "config")
DEFAULT_PORT = 41800  # the mavlink target's two UDP ports: this one and the next
ORIGIN = GeoOrigin(47.397742, 8.545594, 488.0)
MAX_RANGE_M = 655.35  # OBSTACLE_DISTANCE: uint16 centimetres
SECTORS = 72  # OBSTACLE_DISTANCE: distances per scan


class Crash(Exception):
    """A case broke a property (not merely rejected): what the fuzz is looking for."""


# --- bus -------------------------------------------------------------------------------------


def random_state_payload(rng: random.Random) -> bytes:
    k = rng.choice([0, 1, 15, MAX_TRAJECTORY_LEN])
    return encode_state(
        StateMessage(
            drone_id=rng.randrange(0x10000),
            seq=rng.randrange(2**32),
            t=rng.uniform(0.0, 2e9),
            position=np.array([rng.uniform(-1e3, 1e3) for _ in range(3)]),
            velocity=np.array([rng.uniform(-20, 20) for _ in range(3)]),
            mode=rng.choice(["formation", "tailgating"]),
            kappa=rng.random(),
            health=rng.randrange(0x10000),
            trajectory=np.array([[rng.uniform(-1e3, 1e3) for _ in range(3)] for _ in range(k)]).reshape(k, 3),
            trajectory_dt=0.3 if k else 0.0,
        )
    )


def check_bus_payload(data: bytes) -> str | None:
    """None if `data` decodes to a usable neighbour state; the WireError's line if it is rejected."""
    try:
        nb, _seq = decode_neighbour(data)
    except WireError as exc:
        return f"{exc.reason}: {exc}"
    numbers = np.concatenate([nb.position, nb.velocity, [nb.t, nb.kappa, nb.trajectory_dt], nb.trajectory.ravel()])
    if not np.all(np.isfinite(numbers)):
        raise Crash("a non-finite number was decoded")
    if nb.trajectory.ndim != 2 or nb.trajectory.shape[1] != 3 or len(nb.trajectory) > MAX_TRAJECTORY_LEN:
        raise Crash(f"trajectory of shape {nb.trajectory.shape} decoded")
    if nb.mode not in ("formation", "tailgating"):
        raise Crash(f"mode {nb.mode!r} decoded")
    return None


def bus_cases(rng: random.Random, n: int) -> Iterator[bytes]:
    pool = [random_state_payload(rng) for _ in range(32)]
    for _ in range(n):
        if rng.random() < 0.3:
            yield random_bytes(rng, 1100, (b"SW", b"SW\x01"))
        else:
            yield random_mutated(rng, rng.choice(pool), pool)


# --- MAVLink ---------------------------------------------------------------------------------


def _odd_float(rng: random.Random) -> float:
    return rng.choice(ODD_FLOATS) if rng.random() < 0.6 else rng.uniform(-1e4, 1e4)


def _odd_int(rng: random.Random, bits: int, signed: bool) -> int:
    lo, hi = (-(2 ** (bits - 1)), 2 ** (bits - 1) - 1) if signed else (0, 2**bits - 1)
    return rng.choice([lo, hi, 0, -1 if signed else 1, rng.randint(lo, hi)])


def absurd_message(rng: random.Random, enc: Any) -> Any:
    """A well-formed message an autopilot could send, with fields anywhere in their type's range."""
    f, i = (lambda: _odd_float(rng)), (lambda bits, signed=False: _odd_int(rng, bits, signed))
    kind = rng.randrange(8)
    if kind == 0:
        return enc.heartbeat_encode(rng.choice([2, 6, 18]), rng.choice([12, 3, 0]), i(8), i(32), i(8))
    if kind == 1:
        lat = rng.choice([i(32, True), rng.randint(-900_000_000, 900_000_000)])
        lon = rng.choice([i(32, True), rng.randint(-1_800_000_000, 1_800_000_000)])
        return enc.global_position_int_encode(
            i(32), lat, lon, i(32, True), i(32, True), *(i(16, True) for _ in "xyz"), i(16)
        )
    if kind == 2:
        return enc.attitude_encode(i(32), *(f() for _ in range(6)))
    if kind == 3:
        return enc.local_position_ned_encode(i(32), *(f() for _ in range(6)))
    if kind == 4:
        return enc.extended_sys_state_encode(i(8), i(8))
    if kind == 5:
        return enc.sys_status_encode(
            *(i(32) for _ in range(3)), i(16), i(16), i(16, True), i(8, True), *(i(16) for _ in range(6))
        )
    if kind == 6:
        return enc.battery_status_encode(
            i(8), i(8), i(8), i(16, True), [i(16) for _ in range(10)], i(16, True), i(32, True), i(32, True), i(8, True)
        )
    distances = [rng.choice([0, 1, 300, 65534, 65535, rng.randrange(65536)]) for _ in range(72)]
    return enc.obstacle_distance_encode(
        i(64), i(8), distances, i(8), i(16), i(16), rng.choice([f(), 5.0, 0.0, -5.0]), f(), rng.choice([0, 1, 12, i(8)])
    )  # fmt: skip


def controller_view(state: VehicleState) -> None:
    """What the flight core reads from the link must be usable: raise Crash if it is not."""
    position = np.zeros(3) if state.position is None else state.position
    if position.shape != (3,) or not (np.all(np.isfinite(position)) and np.all(np.isfinite(state.velocity))):
        raise Crash(f"position {state.position} or velocity {state.velocity}")
    if not -math.pi <= state.yaw <= math.pi:
        raise Crash(f"yaw {state.yaw}")
    if state.battery_pct is not None and not 0.0 <= state.battery_pct <= 100.0:
        raise Crash(f"battery {state.battery_pct} %")
    if state.home_up is not None and not math.isfinite(state.home_up):
        raise Crash(f"home {state.home_up} m up")
    if not (isinstance(state.mode, FlightMode) and isinstance(state.mode_name, str)):
        raise Crash(f"mode {state.mode!r} named {state.mode_name!r}")
    if (scan := state.obstacle) is not None:
        if scan.bearings.shape != scan.ranges.shape or scan.ranges.ndim != 1 or len(scan.ranges) > SECTORS:
            raise Crash(f"a scan of {scan.bearings.shape} bearings and {scan.ranges.shape} ranges")
        if not (np.all(np.isfinite(scan.bearings)) and np.all((scan.ranges >= 0.0) & (scan.ranges <= MAX_RANGE_M))):
            raise Crash("a non-finite bearing, or a range beyond the sensor's")
        if not np.all(np.isfinite(scan.points(position))):
            raise Crash("non-finite obstacle points")


class MavlinkReceiver:
    """The companion's receive path on a real UDP socket: the pymavlink connection as the link opens it
    (MAVLink 2, robust parsing), then `Telemetry.apply` for what the link hands on, for each dialect."""

    def __init__(self, port: int):
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=1, source_component=191)
        self.conn.mav.robust_parsing = True
        self.address = ("127.0.0.1", port)
        self.tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.telemetry = {name: Telemetry(ORIGIN, dialect) for name, dialect in DIALECTS.items()}

    def push(self, datagram: bytes) -> str | None:
        """Send one datagram and take in all it holds; None if it was all accepted, else what became of it."""
        self.tx.sendto(datagram, self.address)
        select.select([self.conn.port], [], [], 1.0)
        outcome: set[str] = set()
        px4 = self.telemetry["px4"]
        for _ in range(1000):  # more messages than a datagram holds: the reader would spin on these bytes
            rejected = px4.rejected
            try:
                msg = self.conn.recv_match(blocking=False)
            except Exception as exc:  # noqa: BLE001 - the link counts these as malformed and reads on
                outcome.add(f"pymavlink raised {exc.__class__.__name__} (counted malformed)")
                continue
            if msg is None:
                break
            kind = msg.get_type()
            if kind == "BAD_DATA":
                outcome.add("BAD_DATA (counted malformed)")
                continue
            for telemetry in self.telemetry.values():
                if kind != "COMMAND_ACK":
                    telemetry.apply(msg, time.monotonic())
                controller_view(telemetry.state)
            if px4.rejected > rejected:
                outcome.add(f"{kind} rejected")
        else:
            raise Crash("the parser does not get past this datagram")
        return "; ".join(sorted(outcome)) or None

    def close(self) -> None:
        self.tx.close()
        self.conn.close()


def mavlink_cases(rng: random.Random, n: int) -> Iterator[bytes]:
    enc = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    enc.robust_parsing = True
    for _ in range(n):
        frames = [absurd_message(rng, enc).pack(enc) for _ in range(rng.choice([1, 1, 1, 2, 3]))]
        roll = rng.random()
        if roll < 0.25:
            yield random_bytes(rng, 300, (b"\xfd", b"\xfe"))
        elif roll < 0.6:
            yield b"".join(frames)
        else:
            yield random_mutated(rng, frames[0], frames)


def link_still_reads(link: MavlinkLink, port: int, sender: socket.socket) -> bool:
    """Whether the running `link` at `port` still takes a valid heartbeat and position (its reader is alive)."""
    enc = mav.MAVLink(None, srcSystem=link.target_system or 1, srcComponent=1)
    lat_e7 = 473977420 + 1234  # a position no fuzz case sends
    expected = link.origin.to_enu(lat_e7 * 1e-7, 8.545594, 490.0)
    deadline = time.monotonic() + 3.0
    while time.monotonic() < deadline:
        for msg in (
            enc.heartbeat_encode(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, 0, 0, 0),
            enc.global_position_int_encode(0, lat_e7, 85455940, 490000, 2000, 0, 0, 0, 0),
        ):
            sender.sendto(msg.pack(enc), ("127.0.0.1", port))
        time.sleep(0.05)
        position = link.state().position
        if position is not None and np.allclose(position, expected, atol=1e-3):
            return True
    return False


# --- scenario and config files -----------------------------------------------------------------

_KEYED = re.compile(r"^(?P<file>[^\s:]+): (?P<key>[A-Za-z_][\w-]*(?:\.[\w-]+)*): \S")


def check_one_line(message: str) -> None:
    """A UserError must be one line, `FILE: key.path: what is wrong` (or the file's own read/TOML error)."""
    if "\n" in message:
        raise Crash(f"error of {message.count(chr(10)) + 1} lines: {message!r}")
    if not (_KEYED.match(message) or re.match(r"^[^\s:]+: (not valid TOML|file not found|cannot read)", message)):
        raise Crash(f"error names no key: {message!r}")


def _finite_tree(data: Any, where: str) -> None:
    if isinstance(data, dict):
        for k, v in data.items():
            _finite_tree(v, f"{where}.{k}")
    elif isinstance(data, list | tuple):
        for k, v in enumerate(data):
            _finite_tree(v, f"{where}.{k}")
    elif isinstance(data, float) and not math.isfinite(data):
        raise Crash(f"{where} = {data} loaded")


def _finite_array(a: np.ndarray, rows: int, what: str) -> None:
    if a.shape != (rows, 2) or not np.all(np.isfinite(a)):
        raise Crash(f"{what} of shape {a.shape}, finite: {bool(np.all(np.isfinite(a)))}")


def check_scenario_file(path: Path) -> str | None:
    """None if the scenario loads into what the simulator and harness use; its one-line error if not."""
    try:
        sc = load_scenario(path)
    except UserError as exc:
        check_one_line(str(exc))
        return str(exc)
    _finite_tree(sc.model_dump(), "scenario")
    n = sc.swarm.drones
    _finite_array(sc.start_positions(), n, "start positions")
    _finite_array(sc.offsets(), n, "formation offsets")
    for poly in sc.polygons():
        _finite_array(poly, len(poly), "obstacle polygon")
    return None


def check_config_file(path: Path) -> str | None:
    """None if the config loads into what the daemon uses (and check-config prints a config meaning the
    same); its one-line error if not."""
    try:
        cfg = load_config(path)
    except UserError as exc:
        check_one_line(str(exc))
        return str(exc)
    _finite_tree(cfg.model_dump(mode="json"), "config")
    from companion.daemon.runner import setup_of  # the daemon (its bus, its controllers): for this target only

    setup = setup_of(cfg)
    _finite_array(np.asarray(setup.offsets), cfg.swarm.size, "formation offsets")
    again = path.with_name("resolved.toml")
    again.write_text(resolved_toml(cfg))
    if load_config(again).model_dump() != cfg.model_dump():
        raise Crash("check-config's resolved config loads as another config")
    return None


def file_cases(rng: random.Random, n: int, bases: list[Path], out: Path) -> Iterator[Path]:
    """n damaged copies of the `bases` (TOML), each written to `out` (one file, rewritten per case)."""
    texts = {p: p.read_text() for p in bases}
    trees = {p: tomllib.loads(t) for p, t in texts.items()}
    for _ in range(n):
        base = rng.choice(bases)
        if rng.random() < 0.15:
            text = mutate_text(texts[base], rng.choice(TEXT_MUTATIONS), rng.random(), rng.randrange(256))
        else:
            tree = trees[base]
            for _ in range(rng.randint(1, 3)):
                tree = mutate_tree(tree, *random_tree_mutation(rng, tree))
            text = tomli_w.dumps(tree)
        out.write_text(text)
        yield out


# --- the runs ------------------------------------------------------------------------------------


@dataclass
class Tally:
    target: str
    cases: int = 0
    rejected: int = 0
    crashes: int = 0
    errors: set[str] = field(default_factory=set)
    first_crash: str = ""
    seconds: float = 0.0

    def take(self, check: Callable[[Any], str | None], case: Any, folded: Callable[[str], str]) -> None:
        self.cases += 1
        try:
            error = check(case)
        except Exception as exc:  # noqa: BLE001 - a crash is the finding: count it, keep going
            self.crashes += 1
            if not self.first_crash:
                where = traceback.extract_tb(exc.__traceback__)[-1]
                self.first_crash = f"case {self.cases}: {exc.__class__.__name__}: {exc} ({where.name}:{where.lineno})"
            return
        if error is not None:
            self.rejected += 1
            self.errors.add(folded(error))


def _fold(prefix: str) -> Callable[[str], str]:
    """An error line without what varies from case to case: the folder, the value shown, the numbers."""
    varying = re.compile(r"\(got .*?\)|b'.*?'|b\".*?\"| \(and \d+ more problem\(s\)\)")
    number = re.compile(r"-?\d+(\.\d+)?(e[+-]?\d+)?")
    return lambda line: number.sub("#", varying.sub("", line.replace(prefix, "")))


def run_target(target: str, cases: int, seed: int, port: int = DEFAULT_PORT) -> Tally:
    rng = random.Random(f"{seed}-{target}")
    tally = Tally(target)
    start = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # numpy overflowing on a value that got in: a crash
        _run(target, cases, rng, port, tally)
    tally.seconds = time.perf_counter() - start
    return tally


def _run(target: str, cases: int, rng: random.Random, port: int, tally: Tally) -> None:
    if target == "bus":
        for data in bus_cases(rng, cases):
            tally.take(check_bus_payload, data, _fold(""))
    elif target == "mavlink":
        receiver = MavlinkReceiver(port)
        link = MavlinkLink(f"udpin:127.0.0.1:{port + 1}", 1, dialect_named("px4"), ORIGIN)
        try:
            for data in mavlink_cases(rng, cases):
                receiver.tx.sendto(data, ("127.0.0.1", port + 1))
                tally.take(receiver.push, data, _fold(""))
            if not link_still_reads(link, port + 1, receiver.tx):
                tally.crashes += 1
                tally.first_crash = tally.first_crash or "the running link no longer takes a valid position"
        finally:
            link.close()
            receiver.close()
    else:
        with tempfile.TemporaryDirectory(prefix=f"fuzz-{target}-") as tmp:
            if target == "scenario":
                bases, name, check = sorted(SCENARIO_DIR.glob("*.toml")), "scenario.toml", check_scenario_file
            else:
                shutil.copytree(FIELD_DIR / "obstacles", Path(tmp) / "obstacles")  # the configs name it relatively
                bases, name, check = sorted(FIELD_DIR.glob("drone-*.toml")), "drone.toml", check_config_file
            for path in file_cases(rng, cases, bases, Path(tmp) / name):
                tally.take(check, path, _fold(f"{tmp}/"))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="swarm-companion bench fuzz", description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", type=int, default=20000, help="cases per target (default 20000)")
    ap.add_argument("--seed", type=int, default=1, help="the same seed runs the same cases (default 1)")
    ap.add_argument("--targets", default=",".join(TARGETS), help=f"comma-separated, of {', '.join(TARGETS)}")
    ap.add_argument("--port", type=int, default=DEFAULT_PORT, help="mavlink: this UDP port and the next")
    args = ap.parse_args(argv)
    targets = [t.strip() for t in args.targets.split(",") if t.strip()]
    if unknown := [t for t in targets if t not in TARGETS]:
        raise UserError(f"--targets: unknown target {unknown[0]!r} (allowed: {', '.join(TARGETS)})")
    if args.cases < 1:
        raise UserError(f"--cases: must be at least 1 (got {args.cases})")
    if not 1 <= args.port <= 65534:
        raise UserError(f"--port: must be 1 to 65534 (got {args.port}), and it and the next port free")
    print(f"fuzz: {args.cases} cases per target, seed {args.seed}")
    print(
        f"{'target':<10}{'cases':>8}{'accepted':>10}{'rejected':>10}{'crashes':>9}{'distinct errors':>17}{'seconds':>9}"
    )
    crashed = []
    for target in targets:
        t = run_target(target, args.cases, args.seed, args.port)
        accepted = t.cases - t.rejected - t.crashes
        print(
            f"{t.target:<10}{t.cases:>8}{accepted:>10}{t.rejected:>10}{t.crashes:>9}{len(t.errors):>17}{t.seconds:>9.1f}",
            flush=True,
        )
        if t.crashes:
            crashed.append(f"{t.target}: first crash: {t.first_crash}")
    for line in crashed:
        print(line)
    return 1 if crashed else 0


if __name__ == "__main__":
    run_cli(main)
