"""Malformed input never takes a vehicle down: property-based frames through the endpoint and its socket.

Each property checks that nothing raises, that a counter says what happened to every
datagram, and afterwards that the vehicle still answers a valid command with sane state.
"""

from __future__ import annotations

import math

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from companion.link import px4
from sim_bridge.sim.setpoint_decode import MAX_ACCEL, MAX_RANGE, MAX_SPEED
from tests.protocol_rig import CLIENT_COMPID, CLIENT_SYSID, MAV, Rig, mavlink, of_kind

BASE = 31000
FAST = settings(deadline=None, suppress_health_check=[HealthCheck.too_slow])
ADDR = ("127.0.0.1", BASE)
COMMANDS = [MAV.MAV_CMD_COMPONENT_ARM_DISARM, MAV.MAV_CMD_NAV_TAKEOFF, MAV.MAV_CMD_NAV_LAND,
            MAV.MAV_CMD_NAV_RETURN_TO_LAUNCH, MAV.MAV_CMD_DO_SET_MODE, MAV.MAV_CMD_SET_MESSAGE_INTERVAL,
            MAV.MAV_CMD_REQUEST_MESSAGE, MAV.MAV_CMD_INJECT_FAILURE, MAV.MAV_CMD_GET_HOME_POSITION, 0, 65535]  # fmt: skip
WEIRD = st.one_of(
    st.floats(width=32),  # any float32, NaN and infinities included
    st.sampled_from([math.nan, math.inf, -math.inf, 3e38, -3e38, 1e-45, 0.0, 1.0, 21196.0]),
)


def dropped(rig: Rig) -> int:
    """Datagrams or frames thrown away before dispatch: bytes that do not parse, ids we do not know."""
    return rig.ep.stats["malformed"] + rig.ep.stats["unknown_id"]


def counted(rig: Rig) -> int:
    return dropped(rig) + rig.ep.stats["received"]


def assert_still_answers(rig: Rig) -> None:
    rig.read()
    result, back = rig.command(MAV.MAV_CMD_REQUEST_MESSAGE, MAV.MAVLINK_MSG_ID_HEARTBEAT)
    assert result == MAV.MAV_RESULT_ACCEPTED and of_kind(back, "HEARTBEAT")
    v = rig.vehicle
    assert np.all(np.isfinite(v.pos)) and not px4.mode_name(v.custom_mode).startswith("unknown")


def frame(rig: Rig, msg: mavlink.MAVLink_message) -> bytes:
    return msg.pack(rig.enc)


def command_long(rig: Rig, cmd: int, params, target: int = 1) -> bytes:
    return frame(rig, rig.enc.command_long_encode(target, 1, cmd, 0, *params))


def test_random_bytes_are_counted_and_dropped():
    rig = Rig(BASE)
    try:

        @settings(FAST, max_examples=2500)
        @given(st.one_of(st.binary(min_size=1, max_size=300), st.binary(max_size=300).map(lambda b: b"\xfd" + b)))
        def check(data: bytes) -> None:
            before = counted(rig)
            rig.ep.handle_datagram(data, ADDR, 1.0)
            assert counted(rig) > before  # malformed, or parsed into a message that was counted
            rig.read(wait=0.0)

        check()
        assert rig.ep.stats["malformed"] > 0
        assert_still_answers(rig)
    finally:
        rig.close()


def test_truncated_and_corrupted_frames_never_execute():
    rig = Rig(BASE)
    try:
        arm = command_long(rig, MAV.MAV_CMD_COMPONENT_ARM_DISARM, (1, 21196, 0, 0, 0, 0, 0))

        @settings(FAST, max_examples=1500)
        @given(st.data())
        def check(data) -> None:
            if data.draw(st.booleans()):
                bad = arm[: data.draw(st.integers(1, len(arm) - 1))]
            else:
                i = data.draw(st.integers(0, len(arm) - 1))
                bad = arm[:i] + bytes([arm[i] ^ data.draw(st.integers(1, 255))]) + arm[i + 1 :]
            before, received = dropped(rig), rig.ep.stats["received"]
            if data.draw(st.booleans()):
                rig.ep.handle_datagram(bad, ADDR, 1.0)
                back = rig.read(wait=0.0)
            else:
                rig.send_raw(bad)
                back = rig.pump()
            assert dropped(rig) > before and rig.ep.stats["received"] == received
            assert not rig.vehicle.armed and back == []

        check()
        assert_still_answers(rig)
    finally:
        rig.close()


