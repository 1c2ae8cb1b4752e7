"""The companion with `autopilot.backend = "mavsdk"`: real swarm-sim and companion processes, real sockets.

One drone of the open-field scenario flies to the goal line and holds; in a second flight a
pilot (a separate pymavlink client on the vehicle's port) switches to hold mid-mission and
the MAVSDK-backed companion must stop streaming at once. "No stream behind the daemon's
back" is checked on the simulator's own counter: every setpoint it received is one the
flight log says the daemon sent.
"""

from __future__ import annotations

import csv
import re
import socket
import time
from pathlib import Path

import pytest

from companion.errors import UserError
from companion.flight_records import read_flight_log
from companion.frames import GeoOrigin
from companion.link import px4
from companion.link.mavsdk_link import MavsdkLink, mavsdk_url
from companion.scenario import SCENARIO_DIR, load_scenario
from sim_bridge.sil.launcher import SilOptions, companion_config
from tests.procs import WAY_IN, start_companion, stop
from tests.sim_helpers import mav, mavutil, start_sim, stop_sim

BASE_GOAL, ZENOH_GOAL = 17540, 17447  # below the ephemeral range (32768..)
BASE_PILOT, ZENOH_PILOT = 17560, 17448
SCENARIO = SCENARIO_DIR / "open-field.toml"
TICK_S = 0.1  # the companion's controller.rate_hz is 10
ORIGIN = GeoOrigin(47.397742, 8.545594, 488.0)


def truth(path: Path) -> list[dict]:
    with path.open() as f:
        return [{**r, "t": float(r["t"]), "x": float(r["x"])} for r in csv.DictReader(f) if r["id"] == "0"]


def phases(recs: list[dict]) -> list[str]:
    return [r["phase"] for r in recs if r["kind"] == "phase"]


def sim_setpoints(stderr_log: Path) -> int:
    """The simulator's exit summary: how many offboard setpoints it received in all."""
    m = re.search(r"swarm-sim: stopped \((.*)\)", stderr_log.read_text())
    assert m, f"no exit summary in {stderr_log.read_text()[-500:]}"
    counts = dict(item.rsplit(" ", 1) for item in m[1].split(", ")) if m[1] != "no traffic" else {}
    return int(counts.get("setpoints", 0))


def fly(tmp_path: Path, base: int, zenoh: int):
    """Start swarm-sim (1 vehicle, truth log) and one MAVSDK-backed companion; returns (sim, companion, log)."""
    scenario = load_scenario(SCENARIO).with_drones(1)
    opt = SilOptions(scenario, SCENARIO, "erc", tmp_path, mavlink_base_port=base, zenoh_base_port=zenoh)
    sim = start_sim(tmp_path, SCENARIO, 1, base, "--truth-log", str(tmp_path / "truth.csv"))
    cfg = companion_config(opt, 0, autostart=True)
    cfg["autopilot"]["backend"] = "mavsdk"
    companion = start_companion(cfg, tmp_path / "drone-0.toml")
    return sim, companion, tmp_path / "logs" / "drone-0-flight.jsonl"


def wait_for(what: str, seconds: float, pred, companion) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        if pred():
            return
        assert companion.poll() is None, f"companion exited: {companion.stderr.read()}"
        time.sleep(0.1)
    raise AssertionError(f"timed out after {seconds:g} s waiting for {what}")


def streamed(recs: list[dict]) -> list[dict]:
    """The ticks in which the daemon called send_velocity."""
    return [r for r in recs if r["kind"] == "tick" and r.get("cmd") is not None]


@pytest.mark.timeout(90)
def test_mavsdk_companion_flies_to_the_goal_line_and_holds(tmp_path: Path) -> None:
    sim, companion, log = fly(tmp_path, BASE_GOAL, ZENOH_GOAL)
    try:
        wait_for("phase done", 70.0, lambda: "done" in phases(read_flight_log(log)), companion)
        time.sleep(1.0)  # a second in hold, and the truth log flushed
    finally:
        stop(companion)
        stop_sim(sim)
    recs = read_flight_log(log)
    seen = phases(recs)
    for p in (*WAY_IN, "at_goal", "done"):
        assert p in seen, f"phase {p} missing: {seen}"
    assert "overridden" not in seen and "link_lost" not in seen, seen
    goal = load_scenario(SCENARIO).mission.goal_line
    last = truth(tmp_path / "truth.csv")[-1]
    assert last["x"] >= goal, f"vehicle at x = {last['x']:.2f} m, goal line {goal} m"
    assert last["mode"] == "hold" and last["armed"] == "1", last
    assert recs[-1]["kind"] == "shutdown", "the companion must close its log on SIGTERM"
    assert sim_setpoints(tmp_path / "sim-stderr.log") == len(streamed(recs)), "one setpoint per send_velocity"


