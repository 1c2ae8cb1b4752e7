"""OBSTACLE_DISTANCE from the simulator matches the geometry of a known wall (PX4 collision-prevention format)."""

from __future__ import annotations

import math

import pytest

from tests.sim_helpers import Client, mav, start_sim, stop_sim, wait_first_heartbeat

BASE = 25540
WALL_X = 3.0  # a straight wall along north-south, 3 m east of vehicle 1
RANGE_M = 10.0

SCENARIO = f"""
name = "one-wall"
[mission]
direction = [1.0, 0.0]
speed = 1.0
altitude = 3.0
goal_line = 20.0
[vehicle]
sensing_range = {RANGE_M}
[swarm]
drones = 2
start_positions = [[0.0, 0.0], [1.0, -20.0]]
[[obstacles]]
polygon = [[{WALL_X}, -30.0], [{WALL_X + 0.5}, -30.0], [{WALL_X + 0.5}, 30.0], [{WALL_X}, 30.0]]
"""


@pytest.fixture(scope="module")
def clients(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("lidar")
    path = tmp / "one-wall.toml"
    path.write_text(SCENARIO)
    proc = start_sim(tmp, path, 2, BASE)
    cs = [Client(BASE, 1), Client(BASE + 1, 2)]
    try:
        for c in cs:
            wait_first_heartbeat(c)
        yield cs
    finally:
        for c in cs:
            c.close()
        stop_sim(proc)


def _scan(c: Client):
    c.wait_for("OBSTACLE_DISTANCE", lambda: "OBSTACLE_DISTANCE" in c.latest, 3.0)
    return c.msg("OBSTACLE_DISTANCE")


@pytest.mark.timeout(30)
def test_message_format(clients):
    m = _scan(clients[0])
    assert m.frame == mav.MAV_FRAME_LOCAL_NED and m.angle_offset == 0.0
    assert m.increment == 5 and m.increment_f == 5.0 and len(m.distances) == 72
    assert m.sensor_type == mav.MAV_DISTANCE_SENSOR_LASER
    assert (m.min_distance, m.max_distance) == (10, int(RANGE_M * 100))
    assert m.time_usec > 0


@pytest.mark.timeout(30)
def test_wall_geometry(clients):
    m = _scan(clients[0])
    d = [x / 100.0 for x in m.distances]
    # sector i looks along bearing 5*i deg from north, clockwise; the wall's normal is east (sector 18)
    for i in (4, 6, 10, 12, 18, 20, 24, 30, 32):
        theta = math.radians(5 * i - 90)  # angle off the wall normal
        expected = WALL_X / math.cos(theta)
        assert expected <= RANGE_M
        assert abs(d[i] - expected) < 0.05, (i, d[i], expected)
    # beyond sensing range, along the wall, or looking west: "no obstacle" = max_distance + 1
    no_obstacle = m.max_distance + 1
    for i in (0, 1, 2, 3, 33, 34, 35, 36, 45, 54, 63, 71):
        assert m.distances[i] == no_obstacle, (i, m.distances[i])


@pytest.mark.timeout(30)
def test_other_vehicle_sees_from_its_own_position(clients):
    m = _scan(clients[1])  # vehicle 2 stands 2 m west of the wall, 10 m from its south end
    assert abs(m.distances[18] / 100.0 - 2.0) < 0.05
    assert abs(m.distances[12] / 100.0 - 2.0 / math.cos(math.radians(30))) < 0.05
    assert m.distances[54] == m.max_distance + 1
