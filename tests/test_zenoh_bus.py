"""SwarmBus over real Zenoh sessions on loopback (explicit endpoints, no multicast)."""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest
import zenoh

from companion.bus import keys
from companion.bus.wire import StateMessage, encode_state
from companion.bus.zenoh_bus import BusConfigError, SwarmBus
from companion.errors import UserError

SWARM = "test"
BASE_PORT = 27447  # this file owns 27447..27499


def _ep(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def _state(drone_id: int, seq: int, position, t: float | None = None) -> StateMessage:
    return StateMessage(
        drone_id=drone_id,
        seq=seq,
        t=time.time() if t is None else t,
        position=np.asarray(position, dtype=float),
        velocity=np.array([1.0, 0.0, 0.0]),
        trajectory=np.asarray(position, dtype=float) + np.outer(np.arange(1, 16) * 0.3, [1.0, 0.0, 0.0]),
        trajectory_dt=0.3,
    )


def _wait(cond: Callable[[], bool], timeout: float, tick: Callable[[], None] | None = None) -> bool:
    """Poll `cond` (running `tick`, e.g. a publish round, every 50 ms) until true or `timeout` s pass."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if tick:
            tick()
        if cond():
            return True
        time.sleep(0.05)
    return cond()


@pytest.fixture
def mesh(request) -> Iterator[Callable[..., list[SwarmBus]]]:
    """Make n fully meshed buses on ports base..base+n-1; all closed at teardown."""
    made: list[SwarmBus] = []

    def make(base: int, n: int, **kw) -> list[SwarmBus]:
        eps = [_ep(base + i) for i in range(n)]
        for i in range(n):
            made.append(SwarmBus(SWARM, i, [eps[i]], [e for j, e in enumerate(eps) if j != i], **kw))
        return made[-n:]

    yield make
    for bus in made:
        bus.close()


def _raw_session(connect_port: int) -> zenoh.Session:
    """A plain Zenoh peer (not a SwarmBus) to inject arbitrary bytes on swarm keys."""
    config = zenoh.Config()
    config.insert_json5("mode", '"peer"')
    config.insert_json5("listen/endpoints", "[]")
    config.insert_json5("connect/endpoints", json.dumps([_ep(connect_port)]))
    config.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(config)


@pytest.mark.timeout(60)
def test_three_drones_see_each_other_not_themselves(mesh):
    buses = mesh(BASE_PORT, 3)
    positions = {0: [0.0, 0.0, 5.0], 1: [3.0, 1.0, 5.0], 2: [-2.0, 4.0, 5.5]}
    seq = [0]

    def publish_round() -> None:
        seq[0] += 1
        for bus in buses:
            bus.publish(_state(bus.drone_id, seq[0], positions[bus.drone_id]))

    def all_see_others() -> bool:
        return all(len(b.neighbours(stale_after=1.0)) == 2 for b in buses)

    start = time.monotonic()
    assert _wait(all_see_others, 2.0, publish_round), [b.counters() for b in buses]
    elapsed = time.monotonic() - start
    for bus in buses:
        seen = bus.neighbours(stale_after=1.0)
        assert sorted(n.drone_id for n in seen) == sorted({0, 1, 2} - {bus.drone_id})
        for n in seen:
            np.testing.assert_allclose(n.position, positions[n.drone_id], atol=1e-6)
            assert n.trajectory.shape == (15, 3) and n.trajectory_dt == pytest.approx(0.3)
        c = bus.counters()
        assert c["own_echo"] == 0 and c["malformed"] == 0 and c["accepted"] >= 2
        assert set(bus.clock_offsets()) == {n.drone_id for n in seen}
        assert all(abs(v) < 0.5 for v in bus.clock_offsets().values())  # same machine, same clock
    print(f"three-drone mesh converged in {elapsed:.2f} s")


@pytest.mark.timeout(60)
def test_bad_payloads_are_counted_by_reason_and_do_not_disturb_the_table(mesh):
    a, b = mesh(BASE_PORT + 10, 2)
    raw = _raw_session(BASE_PORT + 10)
    try:
        seq = [0]

        def publish_b() -> None:
            seq[0] += 1
            b.publish(_state(1, seq[0], [7.0, 8.0, 9.0]))

        assert _wait(lambda: len(a.neighbours(stale_after=1.0)) == 1, 3.0, publish_b)
        good = encode_state(_state(1, 10**6, [7.0, 8.0, 9.0]))
        raw_pub = raw.declare_publisher(keys.state_key(SWARM, 1))
        _wait(lambda: raw_pub.matching_status.matching, 3.0)
        before = a.counters()
        injected = {
            "malformed": [b"\x00garbage\xff", b"", good[:30], good + b"x", b"XX" + good[2:]],
            "foreign_version": [good[:2] + b"\x09" + good[3:]],
            "oversized": [bytes(2048)],
            "own_echo": [encode_state(_state(0, 1, [0.0, 0.0, 0.0]))],  # someone else claiming to be drone 0
        }
        for payloads in injected.values():
            for p in payloads:
                raw_pub.put(p)
        raw.put(keys.state_key(SWARM, 3), encode_state(_state(2, 1, [1.0, 1.0, 1.0])))  # key says 3, payload 2

        def counted() -> bool:
            c = a.counters()
            return all(c[r] - before[r] >= len(ps) for r, ps in injected.items()) and c["key_mismatch"] >= 1

        assert _wait(counted, 3.0), a.counters()
        c = a.counters()
        for reason, payloads in injected.items():
            assert c[reason] - before[reason] == len(payloads), (reason, c)
        assert c["internal_error"] == 0
        seen = a.neighbours(stale_after=1.0)
        assert [n.drone_id for n in seen] == [1]  # nothing from 0 (own id), 2 (bad key) or 3 got in
        np.testing.assert_allclose(seen[0].position, [7.0, 8.0, 9.0])
        publish_b()  # the bus keeps working after the garbage
        assert _wait(lambda: a.counters()["accepted"] > c["accepted"], 2.0)
    finally:
        raw.close()


@pytest.mark.timeout(60)
def test_silent_neighbour_goes_stale_by_receive_time_not_by_its_clock(mesh):
    a, b = mesh(BASE_PORT + 20, 2)
    skew = -120.0  # b's clock is two minutes behind: its messages look old, but they are fresh
    seq = [0]

    def publish_b() -> None:
        seq[0] += 1
        b.publish(_state(1, seq[0], [1.0, 2.0, 3.0], t=time.time() + skew))

    assert _wait(lambda: len(a.neighbours(stale_after=0.5)) == 1, 3.0, publish_b)
    for _ in range(10):  # keep publishing at 20 Hz: stays in the table despite the skewed stamps
        publish_b()
        time.sleep(0.05)
        assert [n.drone_id for n in a.neighbours(stale_after=0.5)] == [1]
    assert a.clock_offsets()[1] == pytest.approx(-skew, abs=0.5)
    stopped = time.monotonic()
    assert _wait(lambda: len(a.neighbours(stale_after=0.5)) == 0, 3.0)
    gone_after = time.monotonic() - stopped
    assert 0.3 < gone_after < 1.5
    # Explicit `now` (monotonic): fresh relative to when it was last heard, stale later.
    heard = a.last_heard()[1]
    assert [n.drone_id for n in a.neighbours(now=heard + 0.4, stale_after=0.5)] == [1]
    assert a.neighbours(now=heard + 0.6, stale_after=0.5) == ()


@pytest.mark.timeout(60)
def test_duplicate_and_old_seq_are_dropped_and_restart_is_accepted(mesh):
    a, b = mesh(BASE_PORT + 30, 2)
    seq = [0]

    def publish_b() -> None:
        seq[0] += 1
        b.publish(_state(1, seq[0], [float(seq[0]), 0.0, 0.0]))

    assert _wait(lambda: len(a.neighbours(stale_after=1.0)) == 1, 3.0, publish_b)
    time.sleep(0.1)
    c0 = a.counters()
    last = _state(1, seq[0] + 1, [100.0, 0.0, 0.0])
    b.publish(last)
    assert _wait(lambda: a.counters()["accepted"] == c0["accepted"] + 1, 2.0)
    b.publish(last)  # exact duplicate
    b.publish(_state(1, seq[0] - 1, [-5.0, 0.0, 0.0], t=last.t))  # older seq, not a restart
    assert _wait(lambda: a.counters()["duplicate_or_old"] == c0["duplicate_or_old"] + 2, 2.0), a.counters()
    assert a.counters()["accepted"] == c0["accepted"] + 1
    np.testing.assert_allclose(a.neighbours(stale_after=1.0)[0].position, [100.0, 0.0, 0.0])
    # The sender restarts: seq begins again at 0, but its clock has moved on.
    b.publish(_state(1, 0, [42.0, 0.0, 0.0], t=last.t + 5.0))
    assert _wait(lambda: a.counters()["seq_reset"] == c0["seq_reset"] + 1, 2.0), a.counters()
    np.testing.assert_allclose(a.neighbours(stale_after=1.0)[0].position, [42.0, 0.0, 0.0])


@pytest.mark.timeout(60)
def test_a_message_held_up_on_the_way_is_dropped_as_stale(mesh):
    a, b = mesh(BASE_PORT + 55, 2, late_after=0.5)
    seq = [0]

    def publish_b(position, delay: float = 0.0) -> None:
        seq[0] += 1
        b.publish(_state(1, seq[0], position, t=time.time() - delay))

    assert _wait(lambda: len(a.neighbours(stale_after=1.0)) == 1, 3.0, lambda: publish_b([1.0, 0.0, 0.0]))
    time.sleep(0.2)  # the warm-up's last messages are in
    c0 = a.counters()
    publish_b([9.0, 9.0, 9.0], delay=2.0)  # stamped 2 s ago: it spent that long on the way
    assert _wait(lambda: a.counters()["stale"] == c0["stale"] + 1, 2.0), a.counters()
    np.testing.assert_allclose(a.neighbours(stale_after=1.0)[0].position, [1.0, 0.0, 0.0])
    publish_b([2.0, 0.0, 0.0])  # on time again: accepted
    assert _wait(lambda: a.counters()["accepted"] == c0["accepted"] + 1, 2.0), a.counters()
    np.testing.assert_allclose(a.neighbours(stale_after=1.0)[0].position, [2.0, 0.0, 0.0])


@pytest.mark.timeout(60)
def test_peers_without_endpoints_find_each_other_by_multicast_scouting_on_a_named_interface():
    """The field-mesh mode: nobody lists anybody; Zenoh's scouting on the mesh NIC (here: lo) joins them."""
    buses = [
        SwarmBus(SWARM, i, [_ep(BASE_PORT + 60 + i)], [], multicast_scouting=True, multicast_interface="lo")
        for i in range(2)
    ]
    try:
        seq = [0]

        def publish() -> None:
            seq[0] += 1
            for i, bus in enumerate(buses):
                bus.publish(_state(i, seq[0], [float(i), 0.0, 0.0]))

        assert _wait(lambda: all(len(b.neighbours(stale_after=1.0)) == 1 for b in buses), 10.0, publish)
        assert [n.drone_id for n in buses[0].neighbours(stale_after=1.0)] == [1]
    finally:
        for bus in buses:
            bus.close()


@pytest.mark.timeout(60)
def test_close_is_idempotent_and_publish_after_close_is_refused(mesh):
    (bus,) = mesh(BASE_PORT + 40, 1)
    with bus:
        assert bus.publish(_state(0, 1, [0.0, 0.0, 0.0]))
    assert bus.closed
    bus.close()
    assert bus.publish(_state(0, 2, [0.0, 0.0, 0.0])) is False
    assert bus.counters()["publish_error"] == 1
    with pytest.raises(ValueError):
        bus.publish(_state(5, 3, [0.0, 0.0, 0.0]))  # not our id: a wiring bug, fail loudly


@pytest.mark.timeout(60)
def test_unencodable_state_is_counted_not_raised(mesh):
    (bus,) = mesh(BASE_PORT + 42, 1)
    assert bus.publish(_state(0, 1, [float("nan"), 0.0, 0.0])) is False
    assert bus.counters()["encode_error"] == 1 and bus.counters()["published"] == 0


@pytest.mark.timeout(60)
def test_config_mistakes_are_one_line_user_errors(mesh):
    mesh(BASE_PORT + 45, 1)  # holds the port
    with pytest.raises(BusConfigError) as err:
        SwarmBus(SWARM, 1, [_ep(BASE_PORT + 45)], [])
    assert isinstance(err.value, UserError)
    assert "listen" in str(err.value) and "\n" not in str(err.value) and "cargo" not in str(err.value)
    with pytest.raises(BusConfigError):
        SwarmBus("bad/id", 1, [], [])
    with pytest.raises(BusConfigError):
        SwarmBus(SWARM, 1, "tcp/127.0.0.1:1", [])  # type: ignore[arg-type]  # a string, not a list


@pytest.mark.timeout(60)
def test_neighbours_within_range_are_the_one_hop_neighbourhood(mesh):
    buses = mesh(BASE_PORT + 50, 3)
    positions = {0: [0.0, 0.0, 5.0], 1: [3.0, 0.0, 9.0], 2: [30.0, 0.0, 5.0]}  # 1 is 5 m from 0 (3-D), 2 is 30 m
    seq = [0]

    def publish_round() -> None:
        seq[0] += 1
        for bus in buses:
            bus.publish(_state(bus.drone_id, seq[0], positions[bus.drone_id]))

    a = buses[0]
    assert _wait(lambda: len(a.neighbours(stale_after=1.0)) == 2, 3.0, publish_round), a.counters()
    here = np.array(positions[0])
    ids = lambda **kw: [n.drone_id for n in a.neighbours(stale_after=1.0, around=here, **kw)]  # noqa: E731
    assert ids() == [1, 2] and ids(within=None) == [1, 2]  # no range: every neighbour heard
    assert ids(within=10.0) == [1] and ids(within=5.0) == [1]  # inclusive, 3-D (4 m of the 5 are vertical)
    assert ids(within=4.9) == [] and ids(within=100.0) == [1, 2]
    with pytest.raises(ValueError, match="around"):
        a.neighbours(within=10.0)


@pytest.mark.timeout(60)
def test_session_is_exposed_and_config_file_is_the_base(tmp_path):
    port, file_port = BASE_PORT + 47, BASE_PORT + 48
    zid = "5a1ed0000000000000000000000000aa"
    (tmp_path / "zenoh.json5").write_text(
        f'// a field team\'s Zenoh settings\n{{ id: "{zid}", listen: {{ endpoints: ["{_ep(file_port)}"] }} }}\n'
    )
    with SwarmBus(SWARM, 0, [_ep(port)], [], config_file=tmp_path / "zenoh.json5") as bus:
        assert isinstance(bus.session, zenoh.Session)
        assert str(bus.session.zid()) == zid  # the file's setting reached the session
        # our explicit listen replaced the file's: its port is free, ours is taken
        SwarmBus(SWARM, 1, [_ep(file_port)], []).close()
        with pytest.raises(BusConfigError):
            SwarmBus(SWARM, 1, [_ep(port)], [])
    (tmp_path / "bad.json5").write_text("{ mode: 'peer', listen: { endpoints: [ }\n")
    with pytest.raises(BusConfigError) as err:
        SwarmBus(SWARM, 0, [], [], config_file=tmp_path / "bad.json5")
    msg = str(err.value)
    assert "bad.json5" in msg and "line 1, column" in msg and "\n" not in msg and "cargo" not in msg