@pytest.mark.timeout(90)
def test_pilot_hold_mid_mission_stops_the_mavsdk_stream_within_one_tick(tmp_path: Path) -> None:
    sim, companion, log = fly(tmp_path, BASE_PILOT, ZENOH_PILOT)
    pilot = mavutil.mavlink_connection(
        f"udpout:127.0.0.1:{BASE_PILOT + px4.VEHICLE_PORT_OFFSET}", source_system=255, source_component=190
    )
    try:
        wait_for(
            "3 s of mission",
            45.0,
            lambda: sum(r.get("phase") == "mission" for r in read_flight_log(log)) >= 30,
            companion,
        )
        ack = None
        for _ in range(3):  # as a ground station: resend until the COMMAND_ACK comes back
            pilot.mav.command_long_send(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, *px4.set_mode_params("hold"), 0, 0, 0, 0)
            ack = pilot.recv_match(type="COMMAND_ACK", blocking=True, timeout=1.0)
            if ack is not None and ack.command == mav.MAV_CMD_DO_SET_MODE:
                break
        assert ack is not None and ack.result == mav.MAV_RESULT_ACCEPTED, f"pilot's hold not accepted: {ack}"
        switched = time.time()
        wait_for("phase overridden", 2.0, lambda: "overridden" in phases(read_flight_log(log)), companion)
        time.sleep(3.5)  # the vehicle must stay in hold, with no setpoints from anywhere
    finally:
        pilot.close()
        stop(companion)
        stop_sim(sim)
    recs = read_flight_log(log)
    rows = truth(tmp_path / "truth.csv")
    hold_at = next(r["t"] for r in rows if r["t"] >= switched - 0.1 and r["mode"] == "hold")
    after = [r for r in rows if r["t"] >= hold_at]
    assert after[-1]["t"] - hold_at >= 3.0 and all(r["mode"] == "hold" for r in after), "left hold after the pilot"
    last_sent = streamed(recs)[-1]["t"]
    assert last_sent <= hold_at + TICK_S + 0.06, f"streamed {last_sent - hold_at:.3f} s after the switch to hold"
    assert "mission" in phases(recs) and phases(recs)[-1] == "overridden", phases(recs)
    assert sim_setpoints(tmp_path / "sim-stderr.log") == len(streamed(recs)), "setpoints sent behind the daemon"


def test_pymavlink_urls_become_mavsdk_urls() -> None:
    assert mavsdk_url("udpin:0.0.0.0:14540") == "udpin://0.0.0.0:14540"
    assert mavsdk_url("udp:127.0.0.1:14541") == "udpin://127.0.0.1:14541"
    assert mavsdk_url("udpout:192.168.1.10:14550") == "udpout://192.168.1.10:14550"
    assert mavsdk_url("tcp:127.0.0.1:5760") == "tcpout://127.0.0.1:5760"
    assert mavsdk_url("tcpin:0.0.0.0:5760") == "tcpin://0.0.0.0:5760"
    assert mavsdk_url("/dev/ttyAMA0", baud=921600) == "serial:///dev/ttyAMA0:921600"
    assert mavsdk_url("/dev/ttyACM0,57600") == "serial:///dev/ttyACM0:57600"
    assert mavsdk_url("udpin://0.0.0.0:14540") == "udpin://0.0.0.0:14540"


@pytest.mark.parametrize(
    "url",
    ["udpin:0.0.0.0", "udpin:0.0.0.0:99999", "bogus:1.2.3.4:5", "ftp://host:21", "tcp:no-such-host.invalid:5760"],
)
def test_malformed_url_is_a_user_error_naming_autopilot_url(url: str) -> None:
    with pytest.raises(UserError, match=r"^autopilot\.url "):
        MavsdkLink(url, 1, px4.DIALECT, ORIGIN)


def test_unopenable_url_is_a_user_error_naming_autopilot_url() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as busy:
        busy.bind(("127.0.0.1", 0))
        port = busy.getsockname()[1]
        for url in (f"udpin:127.0.0.1:{port}", "udpin:192.0.2.1:14540", "udpout:no-such-host.invalid:14550"):
            with pytest.raises(UserError, match=r"^autopilot\.url .*MAVSDK cannot open"):
                MavsdkLink(url, 1, px4.DIALECT, ORIGIN)
