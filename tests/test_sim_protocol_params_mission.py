"""The parameter and mission protocols as MAVSDK / QGroundControl use them against PX4."""

from __future__ import annotations

import math
import struct

import pytest

from sim_bridge.sim.params import INT, REAL, Params
from tests.protocol_rig import MAV, Rig, of_kind

BASE = 30300


@pytest.fixture
def rig():
    r = Rig(BASE)
    yield r
    r.close()


def value_of(m) -> float:
    """Decode a PARAM_VALUE as MAVSDK does for PX4: int32 bytewise in the float field."""
    if m.param_type == MAV.MAV_PARAM_TYPE_INT32:
        return struct.unpack("<i", struct.pack("<f", m.param_value))[0]
    return m.param_value


def int_field(i: int) -> float:
    return struct.unpack("<f", struct.pack("<i", i))[0]


def test_request_list_sends_every_parameter_with_index_and_count(rig):
    spec = Params().spec()
    values = of_kind(rig.exchange(rig.enc.param_request_list_encode(1, 1)), "PARAM_VALUE")
    assert [m.param_index for m in values] == list(range(len(spec)))
    assert {m.param_count for m in values} == {len(spec)}
    for m, (name, _attr, meta) in zip(values, spec, strict=True):
        assert m.param_id == name and m.param_type == meta["type"]
        assert value_of(m) == pytest.approx(Params().get(name), rel=1e-6)
    assert {INT, REAL} <= {m.param_type for m in values}


def test_read_by_name_and_by_index(rig):
    (m,) = of_kind(rig.exchange(rig.enc.param_request_read_encode(1, 1, b"COM_OF_LOSS_T", -1)), "PARAM_VALUE")
    assert m.param_id == "COM_OF_LOSS_T" and m.param_value == pytest.approx(1.0)
    index = m.param_index
    (m2,) = of_kind(rig.exchange(rig.enc.param_request_read_encode(1, 1, b"", index)), "PARAM_VALUE")
    assert m2.param_id == "COM_OF_LOSS_T"
    (m3,) = of_kind(rig.exchange(rig.enc.param_request_read_encode(1, 1, b"MPC_TILTMAX_AIR", -1)), "PARAM_VALUE")
    assert m3.param_value == pytest.approx(45.0)  # degrees on the wire, as PX4


# what PX4 v1.16.0 SITL with the SIH quadrotor answers (`px4-param show` on ../shared/px4-sih's build)
PX4_SIH = {
    "MPC_XY_VEL_P_ACC": 1.8,
    "MPC_XY_VEL_I_ACC": 0.4,
    "MPC_XY_VEL_D_ACC": 0.2,
    "MPC_Z_VEL_P_ACC": 4.0,
    "MPC_XY_P": 0.95,
    "MPC_THR_HOVER": 0.5,
    "MPC_TKO_SPEED": 1.5,
    "MPC_TKO_RAMP_T": 3.0,
    "MPC_TILTMAX_AIR": 45.0,
    "MPC_YAWRAUTO_MAX": 45.0,
    "RTL_RETURN_ALT": 30.0,
    "COM_LOW_BAT_ACT": 3,
    "SIM_BAT_DRAIN": 60.0,
}


@pytest.mark.parametrize(("name", "px4"), sorted(PX4_SIH.items()))
def test_read_answers_px4_sihs_default(rig, name, px4):
    (m,) = of_kind(rig.exchange(rig.enc.param_request_read_encode(1, 1, name.encode(), -1)), "PARAM_VALUE")
    assert m.param_id == name and value_of(m) == pytest.approx(px4, abs=1e-6)


def test_set_takes_effect_and_answers_the_value_in_force(rig):
    back = rig.exchange(rig.enc.param_set_encode(1, 1, b"COM_OF_LOSS_T", 2.5, MAV.MAV_PARAM_TYPE_REAL32))
    (m,) = of_kind(back, "PARAM_VALUE")
    assert m.param_value == pytest.approx(2.5) and rig.vehicle.params.offboard_loss_s == pytest.approx(2.5)
    back = rig.exchange(rig.enc.param_set_encode(1, 1, b"COM_OBL_RC_ACT", int_field(4), MAV.MAV_PARAM_TYPE_INT32))
    (m,) = of_kind(back, "PARAM_VALUE")
    assert value_of(m) == 4 and rig.vehicle.params.offboard_loss_action == 4
    rig.exchange(rig.enc.param_set_encode(1, 1, b"MPC_TILTMAX_AIR", 30.0, MAV.MAV_PARAM_TYPE_REAL32))
    assert rig.vehicle.params.tilt_max == pytest.approx(math.radians(30.0))


