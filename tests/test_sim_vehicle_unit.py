"""The simulated vehicle's PX4 state machine on an explicit clock (no sockets, no real time)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_bridge.lidar import Lidar
from sim_bridge.vehicle import LandedState, Result, Vehicle

DT = 0.025


def run(
    v: Vehicle, t: float, seconds: float, setpoint: tuple[float, float, float] | None = None, yaw: float | None = None
) -> float:
    """Advance the vehicle, streaming an ENU velocity setpoint at 20 Hz when given; returns the new time."""
    end = t + seconds
    while t < end - 1e-9:
        if setpoint is not None and round(t / DT) % 2 == 0:
            v.velocity_setpoint(t, np.array(setpoint), yaw=yaw)
        t += DT
        v.step(DT, t)
    return t


def airborne(z: float = 3.0) -> tuple[Vehicle, float]:
    v = Vehicle((2.0, -1.0))
    assert v.arm(0.0) == Result.ACCEPTED
    assert v.takeoff(0.0, z) == Result.ACCEPTED
    t = run(v, 0.0, 8.0)
    assert v.mode == "hold" and abs(v.pos[2] - z) < 0.1
    return v, t


def test_takeoff_default_height_and_landed_states():
    v = Vehicle((0.0, 0.0))
    assert v.landed_state == LandedState.ON_GROUND
    v.arm(0.0)
    assert v.takeoff(0.0, math.nan) == Result.ACCEPTED
    assert v.landed_state == LandedState.TAKEOFF
    t = run(v, 0.0, 1.0)
    assert 0.6 < v.pos[2] < 1.1  # ~1 m/s climb
    t = run(v, t, 6.0)
    assert v.mode == "hold" and abs(v.pos[2] - 2.5) < 0.05 and v.landed_state == LandedState.IN_AIR


def test_auto_disarm_without_takeoff():
    v = Vehicle((0.0, 0.0))
    v.arm(0.0)
    t = run(v, 0.0, 9.5)
    assert v.armed
    run(v, t, 1.0)
    assert not v.armed


def test_arming_needs_position_fix():
    v = Vehicle((0.0, 0.0))
    v.position_fix = False
    assert v.arm(0.0) == Result.DENIED and not v.armed
    assert v.arm(0.0, force=True) == Result.ACCEPTED


def test_offboard_admission_follow_and_loss_failsafe():
    v, t = airborne()
    assert v.set_mode("offboard", t) == Result.TEMPORARILY_REJECTED and v.mode == "hold"
    t = run(v, t, 0.6, (0.0, 0.0, 0.0))
    assert v.set_mode("offboard", t) == Result.TEMPORARILY_REJECTED  # stream too young
    t = run(v, t, 0.6, (0.0, 0.0, 0.0))
    assert v.set_mode("offboard", t) == Result.ACCEPTED
    t = run(v, t, 3.0, (1.0, 0.5, 0.0), yaw=math.radians(60))
    assert np.allclose(v.vel, (1.0, 0.5, 0.0), atol=0.02)
    assert abs(v.heading - math.radians(60)) < 0.02
    stop = t
    while v.mode == "offboard":
        t = run(v, t, DT)
    assert 0.9 <= t - stop <= 1.1 and v.mode == "posctl"  # COM_OF_LOSS_T after the last setpoint
    held = v.pos.copy()
    t = run(v, t, 4.0)
    assert np.linalg.norm(v.pos - held) < 0.6 and np.linalg.norm(v.vel) < 0.05  # stops and holds


def test_disarmed_mode_change_always_accepted():
    v = Vehicle((0.0, 0.0))
    assert v.set_mode("offboard", 0.0) == Result.ACCEPTED and v.mode == "offboard"
    assert v.set_mode("manual", 0.0) == Result.ACCEPTED


def test_land_disarms_on_touchdown_and_refuses_disarm_in_flight():
    v, t = airborne(2.0)
    assert v.disarm(t) == Result.DENIED and v.armed
    assert v.set_mode("land", t) == Result.ACCEPTED
    t = run(v, t, 1.0)
    assert v.landed_state == LandedState.LANDING and -0.75 < v.vel[2] < -0.6
    t = run(v, t, 3.0)
    assert not v.armed and v.pos[2] == 0.0 and v.landed_state == LandedState.ON_GROUND and v.mode == "hold"
    assert v.arm(t) == Result.ACCEPTED  # ready to fly again


def test_no_arming_in_a_landing_mode():
    v = Vehicle((0.0, 0.0))
    for mode in ("land", "rtl", "manual"):
        v.set_mode(mode, 0.0)
        assert v.arm(0.0) == Result.DENIED and not v.armed
    v.set_mode("hold", 0.0)
    assert v.arm(0.0) == Result.ACCEPTED


def test_rtl_returns_to_home_and_lands():
    v, t = airborne(3.0)
    t = run(v, t, 1.2, (0.0, 0.0, 0.0))
    assert v.set_mode("offboard", t) == Result.ACCEPTED
    t = run(v, t, 4.0, (1.5, 1.5, 0.0))
    assert np.linalg.norm(v.pos[:2] - v.home[:2]) > 5.0
    assert v.set_mode("rtl", t) == Result.ACCEPTED
    t = run(v, t, 30.0)
    assert not v.armed and np.linalg.norm(v.pos[:2] - v.home[:2]) < 0.35 and v.pos[2] == 0.0


def test_local_ned_is_relative_to_start():
    v, _ = airborne(4.0)
    p, _vel = v.local_ned()
    assert np.allclose(p, (0.0, 0.0, -4.0), atol=0.1)


@pytest.mark.parametrize(
    ("sector", "expected"), [(0, 2.0), (9, 2.0 / math.cos(math.radians(45))), (18, None), (36, None)]
)
def test_lidar_sectors_are_bearings_from_north(sector, expected):
    wall = np.array([[-10.0, 2.0], [10.0, 2.0], [10.0, 2.5], [-10.0, 2.5]])  # 2 m north of the origin
    lid = Lidar([wall], sensing_range=5.0)
    cm = lid.distances_cm(np.array([0.0, 0.0, 3.0]))
    if expected is None:
        assert cm[sector] == lid.max_cm + 1
    else:
        assert abs(cm[sector] / 100.0 - expected) < 0.01
