"""Starting the real simulator and companions as separate processes for tests, and always stopping them."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import tomli_w

# the phases a started companion goes through into its mission, in order (companion.flight.lifecycle)
WAY_IN = ("wait_healthy", "arming", "taking_off", "priming", "entering_offboard", "assembling", "mission")


def start_sim(scenario: Path, vehicles: int, base_port: int, truth_log: Path | None = None) -> subprocess.Popen:
    args = [sys.executable, "-m", "sim_bridge.sim.main", "--vehicles", str(vehicles), "--scenario", str(scenario),
            "--base-port", str(base_port)]  # fmt: skip
    if truth_log is not None:
        args += ["--truth-log", str(truth_log)]
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    line = proc.stdout.readline()
    if not line.startswith("swarm-sim ready"):
        proc.kill()
        raise AssertionError(f"simulator not ready: {line!r} {proc.stderr.read() if proc.stderr else ''}")
    return proc


def start_companion(config: dict, path: Path) -> subprocess.Popen:
    path.write_text(tomli_w.dumps(config))
    return subprocess.Popen(
        [sys.executable, "-m", "companion.daemon.main", "--config", str(path)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )


def stop(*procs: subprocess.Popen) -> None:
    for p in procs:
        if p.poll() is None:
            p.terminate()
    end = time.monotonic() + 10.0
    for p in procs:
        try:
            p.wait(timeout=max(0.1, end - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
