"""Zenoh access control from a config file (`configs/field/zenoh-acl.json5`) on a mutual-TLS router:
a drone's certificate lets it publish only under its own `swarm/<id>/drone/<i>/**`.

What is checked is delivery, i.e. what Zenoh enforces: the router drops a put whose key the
sender's certificate common name (CN) is not allowed, so no subscriber ever sees it; and, as
issue 8's acceptance test, what that means for real drones' neighbour tables."""

from __future__ import annotations

import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from companion.bus import keys
from companion.bus.wire import StateMessage, encode_state
from companion.bus.zenoh_bus import SwarmBus
from tests.router_proc import raw_client, start_router, stop_router
from tests.tls_certs import make_pki

ACL_FILE = Path(__file__).resolve().parent.parent / "configs" / "field" / "zenoh-acl.json5"
SWARM = "acl-test"
TLS_PORT, TCP_PORT = 13600, 13601  # this file owns 13600..13699 (below the ephemeral range, 32768..)
AUTH_TLS_PORT, AUTH_TCP_PORT = 13610, 13611


def _state(drone_id: int, seq: int, p: np.ndarray | None = None) -> StateMessage:
    p = np.array([float(drone_id), 1.0, 5.0]) if p is None else p
    return StateMessage(drone_id=drone_id, seq=seq, t=time.time(), position=p, velocity=np.zeros(3),
                        trajectory=np.tile(p, (3, 1)), trajectory_dt=0.1)  # fmt: skip


def _acl_router(
    tmp_path: Path, names: list[str], tls_port: int, tcp_port: int
) -> tuple[subprocess.Popen, Path, dict[str, tuple[Path, Path]], str, str]:
    """Certificates for `names` (the first is the router's) and a router holding the shipped access control on
    a tls/ and a plain tcp/ endpoint: (router, CA, certificate and key by name, tls endpoint, tcp endpoint)."""
    ca, made = make_pki(tmp_path, names)
    pem = dict(zip(names, made, strict=True))
    tls_ep, tcp_ep = f"tls/127.0.0.1:{tls_port}", f"tcp/127.0.0.1:{tcp_port}"
    router = start_router("--listen", tls_ep, "--listen", tcp_ep, "--config", str(ACL_FILE),
                          "--tls-ca", str(ca), "--tls-cert", str(pem[names[0]][0]),
                          "--tls-key", str(pem[names[0]][1]))  # fmt: skip
    return router, ca, pem, tls_ep, tcp_ep


@pytest.mark.timeout(60)
def test_a_drone_certificate_may_publish_only_under_its_own_key(tmp_path: Path) -> None:
    router, ca, pem, tls_ep, tcp_ep = _acl_router(
        tmp_path, ["swarm-router", "drone-0", "drone-2", "operator"], TLS_PORT, TCP_PORT
    )
    tls_of = {n: (str(ca), str(c), str(k)) for n, (c, k) in pem.items()}
    opened: list = []
    try:
        observer = SwarmBus(SWARM, 2, [], [tls_ep], mode="client", tls=tls_of["drone-2"])
        drone0 = SwarmBus(SWARM, 0, [], [tls_ep], mode="client", tls=tls_of["drone-0"])
        # drone-0's certificate on a bus configured as drone 1: a misconfigured or compromised drone
        impostor = SwarmBus(SWARM, 1, [], [tls_ep], mode="client", tls=tls_of["drone-0"])
        no_cert = raw_client(tcp_ep)  # the router's plain tcp/ endpoint: no certificate, no CN
        operator = raw_client(tls_ep, (ca, *pem["operator"]))
        opened += [observer, drone0, impostor, no_cert, operator]
        commands: list[bytes] = []
        opened.append(
            observer.session.declare_subscriber(
                keys.command_key(SWARM), lambda s: commands.append(s.payload.to_bytes())
            )
        )

        def publish_round(seq: int) -> None:
            drone0.publish(_state(0, seq))
            impostor.publish(_state(1, seq))
            no_cert.put(keys.state_key(SWARM, 3), encode_state(_state(3, seq)))
            drone0.session.put(keys.command_key(SWARM), b"from drone-0")
            operator.put(keys.command_key(SWARM), b"from operator")

        seq, end = 0, time.monotonic() + 10.0
        while time.monotonic() < end and not observer.neighbours(stale_after=1.0):
            seq += 1
            publish_round(seq)
            time.sleep(0.05)
        for _ in range(20):  # one more second of every sender trying
            seq += 1
            publish_round(seq)
            time.sleep(0.05)
        heard = [n.drone_id for n in observer.neighbours(stale_after=2.0)]
        assert heard == [0], (heard, observer.counters())  # drone-0 on its own key gets through, and only it
        assert observer.counters()["accepted"] >= 10
        assert [n.drone_id for n in drone0.neighbours(stale_after=2.0)] == []  # nor does drone-0 hear the impostor
        assert impostor.counters()["published"] == seq  # it did send: the router dropped it
        assert b"from operator" in commands and b"from drone-0" not in commands, set(commands)
    finally:
        for thing in reversed(opened):
            (thing.undeclare if isinstance(thing, zenoh.Subscriber) else thing.close)()
        assert stop_router(router) == 0


