"""Streams and health as a MAVSDK client reads them: SYS_STATUS bits, BATTERY_STATUS, GPS_RAW_INT, rates, TIMESYNC.

`mavsdk_health` applies MAVSDK's own rules (telemetry_impl.cpp `process_sys_status`,
`process_home_position`, `process_battery_status`) to what came over the socket.
"""

from __future__ import annotations

from collections import Counter

import pytest

from tests.protocol_rig import MAV, Rig, mavlink, of_kind

BASE = 30100
TICK = 0.02  # the simulator's 50 Hz tick


@pytest.fixture
def rig():
    r = Rig(BASE)
    yield r
    r.close()


def run(rig: Rig, seconds: float) -> list:
    out = []
    for _ in range(round(seconds / TICK)):
        out += rig.pump(TICK, streams=True)
    return out


def mavsdk_health(msgs: list) -> dict[str, bool]:
    s = of_kind(msgs, "SYS_STATUS")[-1]

    def present_healthy(bit: int) -> bool:
        return bool(s.onboard_control_sensors_present & bit and s.onboard_control_sensors_health & bit)

    gps = present_healthy(MAV.MAV_SYS_STATUS_SENSOR_GPS)
    return {
        "gyro": present_healthy(MAV.MAV_SYS_STATUS_SENSOR_3D_GYRO),
        "accel": bool(s.onboard_control_sensors_health & MAV.MAV_SYS_STATUS_SENSOR_3D_ACCEL),
        "mag": present_healthy(MAV.MAV_SYS_STATUS_SENSOR_3D_MAG),
        "global_position": gps,
        "local_position": gps,
        "armable": bool(s.onboard_control_sensors_health & MAV.MAV_SYS_STATUS_PREARM_CHECK),
        "home_position": bool(of_kind(msgs, "HOME_POSITION")),
    }


def test_default_rates_and_a_healthy_vehicle(rig):
    msgs = run(rig, 2.0)
    n = Counter(m.get_type() for m in msgs)
    assert 2 <= n["SYS_STATUS"] <= 3 and 2 <= n["BATTERY_STATUS"] <= 3
    assert 10 <= n["GPS_RAW_INT"] <= 11 and 40 <= n["GLOBAL_POSITION_INT"] <= 41
    result, back = rig.command(MAV.MAV_CMD_REQUEST_MESSAGE, MAV.MAVLINK_MSG_ID_HOME_POSITION)  # MAVSDK's way
    assert result == MAV.MAV_RESULT_ACCEPTED
    health = mavsdk_health(msgs + back)
    assert all(health.values()), health
    s = of_kind(msgs, "SYS_STATUS")[-1]
    bat = rig.vehicle.battery
    assert s.onboard_control_sensors_present & MAV.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    assert s.voltage_battery == round(bat.voltage_v * 1000) and s.battery_remaining == 100
    assert s.current_battery == round(bat.current_a * 100)
    gps = of_kind(msgs, "GPS_RAW_INT")[-1]
    assert gps.fix_type == MAV.GPS_FIX_TYPE_3D_FIX and gps.satellites_visible >= 6
    assert (gps.lat, gps.lon) == (
        of_kind(msgs, "GLOBAL_POSITION_INT")[-1].lat,
        of_kind(msgs, "GLOBAL_POSITION_INT")[-1].lon,
    )


def test_gps_failure_clears_health_and_stops_global_position(rig):
    rig.vehicle.inject_failure("gps", True)
    msgs = run(rig, 1.2)
    health = mavsdk_health(msgs)
    assert not health["global_position"] and not health["local_position"] and not health["armable"]
    assert health["gyro"] and health["accel"] and health["mag"]
    assert not of_kind(msgs, "GLOBAL_POSITION_INT") and of_kind(msgs, "LOCAL_POSITION_NED")
    gps = of_kind(msgs, "GPS_RAW_INT")[-1]
    assert gps.fix_type == MAV.GPS_FIX_TYPE_NO_FIX and gps.satellites_visible == 0
    result, back = rig.command(MAV.MAV_CMD_REQUEST_MESSAGE, MAV.MAVLINK_MSG_ID_GLOBAL_POSITION_INT)
    assert result == MAV.MAV_RESULT_DENIED and not of_kind(back, "GLOBAL_POSITION_INT")  # PX4: nothing to send

    rig.vehicle.inject_failure("gps", False)
    msgs = run(rig, 1.2)
    assert mavsdk_health(msgs)["global_position"] and of_kind(msgs, "GLOBAL_POSITION_INT")


