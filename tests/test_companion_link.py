"""The autopilot link's `VehicleState`, from both backends (pymavlink, MAVSDK) over real UDP.

Against the real simulator: the state is the simulator's truth in the shared frame (although
the autopilot's own local origin is where it started), set_mode's roles come back as the
heartbeat's mode, and the obstacle scan lands on the scenario's walls. Against a scripted
autopilot on a plain socket: both backends drop the same impossible values and turn a
body-frame scan by the heading known when it arrived.
"""

from __future__ import annotations

import csv
import math
import socket
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from companion.flight.state import FlightMode, VehicleState
from companion.frames import GeoOrigin
from companion.geometry import distance_to_edges, polygon_edges
from companion.link import ardupilot, px4
from companion.link.dialect import Dialect
from companion.link.factory import open_link
from companion.link.mavlink_link import MavlinkLink
from companion.link.mavsdk_link import MavsdkLink
from companion.link.obstacle_distance import MAV_FRAME_BODY_FRD
from companion.link.protocol import AutopilotLink, LinkCounters
from tests.sim_helpers import mav, start_sim, stop_sim

ORIGIN = GeoOrigin(-33.86, 151.21, 40.0)
STARTS = [(-3.0, 2.0), (4.0, -1.5)]  # the link flies vehicle 1 (system 2); vehicle 0 keeps its own origin busy
EAST_WALL = [[6.0, -4.0], [7.0, -4.0], [7.0, 1.0], [6.0, 1.0]]  # 2 m east of vehicle 1
NORTH_WALL = [[1.0, 0.0], [7.0, 0.0], [7.0, 0.5], [1.0, 0.5]]  # 1.5 m north of it: a mirrored scan misses both
SCENARIO = f"""
name = "two-apart-walled"
[origin]
lat_deg = {ORIGIN.lat_deg}
lon_deg = {ORIGIN.lon_deg}
alt_m = {ORIGIN.alt_m}
[mission]
direction = [0.0, 1.0]
speed = 1.0
altitude = 5.0
goal_line = 30.0
[vehicle]
sensing_range = 3.0
[swarm]
drones = 2
start_positions = {[list(s) for s in STARTS]}
[positioning]
grade = "ideal"  # where the vehicle is, exactly: the frames are under test here (test_link_accuracy: the error)
[[obstacles]]
polygon = {EAST_WALL}
[[obstacles]]
polygon = {NORTH_WALL}
"""
ALTITUDE_UP_M = 3.0
VELOCITY_ENU = np.array([-0.6, 0.3, 0.0])  # away from both walls
ROLE_NAMES = {"px4": {FlightMode.OFFBOARD: "offboard", FlightMode.HOLD: "hold"},
              "ardupilot": {FlightMode.OFFBOARD: "guided", FlightMode.HOLD: "loiter"}}  # fmt: skip
FAST_BOOT = ("--param", "SIM_BOOT_TIME=0.5", "--param", "SIM_EKF_GPS_TIME=0.5")


def wait_state(link: AutopilotLink, what: str, ok: Callable[[VehicleState], object], timeout: float) -> VehicleState:
    end = time.monotonic() + timeout
    while not ok(s := link.state()):
        assert time.monotonic() < end, f"timed out after {timeout:g} s waiting for {what}; last state {s}"
        time.sleep(0.05)
    return s


def truth_at(path: Path, t: float, vehicle: int = 1) -> dict[str, float]:
    """The simulator's truth row for `vehicle` nearest wall-clock time `t` (rows every 50 ms, flushed each second)."""
    end = time.monotonic() + 3.0
    while True:
        with path.open() as f:
            rows = [r for r in csv.DictReader(f) if r["id"] == str(vehicle)]
        if rows and float(rows[-1]["t"]) >= t:
            row = min(rows, key=lambda r: abs(float(r["t"]) - t))
            return {k: float(v) for k, v in row.items() if k != "mode"}
        assert time.monotonic() < end, f"no truth row at {t:.3f} in {path}"
        time.sleep(0.2)


def assert_matches_truth(state: VehicleState, at: float, truth_log: Path, tolerance_m: float) -> None:
    truth = truth_at(truth_log, at)
    assert state.position is not None
    where = np.array([truth["x"], truth["y"], truth["z"]])
    assert np.linalg.norm(state.position - where) < tolerance_m, f"link says {state.position}, truth {where}"


def answering(s: VehicleState) -> bool:
    """Moving along VELOCITY_ENU at 63 % of it or more, and not across it."""
    along = s.velocity @ VELOCITY_ENU / np.linalg.norm(VELOCITY_ENU)
    return along > 0.63 * np.linalg.norm(VELOCITY_ENU) and np.linalg.norm(s.velocity) - along < 0.1


