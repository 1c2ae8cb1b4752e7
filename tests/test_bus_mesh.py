"""A ten-drone SwarmBus mesh on loopback at the control rate: no loss in steady state, prompt staleness.

Real Zenoh sessions, one per drone, in this process; each listens on its own port and
connects to all the others, as the SIL wires them. All drones publish in one burst per
tick, harsher than the SIL's independent processes.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from companion.bus.wire import StateMessage, decode_state
from companion.bus.zenoh_bus import SwarmBus

SWARM = "mesh"
BASE_PORT = 13400  # this file owns 13400..13499 (below the ephemeral range, 32768..)
N = 10
RATE = 20.0
TICK = 1.0 / RATE
STALE = 0.5  # stale_after, s
# Allowance past "T + one tick" for the drone to vanish. The drone is stale from its last
# message's receive time + T, and the first poll after that is at most one tick later on the
# 20 Hz grid, so what remains is how late that poll runs: sleep wake-up plus the GIL held by
# Zenoh callbacks (a burst of 90 deliveries per tick takes ~5-10 ms; the poll runs before the
# round's publishes, when the last burst is long done). Measured lateness is ~0.1-1 ms;
# 10 ms covers a loaded machine. Delivery latency does not count against it: the
# bound is taken from just before the last publish() and latency only moves the vanish
# poll within the same tick window.
TOLERANCE = 0.010
REJECTIONS = ("malformed", "foreign_version", "oversized", "own_echo", "key_mismatch", "duplicate_or_old", "stale")


class _RecordingBus(SwarmBus):
    """Keeps every payload its callback handed to `_receive`, to check seq coverage afterwards."""

    def __init__(self, *args, **kwargs) -> None:
        self.payloads: list[bytes] = []
        self._decoded: dict[int, list[int]] = {}
        self._n_decoded = 0
        super().__init__(*args, **kwargs)

    def _receive(self, key: str, payload: bytes) -> None:
        super()._receive(key, payload)
        self.payloads.append(payload)

    def seqs_by_sender(self) -> dict[int, list[int]]:
        """Sender id -> the seqs received from it, in arrival order (decoding only what is new)."""
        for p in self.payloads[self._n_decoded :]:
            msg = decode_state(p)
            self._decoded.setdefault(msg.drone_id, []).append(msg.seq)
            self._n_decoded += 1
        return {k: list(v) for k, v in self._decoded.items()}


def _state(drone_id: int, seq: int) -> StateMessage:
    pos = np.array([2.0 * drone_id, 0.05 * seq, 5.0])
    vel = np.array([0.0, 1.0, 0.0])
    return StateMessage(
        drone_id, seq, time.time(), pos, vel, trajectory=pos + np.outer(np.arange(1, 16) * 0.1, vel), trajectory_dt=0.1
    )


@pytest.fixture
def mesh() -> Iterator[Callable[[int], list[_RecordingBus]]]:
    """Make N fully meshed buses on ports base..base+N-1; all closed at teardown."""
    made: list[_RecordingBus] = []

    def make(base: int) -> list[_RecordingBus]:
        # In parallel: each peer session's open blocks ~0.5 s (zenoh's scouting delay).
        eps = [f"tcp/127.0.0.1:{base + i}" for i in range(N)]
        with ThreadPoolExecutor(max_workers=N) as pool:
            futures = [
                pool.submit(_RecordingBus, SWARM, i, [eps[i]], [e for j, e in enumerate(eps) if j != i])
                for i in range(N)
            ]
        made.extend(f.result() for f in futures if f.exception() is None)  # teardown closes these
        for f in futures:
            if f.exception() is not None:
                raise f.exception()
        return made[-N:]

    yield make
    for bus in made:
        bus.close()


class _Swarm:
    """Publishes every live drone's state at RATE on an absolute 20 Hz grid."""

    def __init__(self, buses: list[_RecordingBus]) -> None:
        self.buses = buses
        self.seq = 0
        self.silent: set[int] = set()
        self.published: dict[int, list[int]] = {b.drone_id: [] for b in buses}
        self.last_publish: dict[int, float] = {}  # monotonic just before the drone's latest publish()
        self.next_tick = time.monotonic()
        self.max_late = 0.0  # how late a tick started after its grid time, s

    def tick(self, before_publish: Callable[[], None] | None = None) -> None:
        """Sleep to the next grid point, run `before_publish` (a poll), then one publish round."""
        self.next_tick += TICK
        time.sleep(max(0.0, self.next_tick - time.monotonic()))
        self.max_late = max(self.max_late, time.monotonic() - self.next_tick)
        if before_publish is not None:
            before_publish()
        self.seq += 1
        for bus in self.buses:
            if bus.drone_id in self.silent:
                continue
            t0 = time.monotonic()
            assert bus.publish(_state(bus.drone_id, self.seq)), bus.counters()
            self.published[bus.drone_id].append(self.seq)
            self.last_publish[bus.drone_id] = t0

    def warm_up(self, timeout: float = 5.0) -> float:
        """Tick until every table holds all N-1 others; returns the time it took."""
        start = time.monotonic()
        while not all(len(b.neighbours(time.monotonic(), STALE)) == N - 1 for b in self.buses):
            assert time.monotonic() - start < timeout, [len(b.neighbours(stale_after=STALE)) for b in self.buses]
            self.tick()
        return time.monotonic() - start


