"""Each of the companion's failsafes fires as described, against the simulator over real sockets.

One simulator, one vehicle per case, each companion its own swarm (the neighbour case is
a pair), all flying at once so the whole table costs one flight:
- geofence left -> hold; battery below the floor -> land; a controller that keeps failing
  -> braking, then hold; the only neighbour gone -> hold;
- a pilot switching to hold -> hands off at once, never offboard again;
- the autopilot silent for longer than the heartbeat timeout (its simulator, a process of its
  own, is stopped with SIGSTOP for a while) -> link_lost, no commands, and once it is back only
  wait_start (a fresh start is needed).
"""

from __future__ import annotations

import os
import signal
import socket
import time
from pathlib import Path

import numpy as np
import pytest

from companion.flight_records import read_flight_log
from companion.link import px4
from companion.scenario import SCENARIO_DIR, load_scenario
from sim_bridge.sil.launcher import SilOptions, companion_config
from tests.procs import start_companion, stop
from tests.sim_helpers import mav, mavutil, start_sim

BASE, ZENOH = 29540, 29447  # below the ephemeral range (32768..)
SCENARIO = SCENARIO_DIR / "open-field.toml"
CASES = ["geofence", "battery", "controller", "pair-a", "pair-b", "pilot"]
SILENCE_S = 5.0  # the link case's autopilot stays silent this long (heartbeat timeout: 3 s)


def phases(recs: list[dict]) -> list[str]:
    return [r["phase"] for r in recs if r["kind"] == "phase"]


def _config(opt: SilOptions, i: int, case: str) -> dict:
    cfg = companion_config(opt, i, autostart=True)
    cfg["controller"]["name"] = "prc" if case == "controller" else "erc"
    cfg["swarm"] = {"id": f"fs-{case.split('-')[0]}", "size": 2 if case.startswith("pair") else 1}
    cfg["formation"].pop("slots", None)  # the world's slots were for all the cases: each is a swarm of its own
    cfg["drone_id"] = 1 if case == "pair-b" else 0
    port = opt.zenoh_base_port + i
    cfg["zenoh"]["listen"] = [f"tcp/127.0.0.1:{port}"]
    cfg["zenoh"]["connect"] = [f"tcp/127.0.0.1:{port + (1 if case == 'pair-a' else -1)}"] if "pair" in case else []
    cfg["log"]["dir"] = str(opt.out / "logs" / case)
    cfg["mission"]["goal_line"] = 60.0  # far: every case ends in its failsafe, not at the goal
    safety = cfg.setdefault("safety", {})
    if case == "geofence":
        safety["geofence"] = [[-30.0, -30.0], [3.0, -30.0], [3.0, 30.0], [-30.0, 30.0]]  # the line leaves at x = 3
        safety["filter"] = (
            False  # the filter would stop it at the fence (tests/test_safety_filter.py): the failsafe alone
        )
    if case == "battery":
        safety["battery_min_pct"] = 99.5  # the takeoff alone takes it below
        safety["on_low_battery"] = "land"
    if case == "controller":
        cfg["controller"]["params"] = {"time_budget_s": 1e-6}  # every solve is late: PRC falls back each tick
        safety["controller_fail_hold_s"] = 1.0
    if case.startswith("pair"):
        safety["on_neighbours_lost"] = "hold"
    cfg["log"]["tlog"] = case == "pilot"
    return cfg


def _set_mode(vehicle: int, name: str) -> None:
    """A pilot's ground station: DO_SET_MODE straight to the vehicle's port."""
    enc = mav.MAVLink(None, srcSystem=250, srcComponent=mav.MAV_COMP_ID_MISSIONPLANNER)
    msg = enc.command_long_encode(vehicle + 1, 1, mav.MAV_CMD_DO_SET_MODE, 0, *px4.set_mode_params(name), 0, 0, 0, 0)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for _ in range(3):
            s.sendto(msg.pack(enc), ("127.0.0.1", BASE + px4.VEHICLE_PORT_OFFSET + vehicle))
            time.sleep(0.05)


def _world(tmp_path: Path, n: int) -> Path:
    """Open field, the vehicles 5 m apart across the track: separate swarms do not avoid each other."""
    text = SCENARIO.read_text()
    swarm = text[text.index("[swarm]") :].split("\n\n")[0]
    starts = ", ".join(f"[-7.0, {5.0 * i - 15.0}]" for i in range(n))
    path = tmp_path / f"world-{n}.toml"
    path.write_text(text.replace(swarm, f"[swarm]\ndrones = {n}\nstart_positions = [{starts}]"))
    return path


