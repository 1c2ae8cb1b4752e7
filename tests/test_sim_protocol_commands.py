"""Commands and what the vehicle says about them: failure injection, arming denials, events as STATUSTEXT."""

from __future__ import annotations

import math
import struct

import pytest

from tests.protocol_rig import MAV, Rig, of_kind

BASE = 30200
INJECT = MAV.MAV_CMD_INJECT_FAILURE
ARM = MAV.MAV_CMD_COMPONENT_ARM_DISARM


@pytest.fixture
def rig():
    r = Rig(BASE)
    yield r
    r.close()


def enable_failure_injection(rig: Rig) -> None:
    """PARAM_SET SYS_FAILURE_EN 1, int32 bytewise in the float field as MAVSDK sends it to PX4."""
    one = struct.unpack("<f", struct.pack("<i", 1))[0]
    back = rig.exchange(rig.enc.param_set_encode(1, 1, b"SYS_FAILURE_EN", one, MAV.MAV_PARAM_TYPE_INT32))
    assert of_kind(back, "PARAM_VALUE") and rig.vehicle.params.failure_injection == 1


def test_failure_injection_is_denied_unless_sys_failure_en(rig):
    assert rig.command(INJECT, MAV.FAILURE_UNIT_SENSOR_GPS, MAV.FAILURE_TYPE_OFF)[0] == MAV.MAV_RESULT_DENIED
    assert rig.vehicle.failures == set()


@pytest.mark.parametrize("use_int", [False, True], ids=["COMMAND_LONG", "COMMAND_INT"])
def test_failure_injection_gps_lidar_motors(rig, use_int):
    enable_failure_injection(rig)

    def inject(unit, kind, instance=0):
        return rig.command(INJECT, unit, kind, instance, use_int=use_int)

    result, back = inject(MAV.FAILURE_UNIT_SENSOR_GPS, MAV.FAILURE_TYPE_OFF)
    assert result == MAV.MAV_RESULT_ACCEPTED and rig.vehicle.failures == {"gps"}
    assert (MAV.MAV_SEVERITY_WARNING, "failure injected: gps off") in rig.texts(back)
    assert inject(MAV.FAILURE_UNIT_SENSOR_GPS, MAV.FAILURE_TYPE_OK)[0] == MAV.MAV_RESULT_ACCEPTED
    assert inject(MAV.FAILURE_UNIT_SENSOR_DISTANCE_SENSOR, MAV.FAILURE_TYPE_OFF)[0] == MAV.MAV_RESULT_ACCEPTED
    assert inject(MAV.FAILURE_UNIT_SYSTEM_MOTOR, MAV.FAILURE_TYPE_OFF, 2)[0] == MAV.MAV_RESULT_ACCEPTED
    assert rig.vehicle.failures == {"lidar", "motor2"}
    assert inject(MAV.FAILURE_UNIT_SYSTEM_MOTOR, MAV.FAILURE_TYPE_OFF, 0)[0] == MAV.MAV_RESULT_ACCEPTED
    assert rig.vehicle.motors_failed() == [0, 1, 2, 3]
    assert inject(MAV.FAILURE_UNIT_SYSTEM_MOTOR, MAV.FAILURE_TYPE_OK, 0)[0] == MAV.MAV_RESULT_ACCEPTED
    assert inject(MAV.FAILURE_UNIT_SYSTEM_MOTOR, MAV.FAILURE_TYPE_OFF, 7)[0] == MAV.MAV_RESULT_DENIED
    assert inject(MAV.FAILURE_UNIT_SENSOR_BARO, MAV.FAILURE_TYPE_OFF)[0] == MAV.MAV_RESULT_UNSUPPORTED
    assert inject(MAV.FAILURE_UNIT_SENSOR_GPS, MAV.FAILURE_TYPE_STUCK)[0] == MAV.MAV_RESULT_UNSUPPORTED
    assert rig.vehicle.failures == {"lidar"}


