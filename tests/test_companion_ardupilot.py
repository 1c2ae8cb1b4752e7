"""The companion daemon's whole lifecycle with autopilot.dialect = "ardupilot" against `swarm-sim --autopilot ardupilot`.

Both are real processes on real sockets; the companion starts first, as it would on a drone
whose autopilot powers up with it. The simulator boots for 2 s (the companion's first
GUIDED is overwritten by STABILIZE) and refuses arming until its EKF uses GPS at 5 s, so the
companion meets both ArduPilot habits before it flies to the goal line and holds in LOITER.
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from companion.flight_records import read_flight_log
from companion.scenario import SCENARIO_DIR, load_scenario
from sim_bridge.sil.launcher import SilOptions, companion_config
from tests.procs import start_companion, stop
from tests.sim_helpers import start_sim, stop_sim

BASE_PORT = 16640  # below the ephemeral range (32768..), clear of test_sim_ardupilot_vehicle's 16540..16620
ZENOH_PORT = 16447
GOAL_PAST_START_M = 4.0


@pytest.mark.timeout(60)
@pytest.mark.parametrize(("backend", "port"), [("pymavlink", BASE_PORT), ("mavsdk", BASE_PORT + 20)])
def test_companion_flies_ardupilot_guided_to_the_goal_and_loiters(tmp_path: Path, backend: str, port: int) -> None:
    scenario_path = SCENARIO_DIR / "open-field.toml"
    scenario = load_scenario(scenario_path).with_drones(1)
    start_x = float(scenario.start_positions()[0][0])
    opt = SilOptions(scenario, scenario_path, "erc", tmp_path, mavlink_base_port=port, zenoh_base_port=ZENOH_PORT)
    cfg = companion_config(opt, 0, autostart=True)
    cfg["autopilot"]["dialect"] = "ardupilot"
    cfg["autopilot"]["backend"] = backend
    cfg["mission"]["goal_line"] = start_x + GOAL_PAST_START_M  # a short leg: this test is about the lifecycle
    companion = start_companion(cfg, tmp_path / "drone-0.toml")
    log = tmp_path / "logs" / "drone-0-flight.jsonl"
    sim = None
    try:
        up = time.monotonic() + 20.0
        while not log.exists():  # the daemon is up and listening: now boot the autopilot under it
            assert time.monotonic() < up and companion.poll() is None, "the companion did not start"
            time.sleep(0.1)
        sim = start_sim(
            tmp_path, scenario_path, 1, port, "--autopilot", "ardupilot",
            "--param", "SIM_BOOT_TIME=2", "--param", "SIM_EKF_GPS_TIME=5",
        )  # fmt: skip
        end = time.monotonic() + 45.0
        while time.monotonic() < end and not any(
            r.get("phase") == "done" for r in read_flight_log(log) if r["kind"] == "phase"
        ):
            assert companion.poll() is None, companion.stderr.read() if companion.stderr else ""
            time.sleep(0.5)
        time.sleep(2.0)  # holding after the goal
    finally:
        stop(companion)
        if sim is not None:
            stop_sim(sim)
    recs = read_flight_log(log)
    phases = [r["phase"] for r in recs if r["kind"] == "phase"]
    assert phases == ["wait_healthy", "arming", "taking_off", "priming", "entering_offboard", "assembling", "mission", "at_goal",
                      "done"], phases  # fmt: skip
    refusals = [r for r in recs if r["kind"] == "command" and r["what"] == "arm"]
    assert refusals and all("FAILED" in r["result"] or "DENIED" in r["result"] for r in refusals), "PreArm refuses"
    sim_log = (tmp_path / "sim-stderr.log").read_text()
    assert "initialised -> stabilize" in sim_log, "the companion's first GUIDED must have been overwritten at boot"
    assert "PreArm: Need Position Estimate" in sim_log

    ticks = [r for r in recs if r["kind"] == "tick"]
    mission = [t for t in ticks if t["phase"] == "mission"]
    assert mission and all(t["mode"] == "guided" and t["armed"] for t in mission)
    assert all(abs(t["p"][2] - cfg["mission"]["altitude"]) < 0.6 for t in mission), "flies at the mission altitude"
    done = [t for t in ticks if t["phase"] == "done"]
    assert len(done) >= 15 and all(t["mode"] == "loiter" and t["armed"] for t in done), "holds in LOITER"
    assert done[0]["p"][0] >= cfg["mission"]["goal_line"]
    assert max(abs(t["p"][0] - done[-1]["p"][0]) for t in done[-10:]) < 0.3, "LOITER holds position"
    assert recs[-1]["kind"] == "shutdown"