@pytest.mark.timeout(150)
def test_companion_failsafes(tmp_path: Path) -> None:
    world, lonely = _world(tmp_path, len(CASES)), _world(tmp_path, 1)
    opt = SilOptions(load_scenario(world), world, "erc", tmp_path, mavlink_base_port=BASE, zenoh_base_port=ZENOH)
    link_opt = SilOptions(
        load_scenario(lonely), lonely, "erc", tmp_path, mavlink_base_port=BASE + 100, zenoh_base_port=ZENOH + 50
    )
    sim = start_sim(tmp_path, world, len(CASES), BASE)
    (tmp_path / "link-sim").mkdir()
    link_sim = start_sim(tmp_path / "link-sim", lonely, 1, BASE + 100)
    started = time.monotonic()
    companions = []
    logs = {c: tmp_path / "logs" / c / f"drone-{1 if c == 'pair-b' else 0}-flight.jsonl" for c in [*CASES, "link"]}
    try:
        for i, case in enumerate(CASES):
            companions.append(start_companion(_config(opt, i, case), tmp_path / f"{case}.toml"))
        companions.append(start_companion(_config(link_opt, 0, "link"), tmp_path / "link.toml"))
        pilot_at = killed = silenced = None
        while time.monotonic() - started < 110:
            time.sleep(0.5)
            if silenced is None and "mission" in phases(read_flight_log(logs["link"])):
                os.kill(link_sim.pid, signal.SIGSTOP)  # the autopilot hangs: no heartbeat, nothing
                time.sleep(SILENCE_S)
                os.kill(link_sim.pid, signal.SIGCONT)
                silenced = time.time()
            if pilot_at is None and "mission" in phases(read_flight_log(logs["pilot"])):
                time.sleep(2.0)
                _set_mode(CASES.index("pilot"), "hold")
                pilot_at = time.time()
            if killed is None and all("mission" in phases(read_flight_log(logs[c])) for c in ("pair-a", "pair-b")):
                time.sleep(2.0)
                stop(companions[CASES.index("pair-b")])  # the neighbour goes away (it leaves its vehicle in hold)
                killed = time.monotonic()
            ended = {c: phases(read_flight_log(logs[c]))[-1:] for c in CASES}
            link_done = "wait_start" in phases(read_flight_log(logs["link"]))
            if link_done and all(
                ended[c] in (["failsafe"], ["overridden"]) for c in CASES if c not in ("link", "pair-b")
            ):
                time.sleep(3.0)  # hands-off must last: nothing takes the vehicles back
                break
    finally:
        stop(*companions)
        stop(sim, link_sim)

    def why(case: str) -> str:
        return " ".join(
            r.get("why", "") for r in read_flight_log(logs[case]) if r["kind"] == "phase" and r["phase"] == "failsafe"
        )

    assert "geofence left" in why("geofence") and why("geofence").endswith(": hold")
    assert "battery" in why("battery") and why("battery").endswith(": land")
    ticks = [r for r in read_flight_log(logs["controller"]) if r["kind"] == "tick"]
    braking = [r for r in ticks if r.get("failsafe") == "controller failed or overran: braking"]
    # a stop, as PX4's loop needs it (the core's ResponseShaper adds (drag v - integrator) / kp), and the drone
    # does not fly on: never faster than the 0.5 m/s it may have had assembling (0.32 m/s seen)
    fastest = max((float(np.linalg.norm(r[k])) for r in braking for k in ("cmd", "v")), default=None)
    assert fastest is not None and fastest < 0.5, fastest
    assert "controller failing" in why("controller") and why("controller").endswith(": hold")
    assert "every neighbour lost" in why("pair-a")
    left = [r for r in read_flight_log(logs["pair-b"]) if r["kind"] == "command" and r["what"] == "hold on shutdown"]
    assert left and left[0]["result"] == "ACCEPTED", "SIGTERM in flight leaves the vehicle in hold"

    pilot = read_flight_log(logs["pilot"])
    over = [r for r in pilot if r["kind"] == "phase" and r["phase"] == "overridden"]
    assert over and over[0]["t"] - pilot_at < 1.5, "hands off within a tick of seeing the pilot's mode"
    after = [r for r in pilot if r["kind"] == "tick" and r["t"] > over[0]["t"]]
    assert after and all(r["cmd"] is None for r in after) and all(r["mode"] != "offboard" for r in after)

    tlog = mavutil.mavlink_connection(str(logs["pilot"].with_name("drone-0.tlog")))
    seen: dict[str, int] = {}
    while (m := tlog.recv_match()) is not None:
        seen[m.get_type()] = seen.get(m.get_type(), 0) + 1
    tlog.close()
    assert seen.get("HEARTBEAT", 0) > 10 and seen.get("GLOBAL_POSITION_INT", 0) > 100  # both directions, readable
    assert seen.get("SET_POSITION_TARGET_LOCAL_NED", 0) > 20 and seen.get("COMMAND_ACK", 0) >= 3

    link = read_flight_log(logs["link"])
    assert phases(link)[-2:] == ["link_lost", "wait_start"]
    lost_at = next(r["t"] for r in link if r["kind"] == "phase" and r["phase"] == "link_lost")
    assert all(r["cmd"] is None for r in link if r["kind"] == "tick" and r["t"] > lost_at)
    for case in logs:
        assert read_flight_log(logs[case])[-1]["kind"] == "shutdown", f"{case}: the log must end complete"
