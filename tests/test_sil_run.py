"""The main job: `swarm-sil run` flies 5 drones through the default scenario as separate processes (PRC);
and a blind controller through it, kept from collisions by the safety filter.

ERC, the baseline, flies as separate processes in test_companion_processes, test_companion_failsafes,
test_companion_ardupilot and test_swarm_ctl (its own 5-drone SIL flight here cost a minute of the
suite's budget)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from companion.scenario import SCENARIO_DIR
from sim_bridge.scoring.truth import read_truth


@pytest.mark.timeout(400)
def test_default_scenario_five_drones_succeeds(tmp_path: Path) -> None:
    out = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-m", "sim_bridge.sil.cli", "run", "--out", str(out),
         "--mavlink-base-port", "23540", "--zenoh-base-port", "23447"],
        capture_output=True, text=True, timeout=380,
    )  # fmt: skip
    metrics = json.loads((out / "metrics.json").read_text())
    assert proc.returncode == 0, f"{metrics}\n{proc.stdout}\n{proc.stderr}"
    assert metrics["scenario"] == "thesis-passage-1" and metrics["drones"] == 5
    assert metrics["controller"] == "prc"
    assert metrics["success"] is True and metrics["collisions"] == 0
    assert metrics["min_separation_m"] >= 0.4 and metrics["min_obstacle_clearance_m"] >= 0.0
    # flown at the grade the scenario declares (its 1 m gaps assume RTK), and said so
    assert metrics["positioning"] == "rtk" and "positioning rtk" in proc.stdout
    # started as swarm-ctl start would: once all five waited for it, every drone acknowledged it
    assert sorted(metrics["start"]["acks"]) == ["0", "1", "2", "3", "4"]
    assert all(a["accepted"] for a in metrics["start"]["acks"].values())
    for key in ("mean_order", "mean_speed_mps", "mean_formation_error_m", "acceleration_cost", "travel_time_s"):
        assert isinstance(metrics[key], float), key
    # the ground truth agrees: every drone really crossed x = 22, flying in offboard
    track = read_truth(out / "truth.csv", 5)
    assert (track.position[-1, :, 0] >= 22.0).all() or (track.position[:, :, 0].max(axis=0) >= 22.0).all()
    assert (track.mode == "offboard").any(axis=0).all(), "every drone must have flown in offboard"
    # the companions' flight logs show the controller reconfigured in the narrow part
    ticks = [
        json.loads(line)
        for i in range(5)
        for line in (out / "logs" / f"drone-{i}-flight.jsonl").read_text().splitlines()
        if '"tick"' in line
    ]
    assert any(t["ctl_mode"] == "tailgating" for t in ticks)
    assert any(t["phase"] == "mission" and t["kappa"] is not None and 0.0 < t["kappa"] < 1.0 for t in ticks)
    # progress while it flew: sim time, the controllers' modes (over the bus), the worst separation so far
    progress = [line for line in proc.stdout.splitlines() if line.startswith("t ") and "min separation" in line]
    assert any("formation" in line for line in progress), proc.stdout
    # the flight report: every plot a non-empty PNG, each shown by index.html
    from sim_bridge.scoring.report import PLOTS

    report = out / metrics["report"]
    page = report.read_text()
    for name in PLOTS:
        assert (report.parent / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and f'src="{name}"' in page, name
    assert "mean_formation_error_m" in page and "positioning rtk" in page
    # no process the launcher started is left running
    leftover = subprocess.run(["pgrep", "-f", str(out)], capture_output=True, text=True)
    assert leftover.stdout.strip() == "", f"orphans: {leftover.stdout}"


@pytest.mark.timeout(300)
def test_a_blind_controller_is_kept_from_collisions_by_the_safety_filter(tmp_path: Path) -> None:
    """`straight` flies u_ref and ignores neighbours and walls (in-process it hits the walls of this passage);
    in the SIL each companion's safety filter keeps the bodies apart and off the walls."""
    out = tmp_path / "run"
    scenario = tmp_path / "passage-1-to-the-narrow-end.toml"  # the goal just past the 1 m part (test time)
    scenario.write_text(
        (SCENARIO_DIR / "thesis-passage-1.toml").read_text().replace("goal_line = 22.0", "goal_line = 16.0")
    )
    proc = subprocess.run(
        [sys.executable, "-m", "sim_bridge.sil.cli", "run", str(scenario), "--out", str(out), "--controller", "straight",
         "--mavlink-base-port", "18540", "--zenoh-base-port", "18447"],
        capture_output=True, text=True, timeout=280,
    )  # fmt: skip
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["collisions"] == 0, f"{metrics}\n{proc.stdout}\n{proc.stderr}"
    assert metrics["min_separation_m"] >= 0.4 and metrics["min_obstacle_clearance_m"] >= 0.0
    kept = metrics["safety_filter"]
    assert kept["barriers"].get("obstacle", 0) > 0 and all(n > 0 for n in kept["per_drone"]), kept
    track = read_truth(out / "truth.csv", 5)
    assert (track.position[:, :, 0].max(axis=0) > 10.0).all()  # they flew into the passage, not hovered outside