REAL = {0: np.array([0.0, 0.0, 5.0]), 1: np.array([2.0, 0.0, 5.0])}
FORGED = np.array([99.0, 99.0, 5.0])
FORGED_SEQ = 2**31  # had one got in, the real drone's next messages would also have looked old


@pytest.mark.timeout(60)
def test_no_certificate_or_another_drones_certificate_cannot_change_a_neighbour_table(tmp_path: Path) -> None:
    """Two real drones (0, 1) through the router; attackers put well-formed states claiming to be one of them,
    far away: (a) with no certificate, (b) with drone 2's under the victim's key, (c) with drone 2's under its
    own key, the victim's id inside (the router lets that through; the bus counts it as key_mismatch)."""
    router, ca, pem, tls_ep, tcp_ep = _acl_router(
        tmp_path, ["swarm-router", "drone-0", "drone-1", "drone-2"], AUTH_TLS_PORT, AUTH_TCP_PORT
    )
    opened: list = []
    try:
        drones = {
            i: SwarmBus(SWARM, i, [], [tls_ep], mode="client", tls=(str(ca), *map(str, pem[f"drone-{i}"])))
            for i in (0, 1)
        }
        opened += drones.values()
        with pytest.raises(zenoh.ZError):  # (a) on the TLS endpoint without a certificate: no session at all
            opened.append(raw_client(tls_ep, (ca, None, None)))
        no_cert = raw_client(tcp_ep)  # (a) the router's plain endpoint: a session, but no certificate name
        drone2 = raw_client(tls_ep, (ca, *pem["drone-2"]))
        opened += [no_cert, drone2]
        seen: list[tuple[int, int, np.ndarray]] = []  # every (table owner, neighbour, position) read

        def publish_round(seq: int) -> None:
            for i, bus in drones.items():
                bus.publish(_state(i, seq, REAL[i]))
            for victim in (0, 1):
                forged = encode_state(_state(victim, FORGED_SEQ, FORGED))
                no_cert.put(keys.state_key(SWARM, victim), forged)  # (a)
                drone2.put(keys.state_key(SWARM, victim), forged)  # (b)
                drone2.put(keys.state_key(SWARM, 2), forged)  # (c)
            for i, bus in drones.items():
                seen.extend((i, n.drone_id, n.position) for n in bus.neighbours(stale_after=2.0))
            time.sleep(0.05)

        seq, end = 0, time.monotonic() + 10.0
        while time.monotonic() < end and not all(bus.neighbours(stale_after=1.0) for bus in drones.values()):
            seq += 1
            publish_round(seq)
        for k in range(30):  # 1.5 s more of every attacker at it
            publish_round(seq + 1 + k)
        time.sleep(0.3)

        for i, bus in drones.items():
            table, c = bus.neighbours(stale_after=2.0), bus.counters()
            assert [n.drone_id for n in table] == [1 - i], (i, table, c)
            assert np.allclose(table[0].position, REAL[1 - i]), (i, table[0].position)
            assert c["key_mismatch"] >= 1, (i, c)  # (c) claiming the other drone's id
            assert c["duplicate_or_old"] == 0, (i, c)  # no forged sequence number got ahead of the real one
        assert len(seen) >= 60
        assert all(n == 1 - i and np.allclose(p, REAL[n]) for i, n, p in seen), "a forgery got into a table"
    finally:
        for thing in reversed(opened):
            thing.close()
        assert stop_router(router) == 0
