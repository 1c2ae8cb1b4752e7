"""Ctrl-C during a SIL flight: every process the launcher started stops, vehicles are left in hold, logs are kept."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sim_bridge.scoring.truth import read_truth


def _in_mission(log: Path) -> bool:
    return log.exists() and '"phase": "mission"' in log.read_text()


@pytest.mark.timeout(120)
def test_ctrl_c_stops_everything_and_leaves_vehicles_safe(tmp_path: Path) -> None:
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "sim_bridge.sil.cli", "run", "open-field", "--drones", "3", "--out", str(out),
         "--mavlink-base-port", "28540", "--zenoh-base-port", "28447"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        logs = [out / "logs" / f"drone-{i}-flight.jsonl" for i in range(3)]
        end = time.monotonic() + 60.0
        while time.monotonic() < end and not all(_in_mission(log) for log in logs):
            time.sleep(0.5)
        assert all(_in_mission(log) for log in logs), "the drones never started their mission"
        time.sleep(2.0)
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["outcome"] == "interrupted" and metrics["success"] is False
    leftover = subprocess.run(["pgrep", "-f", str(out)], capture_output=True, text=True)
    assert leftover.stdout.strip() == "", f"orphans: {leftover.stdout}"
    for log in logs:
        records = [json.loads(line) for line in log.read_text().splitlines()]
        assert records[-1]["kind"] == "shutdown"
        assert any(
            r["kind"] == "command" and r["what"] == "hold on shutdown" and r["result"] == "ACCEPTED" for r in records
        )
    track = read_truth(out / "truth.csv", 3)
    assert (track.mode[-1] == "hold").all(), f"vehicles must be left in hold, not {track.mode[-1]}"
    assert (track.position[-1, :, 2] > 4.0).all(), "holding in the air, not dropped"