def test_messages_for_other_systems_are_counted_not_acted_on():
    rig = Rig(BASE)
    try:

        @settings(FAST, max_examples=400)
        @given(st.integers(2, 255), st.sampled_from(["command", "setpoint", "param", "mission"]))
        def check(target: int, kind: str) -> None:
            msg = {
                "command": rig.enc.command_long_encode(
                    target, 1, MAV.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0
                ),
                "setpoint": rig.enc.set_position_target_local_ned_encode(0, target, 1, 1, 0x09C7, *[0.0] * 11),
                "param": rig.enc.param_request_list_encode(target, 1),
                "mission": rig.enc.mission_request_list_encode(target, 1, 0),
            }[kind]
            before = rig.ep.stats["other_system"]
            rig.ep.handle_datagram(frame(rig, msg), ADDR, 1.0)
            assert rig.ep.stats["other_system"] == before + 1 and rig.read(wait=0.0) == []
            assert not rig.vehicle.armed

        check()
        assert_still_answers(rig)
    finally:
        rig.close()


def test_absurd_setpoints_leave_a_finite_bounded_target():
    rig = Rig(BASE)
    try:
        rig.place((3.0, -2.0, 5.0))
        for _ in range(24):
            rig.send(rig.enc.set_position_target_local_ned_encode(0, 1, 1, 1, 0x09C7, *[0.0] * 11))
            rig.pump(0.05)
        assert rig.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1)[0] == MAV.MAV_RESULT_ACCEPTED
        assert rig.command(MAV.MAV_CMD_DO_SET_MODE, *px4.set_mode_params("offboard"))[0] == MAV.MAV_RESULT_ACCEPTED
        frames = st.sampled_from([0, 1, 3, 5, 6, 7, 8, 9, 12, 255])

        @settings(FAST, max_examples=1500)
        @given(st.integers(0, 0xFFFF), frames, st.lists(WEIRD, min_size=11, max_size=11), st.booleans())
        def check(mask: int, coord: int, f: list[float], is_global: bool) -> None:
            if is_global:
                lat, lon = (int(x) if math.isfinite(x) and abs(x) < 2**31 else 0 for x in f[:2])
                msg = rig.enc.set_position_target_global_int_encode(0, 1, 1, coord, mask, lat, lon, *f[2:])
            else:
                msg = rig.enc.set_position_target_local_ned_encode(0, 1, 1, coord, mask, *f)
            stats = rig.ep.stats
            before = stats["setpoints"] + sum(n for k, n in stats.items() if k.startswith("setpoint_ignored"))
            rig.now += 0.05
            rig.ep.handle_datagram(frame(rig, msg), ADDR, rig.now)
            after = stats["setpoints"] + sum(n for k, n in stats.items() if k.startswith("setpoint_ignored"))
            assert after == before + 1  # flown or ignored for a counted reason
            t = rig.vehicle.target()
            for vec in (t.pos, t.vel, t.acc):
                assert not np.any(np.isinf(vec))  # NaN means "not set"; nothing infinite gets through
            assert np.linalg.norm(np.nan_to_num(t.vel)) <= MAX_SPEED + 1e-6
            assert np.linalg.norm(np.nan_to_num(t.acc)) <= MAX_ACCEL + 1e-6
            assert np.linalg.norm(np.nan_to_num(t.pos - rig.vehicle.home)) <= MAX_RANGE
            assert not math.isinf(t.yaw) and not math.isinf(t.yaw_rate)

        check()
        assert rig.ep.stats["setpoints"] > 0 and rig.ep.stats["setpoint_ignored_nonfinite"] > 0
        assert_still_answers(rig)
    finally:
        rig.close()


def test_commands_with_bad_params_are_acked_not_accepted():
    rig = Rig(BASE)
    rig.vehicle.params.failure_injection = 1
    try:

        @settings(FAST, max_examples=1200)
        @given(st.sampled_from(COMMANDS), st.lists(WEIRD, min_size=7, max_size=7), st.booleans())
        def check(cmd: int, params: list[float], via_socket: bool) -> None:
            data = command_long(rig, cmd, params)
            if via_socket:
                rig.send_raw(data)
                back = rig.pump(0.01)
            else:
                rig.now += 0.01
                rig.ep.handle_datagram(data, ADDR, rig.now)
                back = rig.read(wait=0.0)
            acks = of_kind(back, "COMMAND_ACK")
            assert len(acks) == 1 and acks[0].command == cmd
            assert (acks[0].target_system, acks[0].target_component) == (CLIENT_SYSID, CLIENT_COMPID)
            if any(math.isinf(p) for p in params):
                assert acks[0].result != MAV.MAV_RESULT_ACCEPTED

        check()
        assert rig.ep.stats["command_bad_params"] > 0 and rig.ep.stats["bad_fields"] == 0
        assert_still_answers(rig)
    finally:
        rig.close()
