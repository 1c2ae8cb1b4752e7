"""The companion places each vehicle in the shared frame, although every autopilot has its own local origin."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from companion.frames import GeoOrigin
from companion.link import px4
from companion.link.mavlink_link import MavlinkLink
from tests.procs import start_sim, stop

BASE_PORT = 21540
STARTS = [(-3.0, 2.0), (4.0, -1.5)]

SCENARIO = f"""
name = "two-apart"
[origin]
lat_deg = -33.86
lon_deg = 151.21
alt_m = 40.0
[mission]
direction = [0.0, 1.0]
speed = 1.0
altitude = 5.0
goal_line = 30.0
[swarm]
drones = 2
start_positions = {[list(s) for s in STARTS]}
"""


@pytest.mark.timeout(60)
def test_two_vehicles_local_zero_shared_frame_true(tmp_path: Path) -> None:
    scenario = tmp_path / "two.toml"
    scenario.write_text(SCENARIO)
    sim = start_sim(scenario, 2, BASE_PORT)
    links = [
        MavlinkLink(f"udpin:127.0.0.1:{BASE_PORT + i}", source_system=i + 1, dialect=px4.DIALECT) for i in range(2)
    ]
    try:
        origin = GeoOrigin(-33.86, 151.21, 40.0)
        end = time.monotonic() + 10.0
        while time.monotonic() < end:
            tels = [link.telemetry() for link in links]
            if all(t.has_position and np.all(np.isfinite(t.local_ned)) for t in tels):
                break
            time.sleep(0.1)
        for i, (link, start) in enumerate(zip(links, STARTS, strict=True)):
            tel = link.telemetry()
            assert link.target_system == i + 1
            assert np.linalg.norm(tel.local_ned) < 0.05, f"vehicle {i} local position {tel.local_ned}"
            placed = tel.position_enu(origin)
            assert np.linalg.norm(placed[:2] - np.array(start)) < 0.1, f"vehicle {i} placed at {placed}"
            assert abs(placed[2]) < 0.1
    finally:
        for link in links:
            link.close()
        stop(sim)