def test_lidar_failure_stops_obstacle_distance(rig):
    assert of_kind(run(rig, 0.5), "OBSTACLE_DISTANCE")
    rig.vehicle.inject_failure("lidar", True)
    msgs = run(rig, 1.2)
    assert not of_kind(msgs, "OBSTACLE_DISTANCE")
    s = of_kind(msgs, "SYS_STATUS")[-1]
    assert not s.onboard_control_sensors_health & MAV.MAV_SYS_STATUS_SENSOR_PROXIMITY
    assert mavsdk_health(msgs)["global_position"]  # the other sensors are unaffected


def test_battery_status_as_mavsdk_reads_it(rig):
    bat = rig.vehicle.battery
    bat.remaining, bat.current_a = 0.6, 12.5
    b = of_kind(run(rig, 1.0), "BATTERY_STATUS")[-1]
    cells = [c for c in b.voltages if c != 0xFFFF]  # MAVSDK sums the cells up to the first UINT16_MAX
    assert len(cells) == bat.cells and abs(sum(cells) / 1000.0 - bat.voltage_v) < 0.005
    assert b.battery_remaining == 60 and b.current_battery == 1250
    assert b.current_consumed == round(0.4 * bat.capacity_mah)
    assert b.charge_state == MAV.MAV_BATTERY_CHARGE_STATE_OK

    bat.remaining = 0.1
    assert of_kind(run(rig, 1.0), "BATTERY_STATUS")[-1].charge_state == MAV.MAV_BATTERY_CHARGE_STATE_LOW
    bat.remaining = 0.05
    msgs = run(rig, 1.0)
    assert of_kind(msgs, "BATTERY_STATUS")[-1].charge_state == MAV.MAV_BATTERY_CHARGE_STATE_CRITICAL
    assert not mavsdk_health(msgs)["armable"]  # below BAT_CRIT_THR the preflight check fails


@pytest.mark.parametrize(
    "mid",
    [
        MAV.MAVLINK_MSG_ID_HEARTBEAT,
        MAV.MAVLINK_MSG_ID_SYS_STATUS,
        MAV.MAVLINK_MSG_ID_BATTERY_STATUS,
        MAV.MAVLINK_MSG_ID_GPS_RAW_INT,
        MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
        MAV.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
        MAV.MAVLINK_MSG_ID_ATTITUDE,
        MAV.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
        MAV.MAVLINK_MSG_ID_OBSTACLE_DISTANCE,
        MAV.MAVLINK_MSG_ID_HOME_POSITION,
        MAV.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
    ],
)
def test_every_message_can_be_requested_and_rated(rig, mid):
    name = mavlink.mavlink_map[mid].msgname
    result, back = rig.command(MAV.MAV_CMD_REQUEST_MESSAGE, mid)
    assert result == MAV.MAV_RESULT_ACCEPTED and [m.get_type() for m in back][-1] == name  # after the ACK
    assert rig.command(MAV.MAV_CMD_SET_MESSAGE_INTERVAL, mid, 100_000)[0] == MAV.MAV_RESULT_ACCEPTED  # 10 Hz
    assert 19 <= len(of_kind(run(rig, 2.0), name)) <= 21
    assert rig.command(MAV.MAV_CMD_SET_MESSAGE_INTERVAL, mid, -1)[0] == MAV.MAV_RESULT_ACCEPTED
    assert not of_kind(run(rig, 1.5), name)


def test_unknown_message_ids_are_denied(rig):
    assert rig.command(MAV.MAV_CMD_REQUEST_MESSAGE, MAV.MAVLINK_MSG_ID_RAW_IMU)[0] == MAV.MAV_RESULT_DENIED
    assert rig.command(MAV.MAV_CMD_SET_MESSAGE_INTERVAL, 99_999, 1e5)[0] == MAV.MAV_RESULT_DENIED


def test_timesync_answers_requests_only(rig):
    rig.now = 12.5
    back = rig.exchange(rig.enc.timesync_encode(0, 987_654_321))
    (reply,) = of_kind(back, "TIMESYNC")
    assert reply.tc1 == 12_500_000_000 and reply.ts1 == 987_654_321
    assert not of_kind(rig.exchange(rig.enc.timesync_encode(5, 987_654_321)), "TIMESYNC")  # a reply to someone
    assert rig.ep.stats["timesync"] == 1 and rig.ep.stats["timesync_ignored"] == 1
