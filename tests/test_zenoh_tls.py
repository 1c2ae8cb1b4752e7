"""The swarm bus over mutual TLS: certificates from one CA, made here with openssl, as a team would."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from companion.bus.wire import StateMessage
from companion.bus.zenoh_bus import SwarmBus
from tests.tls_certs import make_pki

PORTS = (13747, 13748, 13749)  # below the ephemeral range (32768..), where no client socket lands


def _state(drone_id: int, seq: int) -> StateMessage:
    return StateMessage(drone_id=drone_id, seq=seq, t=time.time(), position=np.array([1.0, 2.0, 3.0]),
                        velocity=np.zeros(3), trajectory=np.zeros((1, 3)), trajectory_dt=0.1)  # fmt: skip


def test_mutual_tls_admits_the_swarm_and_shuts_out_a_foreign_certificate(tmp_path: Path) -> None:
    ca, certs = make_pki(tmp_path / "swarm", ["drone-0", "drone-1"])
    rogue_ca, rogue = make_pki(
        tmp_path / "rogue", ["drone-7"], ca_name="rogue-ca"
    )  # a valid-looking certificate from another CA
    eps = [f"tls/127.0.0.1:{p}" for p in PORTS]
    buses = [
        SwarmBus("tls-test", i, [eps[i]], [eps[1 - i]], tls=(str(ca), str(certs[i][0]), str(certs[i][1])))
        for i in range(2)
    ]
    intruder = SwarmBus("tls-test", 7, [eps[2]], eps[:2], tls=(str(rogue_ca), str(rogue[0][0]), str(rogue[0][1])))
    try:
        heard: set[int] = set()
        end = time.monotonic() + 10.0
        seq = 0
        while time.monotonic() < end and 0 not in heard:
            seq += 1
            buses[0].publish(_state(0, seq))
            intruder.publish(_state(7, seq))
            time.sleep(0.1)
            heard = {n.drone_id for n in buses[1].neighbours(time.monotonic(), 2.0)}
        assert 0 in heard, "drone 1 must hear drone 0 over the TLS link"
        for k in range(20):  # two more seconds of the intruder publishing into the swarm's keys
            intruder.publish(_state(7, seq + k + 1))
            time.sleep(0.1)
        for b in buses:
            assert 7 not in {n.drone_id for n in b.neighbours(time.monotonic(), 5.0)}, "the intruder got in"
    finally:
        for b in (*buses, intruder):
            b.close()