def at_takeoff_height(s: VehicleState) -> bool:
    return s.airborne and s.position is not None and abs(s.position[2] - ALTITUDE_UP_M) < 0.15


class Stream:
    """Velocity setpoints at 20 Hz on a thread, as the flight core would send them each tick."""

    def __init__(self, link: AutopilotLink, yaw: float) -> None:
        self.link, self.yaw, self.velocity = link, yaw, np.zeros(3)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(0.05):
            self.link.send_velocity(self.velocity, self.yaw)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()


def enter(link: AutopilotLink, mode: FlightMode, name: str) -> None:
    result = link.set_mode(mode)
    assert result.accepted and result.command == f"set_mode {name}", result
    s = wait_state(link, f"mode {mode} in the heartbeat", lambda s: s.mode == mode, 3.0)
    assert s.mode_name == name


def arm(link: AutopilotLink) -> None:
    end = time.monotonic() + 10.0
    while not (result := link.arm()).accepted:  # ArduPilot refuses until its EKF has GPS
        assert time.monotonic() < end, f"arming refused: {result.describe()}"
        time.sleep(0.3)
    wait_state(link, "armed", lambda s: s.armed, 2.0)


@pytest.mark.timeout(90)
@pytest.mark.parametrize(
    ("backend", "autopilot", "base"),
    [("pymavlink", "px4", 21540), ("mavsdk", "ardupilot", 21570)],  # each backend, each dialect (suite time)
)  # fmt: skip
def test_vehicle_state_is_the_simulators_truth_in_the_shared_frame(
    tmp_path: Path, backend: str, autopilot: str, base: int
) -> None:
    """On the ground, at the takeoff height above the origin, flying a velocity and stopped in hold: where the
    simulator says the vehicle is; the modes entered by role; the scan's hits on the walls."""
    scenario, truth_log = tmp_path / "walled.toml", tmp_path / "truth.csv"
    scenario.write_text(SCENARIO)
    extra = ("--autopilot", "ardupilot", *FAST_BOOT) if autopilot == "ardupilot" else ()
    sim = start_sim(tmp_path, scenario, 2, base, "--truth-log", str(truth_log), *extra)
    started = time.monotonic()
    link = open_link(f"udpin:127.0.0.1:{base + 1}", autopilot, backend, 2, ORIGIN)
    names = ROLE_NAMES[autopilot]
    try:
        ready = wait_state(link, "a heartbeat, a fix and a scan", lambda s: s.heard and s.obstacle is not None, 15.0)
        booted = {"px4": (FlightMode.HOLD, "hold"), "ardupilot": (FlightMode.MANUAL, "stabilize")}[autopilot]
        assert (ready.mode, ready.mode_name) == booted
        assert link.target_system == 2
        assert not ready.armed and not ready.airborne
        assert ready.home_up is not None and abs(ready.home_up) < 0.05
        assert ready.battery_pct is not None and 50.0 < ready.battery_pct <= 100.0
        assert_matches_truth(ready, time.time(), truth_log, 0.05)
        assert ready.position is not None and np.linalg.norm(ready.position[:2] - STARTS[1]) < 0.05  # not 0, 0

        latest = link.state().obstacle  # arrival times are time.monotonic(), and scans keep coming
        assert latest is not None and 0.0 <= time.monotonic() - latest.at < 0.5
        scan = ready.obstacle
        assert scan is not None
        hits = scan.points(ready.position)
        off_wall = distance_to_edges(hits, polygon_edges([np.array(EAST_WALL), np.array(NORTH_WALL)]))
        assert len(hits) >= 20 and np.all(off_wall < 0.02), f"hits {hits[off_wall >= 0.02]} are on no wall"
        assert np.any(np.abs(hits[:, 0] - 6.0) < 0.02) and np.any(np.abs(hits[:, 1] - 0.0) < 0.02), "both walls"

        if autopilot == "ardupilot":  # ArduPilot takes off in GUIDED only, and overwrites a mode set while it boots
            time.sleep(max(0.0, started + 1.0 - time.monotonic()))
            enter(link, FlightMode.OFFBOARD, names[FlightMode.OFFBOARD])
        arm(link)
        assert (r := link.takeoff(ALTITUDE_UP_M)).accepted, r
        up = wait_state(link, f"{ALTITUDE_UP_M} m above the origin, in the air", at_takeoff_height, 20.0)
        assert_matches_truth(up, time.time(), truth_log, 0.1)

        stream = Stream(link, up.yaw)
        try:
            time.sleep(1.0)  # PX4 enters offboard only on a setpoint stream
            enter(link, FlightMode.OFFBOARD, names[FlightMode.OFFBOARD])
            stream.velocity = VELOCITY_ENU  # ArduPilot flies it once its takeoff is complete
            moving = wait_state(link, "the velocity answered", answering, 8.0)  # PX4's loop: 63 % in about 1 s
            truth = truth_at(truth_log, time.time())
            assert np.linalg.norm(moving.velocity - [truth["vx"], truth["vy"], truth["vz"]]) < 0.15
            time.sleep(1.5)
        finally:
            stream.stop()
        enter(link, FlightMode.HOLD, names[FlightMode.HOLD])
        held = wait_state(link, "a stop in hold", lambda s: np.linalg.norm(s.velocity) < 0.05, 6.0)
        assert held.position is not None and up.position is not None
        moved = held.position - up.position
        along = moved @ VELOCITY_ENU / np.linalg.norm(VELOCITY_ENU)
        assert along > 0.8 and np.linalg.norm(moved) - along < 0.1, f"moved {moved} for a velocity {VELOCITY_ENU}"
        assert_matches_truth(held, time.time(), truth_log, 0.1)
        assert link.counters().malformed == link.counters().rejected == 0
        assert link.land().accepted
    finally:
        link.close()
        stop_sim(sim)


