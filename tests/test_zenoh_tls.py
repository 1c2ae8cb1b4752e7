"""The swarm bus over mutual TLS: certificates from one CA, made here with openssl, as a team would."""

from __future__ import annotations

import subprocess
import time
from pathlib import Path

import numpy as np

from companion.bus.wire import StateMessage
from companion.bus.zenoh_bus import SwarmBus

PORTS = (38447, 38448)


def _openssl(*args: str) -> None:
    subprocess.run(["openssl", *args], check=True, capture_output=True)


def _pki(d: Path) -> tuple[Path, list[tuple[Path, Path]]]:
    """A CA and one certificate per drone for 127.0.0.1 (subjectAltName, as Zenoh verifies it)."""
    ca_key, ca = d / "ca-key.pem", d / "ca.pem"
    _openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "2", "-subj", "/CN=swarm-ca",
             "-keyout", str(ca_key), "-out", str(ca))  # fmt: skip
    drones = []
    for i in range(2):
        key, csr, cert, ext = d / f"d{i}-key.pem", d / f"d{i}.csr", d / f"d{i}.pem", d / f"d{i}.ext"
        ext.write_text("subjectAltName=IP:127.0.0.1,DNS:localhost\n")
        _openssl(
            "req", "-newkey", "rsa:2048", "-nodes", "-subj", f"/CN=drone-{i}", "-keyout", str(key), "-out", str(csr)
        )
        _openssl("x509", "-req", "-in", str(csr), "-CA", str(ca), "-CAkey", str(ca_key), "-CAcreateserial",
                 "-days", "2", "-extfile", str(ext), "-out", str(cert))  # fmt: skip
        drones.append((cert, key))
    return ca, drones


def test_two_drones_share_state_over_mutual_tls(tmp_path: Path) -> None:
    ca, certs = _pki(tmp_path)
    eps = [f"tls/127.0.0.1:{p}" for p in PORTS]
    buses = [
        SwarmBus("tls-test", i, [eps[i]], [eps[1 - i]], tls=(str(ca), str(certs[i][0]), str(certs[i][1])))
        for i in range(2)
    ]
    try:
        heard: list[int] = []
        end = time.monotonic() + 10.0
        seq = 0
        while time.monotonic() < end and not heard:
            seq += 1
            buses[0].publish(
                StateMessage(
                    drone_id=0,
                    seq=seq,
                    t=time.time(),
                    position=np.array([1.0, 2.0, 3.0]),
                    velocity=np.zeros(3),
                    mode="formation",
                    kappa=1.0,
                    health=0,
                    trajectory=np.zeros((1, 3)),
                    trajectory_dt=0.1,
                )  # fmt: skip
            )
            time.sleep(0.1)
            heard = [n.drone_id for n in buses[1].neighbours(time.monotonic(), 2.0)]
        assert heard == [0], "drone 1 must hear drone 0 over the TLS link"
    finally:
        for b in buses:
            b.close()
