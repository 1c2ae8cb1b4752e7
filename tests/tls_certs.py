"""Certificates for TLS tests, made with openssl as a team would (see README, Deploying on real drones)."""

from __future__ import annotations

import subprocess
from collections.abc import Sequence
from pathlib import Path

# EC P-256 keys: as good as RSA for Zenoh's rustls and much faster to generate.
_NEW_KEY = ("-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes")


def _openssl(*args: str) -> None:
    subprocess.run(["openssl", *args], check=True, capture_output=True)


def make_pki(d: Path, common_names: Sequence[str], ca_name: str = "swarm-ca") -> tuple[Path, list[tuple[Path, Path]]]:
    """A CA and, per common name, a (certificate, key) for 127.0.0.1 and localhost (subjectAltName,
    which Zenoh verifies); the common name is what Zenoh access control's cert_common_names match."""
    d.mkdir(parents=True, exist_ok=True)
    ca_key, ca = d / "ca-key.pem", d / "ca.pem"
    _openssl(
        "req", "-x509", *_NEW_KEY, "-days", "2", "-subj", f"/CN={ca_name}", "-keyout", str(ca_key), "-out", str(ca)
    )
    ext = d / "san.ext"
    ext.write_text("subjectAltName=IP:127.0.0.1,DNS:localhost\n")
    made = []
    for name in common_names:
        key, csr, cert = d / f"{name}-key.pem", d / f"{name}.csr", d / f"{name}.pem"
        _openssl("req", *_NEW_KEY, "-subj", f"/CN={name}", "-keyout", str(key), "-out", str(csr))
        _openssl("x509", "-req", "-in", str(csr), "-CA", str(ca), "-CAkey", str(ca_key), "-CAcreateserial",
                 "-days", "2", "-extfile", str(ext), "-out", str(cert))  # fmt: skip
        made.append((cert, key))
    return ca, made
