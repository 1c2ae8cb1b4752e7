"""The swarm's Zenoh router as a real separate process for tests, as a team runs it, and bare clients of it."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import zenoh

from companion.bus.zenoh_bus import build_config


def start_router(*args: str) -> subprocess.Popen:
    """`python -m companion.bus.router ARGS`, returned once it printed its ready line."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "companion.bus.router", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout is not None
    line = proc.stdout.readline()  # "" if it exited: then stderr says why
    if not line.startswith("swarm router ready: listening on "):
        proc.kill()
        _, err = proc.communicate(timeout=10)
        raise AssertionError(f"router not ready: {line!r} {err}")
    return proc


def stop_router(proc: subprocess.Popen, timeout: float = 10.0) -> int:
    """SIGTERM, then its exit code (killed if it does not exit in `timeout` s)."""
    if proc.poll() is None:
        proc.terminate()
    try:
        return proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        raise


def raw_client(endpoint: str, tls: tuple[Path, Path | None, Path | None] | None = None) -> zenoh.Session:
    """A bare Zenoh client (no SwarmBus checks) that can put anything on any key; `tls` (CA, certificate, key)."""
    files = None if tls is None else tuple(None if p is None else str(p) for p in tls)
    return zenoh.open(build_config([], [endpoint], mode="client", tls=files))  # type: ignore[arg-type]
