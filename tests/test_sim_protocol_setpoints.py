"""Offboard setpoints per type_mask and frame, as PX4 turns them into the trajectory setpoint it flies.

The vehicle is armed and in offboard (through MAVLink, after a setpoint stream, as PX4
requires), so `vehicle.target()` is what the controller would fly after each frame.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_bridge.sim.setpoint_decode import MAX_ACCEL, MAX_SPEED
from tests.protocol_rig import GEO, HOME, MAV, Rig, mavlink

BASE = 30000
VEL_YAW, VEL_YAW_RATE = 0x09C7, 0x05C7
POS_ONLY = 0x0DF8  # position; velocity, acceleration, yaw and yaw rate ignored
ACC_ONLY = 0x0C3F
POS_VEL_ACC_YAW = 0x0800
HERE = np.array([HOME[0] + 4.0, HOME[1] - 1.0, 6.0])  # in flight, 4 m east and 1 m south of home


@pytest.fixture
def rig():
    r = Rig(BASE, heading=0.0)
    r.place(tuple(HERE))
    r.vehicle.body.on_ground = False
    for _ in range(24):  # 1.2 s of a 20 Hz hover stream, then offboard, as a companion does it
        r.send(local(VEL_YAW, v=(0.0, 0.0, 0.0), yaw=0.0))
        r.pump(0.05)
    assert r.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1)[0] == MAV.MAV_RESULT_ACCEPTED
    assert r.command(MAV.MAV_CMD_DO_SET_MODE, 1, 6, 0)[0] == MAV.MAV_RESULT_ACCEPTED
    assert r.vehicle.mode == "offboard"
    yield r
    r.close()


def local(mask, p=(0.0, 0.0, 0.0), v=(0.0, 0.0, 0.0), a=(0.0, 0.0, 0.0), yaw=0.0, rate=0.0, frame=1, target=1):
    return mavlink.MAVLink_set_position_target_local_ned_message(0, target, 1, frame, mask, *p, *v, *a, yaw, rate)


def fly(rig: Rig, msg):
    rig.send(msg)
    rig.pump(0.05)
    return rig.vehicle.target()


def nan_at(x, idx):
    return all(math.isnan(x[i]) for i in idx)


def test_velocity_with_yaw_and_with_yaw_rate(rig):
    t = fly(rig, local(VEL_YAW, v=(1.0, -2.0, -0.5), yaw=1.0))
    assert np.allclose(t.vel, [-2.0, 1.0, 0.5]) and t.yaw == pytest.approx(1.0)
    assert nan_at(t.pos, range(3)) and nan_at(t.acc, range(3)) and math.isnan(t.yaw_rate)
    t = fly(rig, local(VEL_YAW_RATE, v=(0.0, 3.0, 0.0), yaw=2.0, rate=0.4))
    assert np.allclose(t.vel, [3.0, 0.0, 0.0]) and t.yaw_rate == pytest.approx(0.4) and math.isnan(t.yaw)
    assert rig.ep.stats["setpoints"] >= 2


def test_local_position_is_relative_to_the_vehicles_own_origin(rig):
    t = fly(rig, local(POS_ONLY, p=(10.0, -5.0, -3.0)))
    assert np.allclose(t.pos, [HOME[0] - 5.0, HOME[1] + 10.0, 3.0])
    assert nan_at(t.vel, range(3)) and math.isnan(t.yaw) and math.isnan(t.yaw_rate)


def test_position_with_velocity_and_acceleration_feed_forward(rig):
    t = fly(rig, local(POS_VEL_ACC_YAW, p=(1.0, 2.0, -4.0), v=(0.5, 0.0, 0.0), a=(0.0, 0.2, -0.1), yaw=-0.5))
    assert np.allclose(t.pos, [HOME[0] + 2.0, HOME[1] + 1.0, 4.0])
    assert np.allclose(t.vel, [0.0, 0.5, 0.0]) and np.allclose(t.acc, [0.2, 0.0, 0.1])
    assert t.yaw == pytest.approx(-0.5) and math.isnan(t.yaw_rate)


def test_acceleration_only_and_mixed_axes(rig):
    t = fly(rig, local(ACC_ONLY, a=(1.0, 0.0, 0.0)))
    assert np.allclose(t.acc, [0.0, 1.0, 0.0]) and nan_at(t.pos, range(3)) and nan_at(t.vel, range(3))
    # x, y position with a z velocity: z position, vx, vy, acceleration, yaw and yaw rate ignored
    t = fly(rig, local(0x0DDC, p=(2.0, 3.0, 99.0), v=(9.0, 9.0, -1.0)))
    assert np.allclose(t.pos[:2], [HOME[0] + 3.0, HOME[1] + 2.0]) and math.isnan(t.pos[2])
    assert nan_at(t.vel, (0, 1)) and t.vel[2] == pytest.approx(1.0)


def test_body_frame_turns_with_heading_and_offsets_from_here(rig):
    rig.place(tuple(HERE), heading=math.pi / 2)  # facing east
    t = fly(rig, local(VEL_YAW_RATE, v=(2.0, 1.0, -0.5), frame=MAV.MAV_FRAME_BODY_NED))
    assert np.allclose(t.vel, [2.0, -1.0, 0.5], atol=1e-9)  # forward = east, right = south
    t = fly(rig, local(POS_ONLY, p=(3.0, 0.0, -1.0), frame=MAV.MAV_FRAME_BODY_NED))
    assert np.allclose(t.pos, HERE + [3.0, 0.0, 1.0], atol=1e-9)
    t = fly(rig, local(POS_ONLY, p=(3.0, 0.0, -1.0), frame=MAV.MAV_FRAME_LOCAL_OFFSET_NED))
    assert np.allclose(t.pos, HERE + [0.0, 3.0, 1.0])


def test_global_int_position_amsl_and_relative(rig):
    goal = np.array([HOME[0] + 20.0, HOME[1] - 7.0, 5.0])
    lat, lon, alt = GEO.to_geodetic(goal)
    for frame, z in ((MAV.MAV_FRAME_GLOBAL_INT, alt), (MAV.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 5.0)):
        msg = mavlink.MAVLink_set_position_target_global_int_message(
            0, 1, 1, frame, POS_ONLY, round(lat * 1e7), round(lon * 1e7), z, 0, 0, 0, 0, 0, 0, 0, 0
        )
        t = fly(rig, msg)
        assert np.allclose(t.pos, goal, atol=0.02), (frame, t.pos)


@pytest.mark.parametrize(
    ("msg", "why"),
    [
        (local(VEL_YAW | 0x200, v=(1.0, 0.0, 0.0)), "force"),
        (local(0x0DFF), "mask"),  # nothing set
        (local(0x0DFD, p=(1.0, 2.0, 3.0)), "mask"),  # x without y
        (local(0x0DE7, v=(1.0, 1.0, 0.0)), "mask"),  # no vertical setpoint at all
        (local(VEL_YAW, v=(math.nan, 0.0, 0.0)), "nonfinite"),
        (local(VEL_YAW, v=(0.0, 0.0, 0.0), yaw=math.inf), "nonfinite"),
        (local(POS_ONLY, p=(20_000.0, 0.0, -5.0)), "far"),
        (local(VEL_YAW, v=(1.0, 0.0, 0.0), frame=MAV.MAV_FRAME_GLOBAL), "frame"),
    ],
    ids=["force", "empty-mask", "x-without-y", "no-z", "nan-velocity", "inf-yaw", "too-far", "global-frame"],
)
def test_unusable_setpoints_are_ignored_and_counted(rig, msg, why):
    before = fly(rig, local(VEL_YAW, v=(0.5, 0.5, 0.0), yaw=0.25))
    after = fly(rig, msg)
    assert rig.ep.stats[f"setpoint_ignored_{why}"] == 1
    assert np.array_equal(after.vel, before.vel) and after.yaw == before.yaw  # still flying the last good one


def test_ignored_fields_may_hold_garbage_and_absurd_magnitudes_are_clamped(rig):
    t = fly(rig, local(VEL_YAW, p=(math.nan, math.inf, 1e30), v=(0.0, 1.0, 0.0), a=(math.nan,) * 3))
    assert np.allclose(t.vel, [1.0, 0.0, 0.0])
    t = fly(rig, local(VEL_YAW, v=(300.0, 400.0, 0.0), yaw=7.0))
    assert np.linalg.norm(t.vel) == pytest.approx(MAX_SPEED) and np.allclose(t.vel / MAX_SPEED, [0.8, 0.6, 0.0])
    assert t.yaw == pytest.approx(7.0 - 2 * math.pi)  # wrapped into [-pi, pi)
    t = fly(rig, local(ACC_ONLY, a=(0.0, 0.0, -1e6)))
    assert np.allclose(t.acc, [0.0, 0.0, MAX_ACCEL])
    assert rig.ep.stats["setpoint_clamped"] == 2


def test_setpoint_for_another_system_is_not_flown(rig):
    before = fly(rig, local(VEL_YAW, v=(0.5, 0.0, 0.0)))
    after = fly(rig, local(VEL_YAW, v=(5.0, 0.0, 0.0), target=2))
    assert rig.ep.stats["other_system"] == 1 and np.array_equal(after.vel, before.vel)