@pytest.mark.timeout(60)
def test_ten_drones_at_20hz_lose_nothing_in_steady_state(mesh):
    buses = mesh(BASE_PORT)
    swarm = _Swarm(buses)
    warm = swarm.warm_up()
    swarm.tick()  # one more round, so nothing from the warm-up is still in flight
    first = swarm.seq + 1
    seconds = 10.0
    for _ in range(int(seconds * RATE)):
        swarm.tick()
    last = swarm.seq
    expected = set(range(first, last + 1))

    def missing() -> dict[tuple[int, int], int]:
        """(receiver, sender) -> how many steady-window seqs the receiver never got."""
        out = {}
        for r in buses:
            got = r.seqs_by_sender()
            for s in buses:
                if s is not r and (gap := len(expected - set(got.get(s.drone_id, ())))):
                    out[(r.drone_id, s.drone_id)] = gap
        return out

    drain_until = time.monotonic() + 2.0
    while missing() and time.monotonic() < drain_until:
        time.sleep(0.05)
    assert missing() == {}, f"steady-state loss (receiver, sender) -> seqs missing: {missing()}"

    for r in buses:
        c = r.counters()
        got = r.seqs_by_sender()
        steady = sum(1 for seqs in got.values() for q in seqs if q >= first)
        # every payload received was accepted (nothing rejected), once each
        assert {k: c[k] for k in REJECTIONS} == dict.fromkeys(REJECTIONS, 0), (r.drone_id, c)
        assert c["internal_error"] == 0 and c["seq_reset"] == 0, (r.drone_id, c)
        assert c["accepted"] == len(r.payloads), (r.drone_id, c)
        assert steady == (N - 1) * len(expected), (r.drone_id, steady)
        assert all(len(seqs) == len(set(seqs)) for seqs in got.values()), r.drone_id
        assert c["published"] == len(swarm.published[r.drone_id]) and c["publish_error"] == 0, c
        assert sorted(got) == sorted(set(range(N)) - {r.drone_id})
    print(f"mesh formed in {warm:.2f} s; {len(expected)} rounds x {N} drones x {N - 1} receivers delivered, none lost")


@pytest.mark.timeout(60)
def test_a_silent_and_a_closed_drone_leave_every_table_within_staleness_plus_one_tick(mesh):
    buses = mesh(BASE_PORT + 20)
    swarm = _Swarm(buses)
    swarm.warm_up()
    for _ in range(10):  # half a second of steady state first
        swarm.tick()
    silent, closed = 9, 8
    swarm.tick()  # their last publish
    swarm.silent |= {silent, closed}
    last_seq = swarm.seq
    # Drone 9 stays connected but says nothing (a hung daemon: what staleness is for); drone 8
    # closes its session (closed off the tick thread, so the 20 Hz poll below is not delayed).
    closer = threading.Thread(target=buses[closed].close)
    closer.start()
    watchers = [b for b in buses if b.drone_id not in (silent, closed)]
    gone: dict[tuple[int, int], float] = {}  # (watcher, drone) -> `now` of the first poll it was absent
    reappeared: list[tuple[int, int, float]] = []
    others_dropped: list[tuple[int, set[int]]] = []

    def poll() -> None:
        for w in watchers:
            now = time.monotonic()
            ids = {n.drone_id for n in w.neighbours(now, STALE)}
            for d in (silent, closed):
                if d not in ids:
                    gone.setdefault((w.drone_id, d), now)
                elif (w.drone_id, d) in gone:
                    reappeared.append((w.drone_id, d, now))
            if lost := set(range(N)) - {w.drone_id, silent, closed} - ids:
                others_dropped.append((w.drone_id, lost))

    deadline = swarm.last_publish[silent] + STALE + 4 * TICK
    while time.monotonic() < deadline:
        swarm.tick(before_publish=poll)
    closer.join(timeout=10.0)
    assert not closer.is_alive() and buses[closed].closed

    assert not reappeared and not others_dropped, (reappeared, others_dropped)
    margins = []
    for w in watchers:
        heard = w.last_heard()
        assert max(w.seqs_by_sender()[silent]) == last_seq  # the silent drone's last message got through
        for d in (silent, closed):
            assert (w.drone_id, d) in gone, f"drone {d} still in drone {w.drone_id}'s table"
            t_gone = gone[(w.drone_id, d)]
            assert t_gone - heard[d] > STALE, (w.drone_id, d, t_gone - heard[d])  # not before it was stale
            after_publish = t_gone - swarm.last_publish[d]
            assert after_publish <= STALE + TICK + TOLERANCE, (w.drone_id, d, after_publish)
            margins.append(after_publish)
    print(
        f"gone {min(margins) * 1e3:.1f}..{max(margins) * 1e3:.1f} ms after the last publish "
        f"(T = {STALE * 1e3:.0f} ms, bound {(STALE + TICK + TOLERANCE) * 1e3:.0f} ms; "
        f"latest tick start {swarm.max_late * 1e3:.2f} ms)"
    )
