"""The swarm bus over mutual TLS: certificates from one CA, made here with openssl, as a team would."""

from __future__ import annotations

import subprocess
import time
from pathlib import Path

import numpy as np

from companion.bus.wire import StateMessage
from companion.bus.zenoh_bus import SwarmBus

PORTS = (38447, 38448, 38449)


def _openssl(*args: str) -> None:
    subprocess.run(["openssl", *args], check=True, capture_output=True)


def _pki(d: Path, drones: int = 2) -> tuple[Path, list[tuple[Path, Path]]]:
    """A CA and one certificate per drone for 127.0.0.1 (subjectAltName, as Zenoh verifies it)."""
    d.mkdir(parents=True, exist_ok=True)
    ca_key, ca = d / "ca-key.pem", d / "ca.pem"
    _openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "2", "-subj", "/CN=swarm-ca",
             "-keyout", str(ca_key), "-out", str(ca))  # fmt: skip
    made = []
    for i in range(drones):
        key, csr, cert, ext = d / f"d{i}-key.pem", d / f"d{i}.csr", d / f"d{i}.pem", d / f"d{i}.ext"
        ext.write_text("subjectAltName=IP:127.0.0.1,DNS:localhost\n")
        _openssl(
            "req", "-newkey", "rsa:2048", "-nodes", "-subj", f"/CN=drone-{i}", "-keyout", str(key), "-out", str(csr)
        )
        _openssl("x509", "-req", "-in", str(csr), "-CA", str(ca), "-CAkey", str(ca_key), "-CAcreateserial",
                 "-days", "2", "-extfile", str(ext), "-out", str(cert))  # fmt: skip
        made.append((cert, key))
    return ca, made


def _state(drone_id: int, seq: int) -> StateMessage:
    return StateMessage(drone_id=drone_id, seq=seq, t=time.time(), position=np.array([1.0, 2.0, 3.0]),
                        velocity=np.zeros(3), trajectory=np.zeros((1, 3)), trajectory_dt=0.1)  # fmt: skip


def test_mutual_tls_admits_the_swarm_and_shuts_out_a_foreign_certificate(tmp_path: Path) -> None:
    ca, certs = _pki(tmp_path / "swarm")
    rogue_ca, rogue = _pki(tmp_path / "rogue", drones=1)  # a valid-looking certificate from another CA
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
