"""Zenoh access control from a config file (`configs/field/zenoh-acl.json5`) on a mutual-TLS router:
a drone's certificate lets it publish only under its own `swarm/<id>/drone/<i>/**`.

What is checked is delivery, i.e. what Zenoh enforces: the router drops a put whose key the
sender's certificate common name (CN) is not allowed, so no subscriber ever sees it."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from companion.bus import keys
from companion.bus.wire import StateMessage, encode_state
from companion.bus.zenoh_bus import SwarmBus
from tests.router_proc import start_router, stop_router
from tests.tls_certs import make_pki

ACL_FILE = Path(__file__).resolve().parent.parent / "configs" / "field" / "zenoh-acl.json5"
SWARM = "acl-test"
TLS_PORT, TCP_PORT = 39600, 39601  # this file owns 39600..39699


def _state(drone_id: int, seq: int) -> StateMessage:
    p = np.array([float(drone_id), 1.0, 5.0])
    return StateMessage(drone_id=drone_id, seq=seq, t=time.time(), position=p, velocity=np.zeros(3),
                        trajectory=np.tile(p, (3, 1)), trajectory_dt=0.1)  # fmt: skip


def _raw_client(endpoint: str, tls: tuple[Path, Path, Path] | None = None) -> zenoh.Session:
    """A bare Zenoh client (no SwarmBus checks) that can put anything on any key."""
    config = zenoh.Config()
    for key, value in (("mode", "client"), ("connect/endpoints", [endpoint]), ("scouting/multicast/enabled", False)):
        config.insert_json5(key, json.dumps(value))
    if tls is not None:
        ca, cert, key = (str(p) for p in tls)
        config.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(ca))
        config.insert_json5("transport/link/tls/connect_certificate", json.dumps(cert))
        config.insert_json5("transport/link/tls/connect_private_key", json.dumps(key))
        config.insert_json5("transport/link/tls/enable_mtls", "true")
    return zenoh.open(config)


@pytest.mark.timeout(60)
def test_a_drone_certificate_may_publish_only_under_its_own_key(tmp_path: Path) -> None:
    names = ["swarm-router", "drone-0", "drone-2", "operator"]
    ca, made = make_pki(tmp_path, names)
    pem = dict(zip(names, made, strict=True))
    tls_of = {n: (str(ca), str(c), str(k)) for n, (c, k) in pem.items()}
    tls_ep, tcp_ep = f"tls/127.0.0.1:{TLS_PORT}", f"tcp/127.0.0.1:{TCP_PORT}"
    router = start_router("--listen", tls_ep, "--listen", tcp_ep, "--config", str(ACL_FILE),
                          "--tls-ca", str(ca), "--tls-cert", str(pem["swarm-router"][0]),
                          "--tls-key", str(pem["swarm-router"][1]))  # fmt: skip
    opened: list = []
    try:
        observer = SwarmBus(SWARM, 2, [], [tls_ep], mode="client", tls=tls_of["drone-2"])
        drone0 = SwarmBus(SWARM, 0, [], [tls_ep], mode="client", tls=tls_of["drone-0"])
        # drone-0's certificate on a bus configured as drone 1: a misconfigured or compromised drone
        impostor = SwarmBus(SWARM, 1, [], [tls_ep], mode="client", tls=tls_of["drone-0"])
        no_cert = _raw_client(tcp_ep)  # the router's plain tcp/ endpoint: no certificate, no CN
        operator = _raw_client(tls_ep, (ca, *pem["operator"]))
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
