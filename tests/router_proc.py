"""The swarm's Zenoh router as a real separate process for tests, as a team runs it."""

from __future__ import annotations

import subprocess
import sys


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
