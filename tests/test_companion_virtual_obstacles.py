"""Rehearsing a narrow passage in an open field: the walls exist only in the companion's virtual obstacle file.

The simulator flies an empty world; the companion ignores the autopilot's range sensor
(`obstacles.autopilot = false`) and sees the shipped virtual copy of thesis-passage-1's
walls instead. It must thread the 1 m gap as if the walls were there.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest

from companion.geometry import distance_to_edges, inside_any, polygon_edges
from companion.scenario import SCENARIO_DIR, load_scenario
from sim_bridge.scoring.truth import read_truth
from sim_bridge.sil.launcher import SilOptions, companion_config
from tests.procs import start_companion, stop
from tests.sim_helpers import start_sim

BASE, ZENOH = 10540, 10447  # below the ephemeral range (32768..)
WALLS = Path(__file__).resolve().parents[1] / "configs" / "field" / "obstacles" / "thesis-passage-1-enu.toml"


@pytest.mark.timeout(120)
def test_virtual_walls_are_flown_around_in_an_empty_world(tmp_path: Path) -> None:
    passage = load_scenario(SCENARIO_DIR / "thesis-passage-1.toml").with_drones(1)
    text = (SCENARIO_DIR / "thesis-passage-1.toml").read_text()
    empty = tmp_path / "empty.toml"  # the same mission and start, no obstacles at all
    empty.write_text(text[: text.index("[[obstacles]]")].replace("drones = 5", "drones = 1"))
    assert not load_scenario(empty).obstacles
    opt = SilOptions(passage, empty, "prc", tmp_path, mavlink_base_port=BASE, zenoh_base_port=ZENOH)
    cfg = companion_config(opt, 0, autostart=True)
    cfg["obstacles"] = {"autopilot": False, "virtual_file": str(WALLS)}
    sim = start_sim(tmp_path, empty, 1, BASE, "--truth-log", str(tmp_path / "truth.csv"))
    companion = start_companion(cfg, tmp_path / "drone-0.toml")
    log = tmp_path / "logs" / "drone-0-flight.jsonl"
    try:
        end = time.monotonic() + 100.0
        done = False
        while time.monotonic() < end and not done:
            time.sleep(0.5)
            assert companion.poll() is None, companion.stderr.read() if companion.stderr else ""
            done = log.exists() and '"phase": "done"' in log.read_text()
    finally:
        stop(companion, sim)
    assert done, "the drone did not reach the goal line"
    track = read_truth(tmp_path / "truth.csv", 1)
    xy = track.position[:, 0, :2]
    walls = passage.polygons()
    clearance = distance_to_edges(xy, polygon_edges(walls))
    flying = track.position[:, 0, 2] > 1.0
    assert not inside_any(xy[flying], walls).any()
    assert clearance[flying].min() > passage.vehicle.radius, f"came within {clearance[flying].min():.2f} m of a wall"
    ticks = [json.loads(line) for line in log.read_text().splitlines() if '"kind": "tick"' in line]
    assert max(t["points"] for t in ticks) > 10  # it did see the virtual walls
    assert xy[:, 0].max() >= passage.mission.goal_line
    assert np.ptp(xy[(xy[:, 0] > 10.0) & (xy[:, 0] < 15.0), 1]) < 0.5  # single file through the 1 m gap