def test_rejected_value_answers_the_unchanged_value_and_why(rig):
    back = rig.exchange(rig.enc.param_set_encode(1, 1, b"COM_OF_LOSS_T", 99.0, MAV.MAV_PARAM_TYPE_REAL32))
    (err,) = of_kind(back, "PARAM_ERROR")
    assert err.error == MAV.MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE and err.param_id == "COM_OF_LOSS_T"
    (m,) = of_kind(back, "PARAM_VALUE")
    assert m.param_value == pytest.approx(1.0) and rig.vehicle.params.offboard_loss_s == 1.0
    assert rig.texts(back) == [(MAV.MAV_SEVERITY_WARNING, "param COM_OF_LOSS_T: 99 outside 0..60")]
    back = rig.exchange(rig.enc.param_set_encode(1, 1, b"COM_OF_LOSS_T", math.nan, MAV.MAV_PARAM_TYPE_REAL32))
    assert value_of(of_kind(back, "PARAM_VALUE")[0]) == pytest.approx(1.0)
    assert rig.ep.stats["param_rejected"] == 2


def test_unknown_names_and_indices_answer_without_a_hang(rig):
    back = rig.exchange(rig.enc.param_set_encode(1, 1, b"NO_SUCH_PARAM", 1.0, MAV.MAV_PARAM_TYPE_REAL32))
    assert not of_kind(back, "PARAM_VALUE")
    (err,) = of_kind(back, "PARAM_ERROR")
    assert err.error == MAV.MAV_PARAM_ERROR_DOES_NOT_EXIST and err.param_id == "NO_SUCH_PARAM"
    assert (err.target_system, err.target_component) == (245, 191)
    assert rig.texts(back) == [(MAV.MAV_SEVERITY_INFO, "[pm] unknown param: NO_SUCH_PARAM")]  # PX4's words
    back = rig.exchange(rig.enc.param_request_read_encode(1, 1, b"NO_SUCH_PARAM", -1))
    assert [m.get_type() for m in back] == ["PARAM_ERROR"]
    back = rig.exchange(rig.enc.param_request_read_encode(1, 1, b"", 999))
    assert of_kind(back, "PARAM_ERROR")[0].param_index == 999
    assert rig.texts(back) == [(MAV.MAV_SEVERITY_INFO, "[pm] unknown param ID: 999")]


def test_params_for_another_system_are_not_answered(rig):
    assert rig.exchange(rig.enc.param_request_list_encode(2, 1)) == []
    assert rig.ep.stats["other_system"] == 1


@pytest.mark.parametrize(
    "mtype", [MAV.MAV_MISSION_TYPE_MISSION, MAV.MAV_MISSION_TYPE_FENCE, MAV.MAV_MISSION_TYPE_RALLY]
)
def test_the_mission_is_empty(rig, mtype):
    (count,) = of_kind(rig.exchange(rig.enc.mission_request_list_encode(1, 1, mtype)), "MISSION_COUNT")
    assert count.count == 0 and count.mission_type == mtype and count.target_system == 245
    (ack,) = of_kind(rig.exchange(rig.enc.mission_clear_all_encode(1, 1, mtype)), "MISSION_ACK")
    assert ack.type == MAV.MAV_MISSION_ACCEPTED and ack.mission_type == mtype
    assert rig.exchange(rig.enc.mission_ack_encode(1, 1, MAV.MAV_MISSION_ACCEPTED, mtype)) == []  # download done


def test_mission_upload_is_refused_clearly(rig):
    back = rig.exchange(rig.enc.mission_count_encode(1, 1, 3, MAV.MAV_MISSION_TYPE_MISSION))
    (ack,) = of_kind(back, "MISSION_ACK")
    assert ack.type == MAV.MAV_MISSION_UNSUPPORTED
    assert rig.texts(back) == [(MAV.MAV_SEVERITY_WARNING, "mission upload of 3 items refused: no mission storage")]
    (ack,) = of_kind(rig.exchange(rig.enc.mission_count_encode(1, 1, 0, MAV.MAV_MISSION_TYPE_MISSION)), "MISSION_ACK")
    assert ack.type == MAV.MAV_MISSION_ACCEPTED  # an empty upload is a clear
    (ack,) = of_kind(rig.exchange(rig.enc.mission_request_int_encode(1, 1, 0, 0)), "MISSION_ACK")
    assert ack.type == MAV.MAV_MISSION_INVALID_SEQUENCE
