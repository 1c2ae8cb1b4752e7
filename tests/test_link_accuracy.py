"""What swarm-sim reports at a positioning grade, read by both link backends over real UDP.

The vehicle reports its estimate (truth + the grade's correlated error) and the accuracy PX4 v1.16
reports at that grade (ODOMETRY's covariance, ESTIMATOR_STATUS, GPS_RAW_INT h_acc); its truth log
keeps the truth. The link turns the accuracy into `VehicleState.position_sigma`.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from companion.link.factory import open_link
from sim_bridge.sim.estimate import GRADES
from tests.sim_helpers import Client, start_sim, stop_sim
from tests.test_companion_link import ORIGIN, SCENARIO, truth_at, wait_state


@pytest.mark.timeout(40)
@pytest.mark.parametrize(("backend", "base"), [("pymavlink", 21640), ("mavsdk", 21660)])
def test_the_link_knows_the_estimates_sigma_and_the_estimate_is_not_the_truth(
    tmp_path: Path, backend: str, base: int
) -> None:
    grade = GRADES["gps-stock"]
    scenario, truth_log = tmp_path / "s.toml", tmp_path / "truth.csv"
    scenario.write_text(SCENARIO)  # declares "ideal": the flag overrides it
    sim = start_sim(tmp_path, scenario, 2, base, "--truth-log", str(truth_log), "--positioning", "gps-stock")
    link = open_link(f"udpin:127.0.0.1:{base + 1}", "px4", backend, 2, ORIGIN)
    try:
        s = wait_state(link, "a fix and a sigma", lambda s: s.has_position and s.position_sigma is not None, 15.0)
        assert s.position_sigma == pytest.approx(grade.reported.sigma_h, rel=1e-3)  # float32 variance
        errors = []
        for _ in range(6):  # 3 s on the ground, standing still by the truth
            time.sleep(0.5)
            s, at = link.state(), time.time()
            truth = truth_at(truth_log, at)
            assert s.position is not None
            errors.append(s.position[:2] - [truth["x"], truth["y"]])
        err = np.array(errors)
        size = np.linalg.norm(err, axis=1)
        assert np.all(size < 1.5) and np.mean(size) > 0.01, f"estimate error {size} at gps-stock"
        assert np.all(np.linalg.norm(np.diff(err, axis=0), axis=1) < 0.3), "correlated: no jumps between 0.5 s"
        assert link.counters().rejected == 0
    finally:
        link.close()
        stop_sim(sim)
    assert "positioning grade gps-stock" in (tmp_path / "sim-stderr.log").read_text()


@pytest.mark.timeout(30)
def test_px4s_accuracy_messages_at_the_grade(tmp_path: Path) -> None:
    """The messages PX4 v1.16 sends on its onboard link with the estimate's accuracy, at their rates."""
    scenario = tmp_path / "s.toml"
    scenario.write_text(SCENARIO)
    sim = start_sim(tmp_path, scenario, 2, 21680, "--positioning", "gps")
    client = Client(21681, 2)  # its connection, read here message by message
    conn = client.conn
    acc = GRADES["gps"].reported
    try:
        latest, counts = {}, Counter[str]()
        conn.recv_match(type="ODOMETRY", blocking=True, timeout=5.0)
        end = time.monotonic() + 2.2
        while (left := end - time.monotonic()) > 0:
            m = conn.recv_match(blocking=True, timeout=left)
            if m is not None and m.get_srcSystem() == 2:
                latest[m.get_type()] = m
                counts[m.get_type()] += 1
        odo, es, gps = latest["ODOMETRY"], latest["ESTIMATOR_STATUS"], latest["GPS_RAW_INT"]
        assert (odo.frame_id, odo.estimator_type) == (1, 8)  # MAV_FRAME_LOCAL_NED, MAV_ESTIMATOR_TYPE_AUTOPILOT
        cov = odo.pose_covariance
        assert cov[0] == pytest.approx(acc.sigma_h**2, rel=1e-5) and cov[6] == pytest.approx(acc.sigma_h**2, rel=1e-5)
        assert math.isnan(cov[1]) and odo.velocity_covariance[0] == pytest.approx(acc.sigma_vel**2, rel=1e-5)
        assert es.pos_horiz_accuracy == pytest.approx(math.sqrt(2.0) * acc.sigma_h, rel=1e-5)
        assert (gps.h_acc, gps.v_acc, gps.vel_acc) == (900, 1780, 400)  # what PX4 SIH's receiver says
        lp = latest["LOCAL_POSITION_NED"]
        assert [odo.x, odo.y] == pytest.approx([lp.x, lp.y], abs=0.05)  # the same estimate
        assert 25 <= counts["ODOMETRY"] / 2.2 <= 35 and counts["ESTIMATOR_STATUS"] in (2, 3)
    finally:
        client.close()
        stop_sim(sim)
