"""Two companions and the simulator as separate processes: each hears the other over Zenoh."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from companion.flight_records import read_flight_log
from companion.scenario import SCENARIO_DIR, load_scenario
from sim_bridge.sil.launcher import SilOptions, companion_config
from tests.procs import start_companion, start_sim, stop

BASE_PORT = 22540
ZENOH_PORT = 22447


@pytest.mark.timeout(90)
def test_two_companions_share_state_over_zenoh(tmp_path: Path) -> None:
    scenario_path = SCENARIO_DIR / "open-field.toml"
    scenario = load_scenario(scenario_path).with_drones(2)
    opt = SilOptions(scenario, scenario_path, "erc", tmp_path, mavlink_base_port=BASE_PORT, zenoh_base_port=ZENOH_PORT)
    sim = start_sim(scenario_path, 2, BASE_PORT)
    companions = []
    try:
        for i in range(2):
            cfg = companion_config(opt, i)
            cfg["flight"]["autostart"] = False  # stay on the ground: this test is about the bus
            companions.append(start_companion(cfg, tmp_path / f"drone-{i}.toml"))
        logs = [tmp_path / "logs" / f"drone-{i}-flight.jsonl" for i in range(2)]
        heard = [False, False]
        end = time.monotonic() + 45.0
        while time.monotonic() < end and not all(heard):
            time.sleep(0.5)
            for i, log in enumerate(logs):
                if log.exists():
                    heard[i] = any(
                        rec.get("neighbours") == [1 - i] for rec in read_flight_log(log) if rec["kind"] == "tick"
                    )
        assert heard == [True, True], "each companion must list the other as its neighbour"
        for c in companions:
            assert c.poll() is None, c.stderr.read() if c.stderr else ""
    finally:
        stop(*companions)
        stop(sim)
    for log in logs:
        records = read_flight_log(log)
        assert records[-1]["kind"] == "shutdown", "the companion must flush its log and close on SIGTERM"
        assert records[-1]["bus"].get("accepted", 0) > 0
        phases = {rec["phase"] for rec in records if rec["kind"] == "phase"}
        assert "wait_start" in phases and "arming" not in phases, "without autostart it must not arm"
