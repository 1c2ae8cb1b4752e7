"""Benchmark: an N-drone SwarmBus mesh on loopback (latency and loss), then a 2-session flood (throughput).

`python -m sim_bridge.bench.bus_latency [--sessions 10] [--rate 20] [--seconds 10] [--port 27600] [--horizon 15]`

Latency phase: N SwarmBus sessions in this one process, each listening on
tcp/127.0.0.1:<port+i> and connecting to all the others (as the SIL wires them),
each publishing its state with a K=horizon trajectory at --rate. By default the N
drones publish at staggered phases (drone i at i/N of the period), as independent
processes would; `--aligned` makes them publish in one burst per tick, the worst
case for a single process. Latency runs from just before `publish()` to the moment
the receiving bus has filed the message (the end of its `_receive`, i.e. when the
neighbour table holds it); one monotonic clock times both ends. Each delivery is
also split at the *entry* of `_receive`: "transport" (encode, Zenoh, loopback TCP,
the Zenoh thread taking the GIL) and "filing" (decode, vet, file under the lock).
Loss is counted in steady state: over messages published after a warm-up that ends
when every session sees every other one.

Throughput phase (`--flood-seconds`, 0 skips it): a fresh pair of sessions on
port+N and port+N+1; one publishes as fast as it can, the other files what
arrives. Reports published/s, filed/s and loss (the publisher's congestion control
is DROP, so an overrun shows up as loss, not as back-pressure).

Prints a human summary, then one line of JSON with every number.
"""

from __future__ import annotations

import argparse
import json
import struct
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from companion.bus.wire import StateMessage, encode_state
from companion.bus.zenoh_bus import SwarmBus

SWARM = "bench"
_SEQ_AT = struct.Struct("<I")  # wire v1: seq at byte 4 (see WIRE_FORMAT.md)
_ID_AT = struct.Struct("<H")  # wire v1: drone_id at byte 16
REJECTIONS = ("malformed", "foreign_version", "oversized", "own_echo", "key_mismatch", "duplicate_or_old", "stale")


class TimedBus(SwarmBus):
    """A SwarmBus that notes, per received payload, when `_receive` began and when it had filed it.

    Recording is one list.append of a tuple (atomic under the GIL, no lock), so the
    measurement adds as little as possible to the callback it measures; payloads are
    parsed afterwards."""

    def __init__(self, *args, **kwargs) -> None:
        self.log: list[tuple[bytes, float, float, int]] = []  # payload, entered, filed, thread id
        super().__init__(*args, **kwargs)

    def _receive(self, key: str, payload: bytes) -> None:
        entered = time.monotonic()
        super()._receive(key, payload)
        self.log.append((payload, entered, time.monotonic(), threading.get_ident()))

    def deliveries(self) -> dict[tuple[int, int], tuple[float, float]]:
        """(sender id, seq) -> (entered, filed) of the first copy received."""
        out: dict[tuple[int, int], tuple[float, float]] = {}
        for payload, entered, filed, _tid in list(self.log):
            if len(payload) >= 18:
                out.setdefault(
                    (_ID_AT.unpack_from(payload, 16)[0], _SEQ_AT.unpack_from(payload, 4)[0]), (entered, filed)
                )
        return out