class ScriptedAutopilot:
    """System 1's autopilot as a plain socket: heartbeats and a fix at 10 Hz, and whatever the test sends."""

    def __init__(self, port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.enc = mav.MAVLink(None, srcSystem=1, srcComponent=1)
        self.to = ("127.0.0.1", port)
        lat, lon, alt = ORIGIN.to_geodetic(np.array([1.0, 2.0, 0.0]))
        self.periodic = [
            self.enc.heartbeat_encode(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, 1, px4.custom_mode_of("hold"), 3),
            self.enc.global_position_int_encode(0, round(lat * 1e7), round(lon * 1e7), round(alt * 1e3), 0, 0, 0, 0, 0),
        ]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(0.1):
            self.send(*self.periodic)

    def send(self, *msgs) -> None:
        for m in msgs:
            self.sock.sendto(m.pack(self.enc), self.to)

    def attitude(self, yaw_ned: float):
        return self.enc.attitude_encode(0, 0.0, 0.0, yaw_ned, 0.0, 0.0, 0.0)

    def body_scan(self, increment_f: float):
        """Nose 2 m, right 1.5 m (sector 18 of 5 degrees), nothing known elsewhere."""
        distances = [65535] * 72
        distances[0], distances[18] = 200, 150
        return self.enc.obstacle_distance_encode(0, 0, distances, 5, 10, 500, increment_f, 0.0, MAV_FRAME_BODY_FRD)

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self.sock.close()


@pytest.mark.timeout(60)
@pytest.mark.parametrize(("backend", "port"), [("pymavlink", 21620), ("mavsdk", 21621)])
def test_both_backends_check_and_place_what_the_autopilot_says_alike(backend: str, port: int) -> None:
    """MAVSDK's callbacks and JSON go through the checks pymavlink's messages do: impossible values are dropped
    and counted, a body-frame scan is placed with the heading it was taken at."""
    url = f"udpin:127.0.0.1:{port}"
    link: AutopilotLink = (  # each backend as the protocol: mypy checks here that both implement it
        MavsdkLink(url, 245, px4.DIALECT, ORIGIN) if backend == "mavsdk" else MavlinkLink(url, 245, px4.DIALECT, ORIGIN)
    )
    autopilot = ScriptedAutopilot(port)
    try:
        autopilot.periodic.append(autopilot.attitude(math.pi / 2.0))  # heading east
        s = wait_state(  # (MAVSDK may pass the heartbeat's mode on after the first fix: under load, seen later)
            link, "the fix, heading east, hold", lambda s: s.has_position and abs(s.yaw) < 1e-6 and s.mode_name, 15.0
        )
        assert s.position is not None and np.allclose(s.position, [1.0, 2.0, 0.0], atol=0.02)
        assert (s.mode, s.mode_name, link.target_system) == (FlightMode.HOLD, "hold", 1)
        autopilot.periodic.pop()

        autopilot.send(autopilot.attitude(math.nan))
        autopilot.send(autopilot.enc.battery_status_encode(0, 0, 0, 0, [0] * 10, 0, 0, 0, 120))
        autopilot.send(autopilot.enc.global_position_int_encode(0, 2**31 - 1, 0, 0, 0, 0, 0, 0, 0))  # past a pole
        wait_state(link, "three rejections", lambda _: link.counters().rejected == 3, 3.0)
        s = link.state()
        assert abs(s.yaw) < 1e-6 and s.battery_pct is None
        assert s.position is not None and np.allclose(s.position, [1.0, 2.0, 0.0], atol=0.02)

        autopilot.send(autopilot.body_scan(5.0))
        s = wait_state(link, "the body-frame scan", lambda s: s.obstacle is not None, 3.0)
        assert s.obstacle is not None and s.position is not None
        assert np.allclose(s.obstacle.bearings, [0.0, -math.pi / 2.0], atol=1e-6)  # float32 yaw
        assert np.allclose(s.obstacle.ranges, [2.0, 1.5])
        east_and_south = [[3.0, 2.0], [1.0, 0.5]]
        assert np.allclose(s.obstacle.points(s.position), east_and_south, atol=0.02)
        scan = s.obstacle

        autopilot.send(autopilot.attitude(0.0))  # now heading north: the scan was taken heading east
        s = wait_state(link, "heading north", lambda s: abs(s.yaw - math.pi / 2.0) < 1e-6, 3.0)
        assert s.obstacle is scan

        autopilot.send(autopilot.body_scan(math.nan))  # MAVSDK's JSON carries the NaN as null
        s = wait_state(link, "the next scan", lambda s: s.obstacle is not scan, 3.0)
        assert s.obstacle is not None and len(s.obstacle.ranges) == 0
        assert link.counters() == LinkCounters(rejected=3)

        # the estimate's accuracy: ODOMETRY's variances, ESTIMATOR_STATUS's eph; NaN or negative dropped, counted
        autopilot.send(odometry(autopilot.enc, 0.04, 0.05))
        s = wait_state(link, "the odometry's sigma", lambda s: s.position_sigma is not None, 3.0)
        assert s.position_sigma == pytest.approx(math.sqrt(0.045))
        autopilot.send(odometry(autopilot.enc, math.nan, 0.05), autopilot.enc.estimator_status_encode(
            0, 1023, 0, 0, 0, 0, 0, math.nan, -1.0, 0.3))  # fmt: skip
        wait_state(link, "two more rejections", lambda _: link.counters().rejected == 5, 3.0)
        assert link.state().position_sigma == pytest.approx(math.sqrt(0.045))
        autopilot.send(autopilot.enc.estimator_status_encode(0, 1023, 0, 0, 0, 0, 0, math.nan, 0.3, 0.3))
        s = wait_state(link, "the eph", lambda s: abs(s.position_sigma - 0.3 / math.sqrt(2.0)) < 1e-6, 3.0)
        assert link.counters() == LinkCounters(rejected=5)
    finally:
        autopilot.close()
        link.close()


def odometry(enc, var_north: float, var_east: float):
    """PX4's ODOMETRY: its EKF's variances on the pose covariance's diagonal, NaN elsewhere."""
    pose = [math.nan] * 21
    pose[0], pose[6], pose[11] = var_north, var_east, 0.09
    return enc.odometry_encode(0, 1, 1, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0, 0, 0, 0, pose, [math.nan] * 21)


@pytest.mark.parametrize("dialect", [px4.DIALECT, ardupilot.DIALECT], ids=lambda d: d.name)
def test_each_role_the_core_asks_for_comes_back_from_the_heartbeat(dialect: Dialect) -> None:
    custom_mode_of = {"px4": px4.custom_mode_of, "ardupilot": ardupilot.custom_mode_of}[dialect.name]
    for role in (dialect.flying_mode, dialect.hold_mode, FlightMode.LAND, FlightMode.RTL):
        name, params = dialect.mode_command(role)
        assert params == dialect.mode_params(name)
        assert dialect.decode_mode(custom_mode_of(name)) == (role, name)


def test_modes_without_a_role_or_a_number_are_told_apart() -> None:
    assert ardupilot.flight_mode(ardupilot.CopterMode.CIRCLE) == (FlightMode.OTHER, "circle")
    assert ardupilot.flight_mode(8) == (FlightMode.UNKNOWN, "unknown(8)")  # Copter has no mode 8
    assert px4.flight_mode(px4.encode_custom_mode(px4.MainMode.AUTO, 9)) == (FlightMode.UNKNOWN, "unknown(4,9)")
    assert px4.flight_mode(0) == (FlightMode.UNKNOWN, "unknown(0,0)")
    with pytest.raises(ValueError, match="px4 has no mode to enter for 'ready'"):
        px4.DIALECT.mode_command(FlightMode.READY)
    with pytest.raises(ValueError, match="ardupilot has no mode to enter for 'takeoff'"):
        ardupilot.DIALECT.mode_command(FlightMode.TAKEOFF)