def test_arming_denied_says_why(rig):
    rig.vehicle.inject_failure("gps", True)
    result, back = rig.command(ARM, 1)
    assert result == MAV.MAV_RESULT_DENIED and not rig.vehicle.armed
    assert (MAV.MAV_SEVERITY_CRITICAL, "Arming denied: no GPS fix") in rig.texts(back)
    rig.vehicle.inject_failure("gps", False)

    rig.vehicle.battery.remaining = 0.03
    _, back = rig.command(ARM, 1)
    assert (MAV.MAV_SEVERITY_CRITICAL, "Arming denied: battery critical (3 %)") in rig.texts(back)
    rig.vehicle.battery.remaining = 1.0

    assert rig.command(MAV.MAV_CMD_NAV_LAND)[0] == MAV.MAV_RESULT_ACCEPTED  # disarmed: any mode is accepted
    _, back = rig.command(ARM, 1)
    assert (MAV.MAV_SEVERITY_CRITICAL, "Arming denied: cannot arm in mode land") in rig.texts(back)
    assert "Arming denied: cannot arm in mode land" in rig.log  # and the simulator log has it too


def test_vehicle_events_go_out_as_statustext_with_severity(rig):
    result, back = rig.command(ARM, 1)
    assert result == MAV.MAV_RESULT_ACCEPTED and (MAV.MAV_SEVERITY_INFO, "armed") in rig.texts(back)
    rig.vehicle.battery.remaining = 0.1
    rig.vehicle.update(1.0)
    assert (MAV.MAV_SEVERITY_WARNING, "battery low: 10 % left") in rig.texts(rig.read())
    rig.vehicle.crash("hit obstacle 3")
    texts = rig.texts(rig.read())
    assert (MAV.MAV_SEVERITY_CRITICAL, "crashed: hit obstacle 3") in texts
    assert rig.log[-1] == "crashed: hit obstacle 3" and not rig.vehicle.armed


def test_offboard_loss_failsafe_is_a_warning(rig):
    rig.place((3.0, -2.0, 5.0))
    for _ in range(24):
        rig.send(rig.enc.set_position_target_local_ned_encode(0, 1, 1, 1, 0x09C7, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0))
        rig.pump(0.05)
    assert rig.command(ARM, 1)[0] == MAV.MAV_RESULT_ACCEPTED
    assert rig.command(MAV.MAV_CMD_DO_SET_MODE, 1, 6, 0)[0] == MAV.MAV_RESULT_ACCEPTED
    rig.vehicle.update(rig.now + 1.5)  # the stream stopped 1.5 s ago (COM_OF_LOSS_T 1 s)
    assert (MAV.MAV_SEVERITY_WARNING, "offboard setpoints lost -> posctl") in rig.texts(rig.read())


def test_long_statustext_goes_out_in_chunks(rig):
    why = "collision with obstacle 12 at 4.2 m/s while in offboard, vehicle 1 lost a propeller"
    rig.vehicle.crash(why)
    back = rig.read()
    chunks = of_kind(back, "STATUSTEXT")
    assert len(chunks) == 2 and chunks[0].id == chunks[1].id != 0 and [c.chunk_seq for c in chunks] == [0, 1]
    assert rig.texts(back) == [(MAV.MAV_SEVERITY_CRITICAL, f"crashed: {why}")]


def test_infinite_params_are_denied_nan_takeoff_means_default(rig):
    assert rig.command(MAV.MAV_CMD_DO_SET_MODE, 1, math.inf, 0)[0] == MAV.MAV_RESULT_DENIED
    assert rig.command(MAV.MAV_CMD_NAV_TAKEOFF, *[0.0] * 6, -math.inf)[0] == MAV.MAV_RESULT_DENIED
    assert rig.ep.stats["command_bad_params"] == 2 and rig.vehicle.mode == "hold"
    assert rig.command(ARM, 1)[0] == MAV.MAV_RESULT_ACCEPTED
    assert rig.command(MAV.MAV_CMD_NAV_TAKEOFF, *[0.0] * 6, math.nan)[0] == MAV.MAV_RESULT_ACCEPTED
    assert rig.vehicle.mode == "takeoff"
    assert rig.command(12345)[0] == MAV.MAV_RESULT_UNSUPPORTED