def _ep(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def open_mesh(n: int, port: int) -> list[TimedBus]:
    """N sessions, i listening on port+i and connecting to every other; closes what it opened if one fails.

    Opened in parallel: a Zenoh peer session's open blocks for its scouting delay (~0.5 s
    each in zenoh 1.x), which in series would cost N/2 s before the benchmark starts."""
    eps = [_ep(port + i) for i in range(n)]
    with ThreadPoolExecutor(max_workers=n) as pool:
        futures = [
            pool.submit(TimedBus, SWARM, i, [eps[i]], [e for j, e in enumerate(eps) if j != i]) for i in range(n)
        ]
    buses = [f.result() for f in futures if f.exception() is None]
    failed = [e for f in futures if (e := f.exception()) is not None]
    if failed:
        for b in buses:
            b.close()
        raise failed[0]
    return buses


def _message(drone_id: int, seq: int, horizon: int) -> StateMessage:
    """A plausible state: drone i flying east at 1 m/s from (2i, 0, 5), with its predicted trajectory."""
    pos = np.array([2.0 * drone_id, 0.0, 5.0]) + np.array([0.05 * seq, 0.0, 0.0])
    vel = np.array([1.0, 0.0, 0.0])
    traj = pos + np.outer(np.arange(1, horizon + 1) * 0.1, vel)
    return StateMessage(drone_id, seq, time.time(), pos, vel, trajectory=traj, trajectory_dt=0.1)


def _percentiles(ms: np.ndarray) -> dict[str, float | None]:
    if ms.size == 0:
        return {"p50": None, "p90": None, "p99": None, "max": None}
    p50, p90, p99 = np.percentile(ms, [50, 90, 99])
    return {"p50": float(p50), "p90": float(p90), "p99": float(p99), "max": float(ms.max())}


@dataclass
class MeshResult:
    sessions: int
    rate_hz: float
    seconds: float
    horizon: int
    aligned: bool
    message_bytes: int
    warmup_s: float
    sent: int = 0  # all publish() calls that returned True
    sent_steady: int = 0
    expected_steady: int = 0
    received_steady: int = 0
    lost_steady: int = 0
    latency_ms: dict = field(default_factory=dict)
    transport_ms: dict = field(default_factory=dict)
    filing_ms: dict = field(default_factory=dict)
    publish_call_ms: dict = field(default_factory=dict)
    by_rank_p50_ms: list = field(default_factory=list)  # p50 latency of a message's 1st, 2nd, ... receiver
    late_slots: int = 0  # publish slots the loop reached > 1 ms late (GIL held elsewhere)
    callback_threads: int = 0
    rejected: dict = field(default_factory=dict)
    internal_errors: int = 0


def run_mesh(
    n: int, rate: float, seconds: float, port: int, horizon: int, aligned: bool, warmup_timeout: float = 15.0
) -> MeshResult:
    period = 1.0 / rate
    offsets = [0.0] * n if aligned else [i * period / n for i in range(n)]
    size = len(encode_state(_message(0, 1, horizon)))
    buses = open_mesh(n, port)
    try:
        seq = [0] * n
        sent_at: dict[tuple[int, int], float] = {}  # (sender, seq) -> monotonic just before publish()
        call_ms: list[float] = []
        late = 0

        def publish(i: int) -> None:
            seq[i] += 1
            msg = _message(i, seq[i], horizon)
            t0 = time.monotonic()
            ok = buses[i].publish(msg)
            t1 = time.monotonic()
            if ok:
                sent_at[(i, seq[i])] = t0
                call_ms.append((t1 - t0) * 1e3)

        # Warm-up at the same rate: the mesh is formed when every table holds every other drone.
        start = time.monotonic()
        while not all(len(b.neighbours(stale_after=1.0)) == n - 1 for b in buses):
            if time.monotonic() - start > warmup_timeout:
                missing = {b.drone_id: n - 1 - len(b.neighbours(stale_after=1.0)) for b in buses}
                raise RuntimeError(
                    f"mesh did not form in {warmup_timeout:g} s; missing neighbours per drone: {missing}"
                )
            for i in range(n):
                publish(i)
            time.sleep(period)
        warmup_s = time.monotonic() - start
        time.sleep(period)  # let the last warm-up round land before the steady window opens
        steady_from = dict.fromkeys(range(n), 0)
        for i in range(n):
            steady_from[i] = seq[i] + 1
        call_ms.clear()

        tick0 = time.monotonic() + period
        ticks = int(round(seconds * rate))
        slots = sorted((k * period + offsets[i], i) for k in range(ticks) for i in range(n))
        for due, i in slots:
            wait = tick0 + due - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            elif wait < -1e-3:
                late += 1
            publish(i)
        time.sleep(max(0.5, 5 * period))  # drain

        result = MeshResult(n, rate, seconds, horizon, aligned, size, warmup_s, sent=len(sent_at))
        steady = {k: t for k, t in sent_at.items() if k[1] >= steady_from[k[0]]}
        result.sent_steady = len(steady)
        result.expected_steady = len(steady) * (n - 1)
        lat, transport, filing = [], [], []
        per_message: dict[tuple[int, int], list[float]] = {k: [] for k in steady}
        tids: set[int] = set()
        for b in buses:
            got = b.deliveries()
            tids.update(t for *_, t in list(b.log))
            for key, t0 in steady.items():
                if key[0] == b.drone_id:
                    continue
                d = got.get(key)
                if d is None:
                    continue
                result.received_steady += 1
                lat.append(d[1] - t0)
                transport.append(d[0] - t0)
                filing.append(d[1] - d[0])
                per_message[key].append(d[1] - t0)
        # Receivers of one message, in the order they filed it: if the N-1 callbacks ran in
        # parallel these would be flat; a steady climb per rank means they queue for the GIL.
        complete = np.array([sorted(v) for v in per_message.values() if len(v) == n - 1])
        if complete.size:
            result.by_rank_p50_ms = [round(float(x), 3) for x in np.median(complete, axis=0) * 1e3]
        result.lost_steady = result.expected_steady - result.received_steady
        result.latency_ms = _percentiles(np.array(lat) * 1e3)
        result.transport_ms = _percentiles(np.array(transport) * 1e3)
        result.filing_ms = _percentiles(np.array(filing) * 1e3)
        result.publish_call_ms = _percentiles(np.array(call_ms))
        result.late_slots = late
        result.callback_threads = len(tids)
        counters = [b.counters() for b in buses]
        result.rejected = {r: sum(c[r] for c in counters) for r in REJECTIONS}
        result.internal_errors = sum(c["internal_error"] for c in counters)
        return result
    finally:
        for b in buses:
            b.close()


@dataclass
class FloodResult:
    seconds: float
    horizon: int
    published: int
    publish_refused: int
    filed: int
    lost: int
    published_per_s: float
    filed_per_s: float
    backlog: int  # filed after the flood stopped: queued somewhere, not lost
    loss_ratio: float
    callback_threads: int


def run_flood(seconds: float, port: int, horizon: int) -> FloodResult:
    """Drone 0 publishes back to back for `seconds`; drone 1 files. Warm-up until 1 hears 0."""
    sender, receiver = open_mesh(2, port)
    try:
        seq = 0
        start = time.monotonic()
        while not receiver.neighbours(stale_after=1.0):
            if time.monotonic() - start > 15.0:
                raise RuntimeError("flood pair did not connect in 15 s")
            seq += 1
            sender.publish(_message(0, seq, horizon))
            time.sleep(0.05)
        time.sleep(0.1)
        before_pub = sender.counters()
        before_rx = receiver.counters()["accepted"]
        t0 = time.monotonic()
        end = t0 + seconds
        while time.monotonic() < end:
            seq += 1
            sender.publish(_message(0, seq, horizon))
        elapsed = time.monotonic() - t0
        # filed/s counts only what was filed inside the flood window; what arrives in the
        # drain afterwards was queued (backlog), and only what never arrives is loss.
        filed_in_window = receiver.counters()["accepted"] - before_rx
        time.sleep(0.5)
        after_pub = sender.counters()
        published = after_pub["published"] - before_pub["published"]
        refused = after_pub["publish_error"] - before_pub["publish_error"]
        filed = receiver.counters()["accepted"] - before_rx
        tids = {t for *_, t in list(receiver.log)}
        lost = published - filed
        return FloodResult(
            seconds=elapsed,
            horizon=horizon,
            published=published,
            publish_refused=refused,
            filed=filed,
            lost=lost,
            published_per_s=published / elapsed,
            filed_per_s=filed_in_window / elapsed,
            backlog=filed - filed_in_window,
            loss_ratio=lost / published if published else 0.0,
            callback_threads=len(tids),
        )
    finally:
        receiver.close()
        sender.close()


def _fmt(d: dict) -> str:
    if d.get("p50") is None:
        return "n/a"
    return f"p50 {d['p50']:.3f}, p90 {d['p90']:.3f}, p99 {d['p99']:.3f}, max {d['max']:.3f} ms"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sessions", type=int, default=10, help="SwarmBus sessions (drones) in the mesh")
    ap.add_argument("--rate", type=float, default=20.0, help="each drone's publish rate, Hz")
    ap.add_argument("--seconds", type=float, default=10.0, help="steady-state window, s")
    ap.add_argument("--port", type=int, default=27600, help="mesh uses port..port+N-1, the flood the next two")
    ap.add_argument("--horizon", type=int, default=15, help="trajectory points per message (K)")
    ap.add_argument("--aligned", action="store_true", help="all drones publish in one burst per tick")
    ap.add_argument("--flood-seconds", type=float, default=3.0, help="throughput phase length; 0 skips it")
    ap.add_argument("--target-p99-ms", type=float, default=2.0, help="the goal the summary checks against")
    args = ap.parse_args(argv)
    if args.sessions < 2 or args.rate <= 0 or args.seconds <= 0 or not 0 <= args.horizon <= 64:
        ap.error("need --sessions >= 2, --rate > 0, --seconds > 0, 0 <= --horizon <= 64")

    mesh = run_mesh(args.sessions, args.rate, args.seconds, args.port, args.horizon, args.aligned)
    flood = run_flood(args.flood_seconds, args.port + args.sessions, args.horizon) if args.flood_seconds > 0 else None

    n = mesh.sessions
    phase = "aligned (one burst per tick)" if mesh.aligned else "staggered phases"
    print(
        f"mesh: {n} sessions in one process (Python {sys.version.split()[0]}), {mesh.rate_hz:g} Hz, {phase}, "
        f"K={mesh.horizon} -> {mesh.message_bytes} B/message; mesh formed in {mesh.warmup_s:.2f} s"
    )
    print(
        f"  sent {mesh.sent} ({mesh.sent_steady} in the {mesh.seconds:g} s steady window); deliveries expected "
        f"{n}*{n - 1}*{mesh.sent_steady // n} = {mesh.expected_steady}, received {mesh.received_steady}, "
        f"lost {mesh.lost_steady}"
    )
    print(f"  publish -> filed   {_fmt(mesh.latency_ms)}")
    print(f"    publish -> _receive entered (encode, zenoh, tcp, GIL)  {_fmt(mesh.transport_ms)}")
    print(f"    _receive (decode, vet, file)                            {_fmt(mesh.filing_ms)}")
    print(f"  publish() call     {_fmt(mesh.publish_call_ms)}")
    print(f"  p50 latency of each message's 1st..{n - 1}th receiver, ms: {mesh.by_rank_p50_ms}")
    print(
        f"  late publish slots (> 1 ms) {mesh.late_slots}; zenoh callback threads seen {mesh.callback_threads}; "
        f"rejected {mesh.rejected}; internal errors {mesh.internal_errors}"
    )
    p99 = mesh.latency_ms.get("p99")
    met = p99 is not None and p99 <= args.target_p99_ms and mesh.lost_steady == 0
    print(f"  goal p99 <= {args.target_p99_ms:g} ms with no loss: {'MET' if met else 'MISSED'}")
    if flood is not None:
        print(
            f"flood: 2 sessions, {flood.seconds:.2f} s back-to-back publish: published {flood.published} "
            f"({flood.published_per_s:,.0f}/s), filed {flood.filed} ({flood.filed_per_s:,.0f}/s), "
            f"{flood.backlog} of them after it stopped; lost {flood.lost} ({100 * flood.loss_ratio:.2f} %), "
            f"refused {flood.publish_refused}"
        )
    record = {"bench": "swarm_bus_mesh", "goal_met": met, "mesh": vars(mesh), "flood": vars(flood) if flood else None}
    print(json.dumps(record))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
