"""Each simulated PX4 has its own local origin (its start point); GLOBAL_POSITION_INT is shared."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest

from companion.frames import GeoOrigin
from tests.sim_helpers import Client, start_sim, stop_sim, wait_first_heartbeat

BASE = 26540
STARTS = [(-7.0, 3.0), (12.5, -4.0)]
ORIGIN = (46.5, 6.6, 420.0)

SCENARIO = f"""
name = "two-apart"
[origin]
lat_deg = {ORIGIN[0]}
lon_deg = {ORIGIN[1]}
alt_m = {ORIGIN[2]}
[mission]
direction = [1.0, 0.0]
speed = 1.0
altitude = 3.0
goal_line = 20.0
[swarm]
drones = 2
start_positions = [[{STARTS[0][0]}, {STARTS[0][1]}], [{STARTS[1][0]}, {STARTS[1][1]}]]
[positioning]
grade = "ideal"  # exact positions: the frames are under test
"""


@pytest.mark.timeout(40)
def test_local_origins_differ_global_positions_agree(tmp_path):
    path = tmp_path / "two.toml"
    path.write_text(SCENARIO)
    truth = tmp_path / "truth.csv"
    proc = start_sim(tmp_path, path, 2, BASE, "--truth-log", str(truth))
    clients = [Client(BASE, 1), Client(BASE + 1, 2)]
    try:
        geo = GeoOrigin(*ORIGIN)
        for c, start in zip(clients, STARTS, strict=True):
            wait_first_heartbeat(c)
            c.pump(0.6)
            c.wait_for(
                "positions", lambda c=c: "LOCAL_POSITION_NED" in c.latest and "GLOBAL_POSITION_INT" in c.latest, 3.0
            )
            lp, gp = c.msg("LOCAL_POSITION_NED"), c.msg("GLOBAL_POSITION_INT")
            assert math.hypot(lp.x, lp.y) < 0.05 and abs(lp.z) < 0.05, lp
            enu = geo.to_enu(gp.lat * 1e-7, gp.lon * 1e-7, gp.alt * 1e-3)
            assert np.linalg.norm(enu[:2] - np.array(start)) < 0.1, (enu, start)
            assert abs(enu[2]) < 0.01 and gp.relative_alt == 0
    finally:
        for c in clients:
            c.close()
        assert stop_sim(proc) == 0  # SIGTERM: clean exit, log flushed

    with truth.open(newline="") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == ["t", "id", "x", "y", "z", "vx", "vy", "vz", "mode", "armed"]
    for i, start in enumerate(STARTS):
        mine = [r for r in rows if r["id"] == str(i)]  # vehicle index, 0-based (system id i + 1)
        assert len(mine) >= 10
        last = mine[-1]
        assert abs(float(last["x"]) - start[0]) < 1e-3 and abs(float(last["y"]) - start[1]) < 1e-3
        assert last["mode"] == "hold" and last["armed"] == "0"
    ts = sorted({float(r["t"]) for r in rows})
    assert 0.03 < float(np.median(np.diff(ts))) < 0.07  # 20 Hz
