"""The simulated vehicle's PX4 state machine on an explicit clock (no sockets, no real time)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.control.response import PX4_DEFAULT
from sim_bridge.sim.lidar import Lidar
from sim_bridge.sim.simulator import TICK_S
from sim_bridge.sim.vehicle import LandedState, Result, Vehicle
from tests.flight_rig import Rig, heading_error


def airborne(z: float = 3.0) -> Rig:
    rig = Rig([(2.0, -1.0)])
    rig.airborne(z)
    return rig


def test_takeoff_default_height_and_landed_states():
    rig = Rig()
    v = rig.v
    rig.run(0.5)
    assert v.landed_state == LandedState.ON_GROUND and v.on_ground and abs(v.pos[2]) < 0.01  # sits on its feet
    v.arm(rig.t)
    assert v.takeoff(rig.t, math.nan) == Result.ACCEPTED
    assert v.landed_state == LandedState.TAKEOFF
    rig.run(v.params.spoolup_s)
    assert abs(v.pos[2]) < 0.01  # PX4 spools the motors up first (COM_SPOOLUP_TIME)
    climb: list[float] = []
    rig.run(v.params.takeoff_ramp_s, each=lambda _t: climb.append(v.vel[2]))
    assert v.pos[2] > 0.02 and v.vel[2] > 0.3 and climb[0] < 0.05  # lifting off in the ramp (MPC_TKO_RAMP_T)
    rig.run(6.0, each=lambda _t: climb.append(v.vel[2]))
    assert max(climb) <= v.params.takeoff_speed + 0.05  # at most MPC_TKO_SPEED
    assert v.mode == "hold" and abs(v.pos[2] - 2.5) < 0.12 and v.landed_state == LandedState.IN_AIR


def test_auto_disarm_without_takeoff():
    rig = Rig()
    rig.v.arm(rig.t)
    rig.run(9.5)
    assert rig.v.armed
    rig.run(1.0)
    assert not rig.v.armed and "auto-disarm: no takeoff within COM_DISARM_PRFLT" in rig.events


def test_arming_needs_position_fix():
    rig = Rig()
    v = rig.v
    v.inject_failure("gps", off=True)
    assert v.arm(0.0) == Result.DENIED and not v.armed
    assert v.arm(0.0, force=True) == Result.ACCEPTED


def test_offboard_admission_follow_and_loss_failsafe():
    rig = airborne()
    v = rig.v
    assert v.set_mode("offboard", rig.t) == Result.TEMPORARILY_REJECTED and v.mode == "hold"
    rig.run(0.1, (0.0, 0.0, 0.0))
    assert v.set_mode("offboard", rig.t) == Result.ACCEPTED  # one recent setpoint suffices (PX4 OffboardChecks)
    rig.run(6.0, (1.0, 0.5, 0.0), yaw=math.radians(60))
    _, bd = PX4_DEFAULT.discrete(6.0 - PX4_DEFAULT.delay)  # PX4's identified velocity response after 6 s
    assert np.allclose(v.vel, (bd[1], 0.5 * bd[1], 0.0), atol=0.05)
    assert heading_error(v.heading, math.radians(60)) < 0.03
    stop = rig.t - TICK_S  # the last setpoint went out on the previous tick at the latest
    while v.mode == "offboard":
        rig.run(TICK_S)
    assert 0.9 <= rig.t - stop <= 1.15 and v.mode == "posctl"  # COM_OF_LOSS_T after the last setpoint
    held = v.pos.copy()
    rig.run(5.0)
    assert np.linalg.norm(v.pos - held) < 0.8 and np.linalg.norm(v.vel) < 0.1  # brakes and holds


def test_offboard_loss_action_follows_com_obl_rc_act():
    rig = airborne()
    rig.v.params.offboard_loss_action = 4  # land
    rig.offboard()
    rig.run(1.5)
    assert rig.v.mode == "land"


def test_disarmed_mode_change_always_accepted():
    v = Vehicle((0.0, 0.0))
    assert v.set_mode("offboard", 0.0) == Result.ACCEPTED and v.mode == "offboard"
    assert v.set_mode("manual", 0.0) == Result.ACCEPTED


def test_land_disarms_on_touchdown_and_refuses_disarm_in_flight():
    rig = airborne(2.0)
    v = rig.v
    assert v.disarm(rig.t) == Result.DENIED and v.armed
    assert v.set_mode("land", rig.t) == Result.ACCEPTED
    rig.run(1.5)
    assert v.landed_state == LandedState.LANDING and -0.8 < v.vel[2] < -0.6  # MPC_LAND_SPEED
    rig.run(3.0)
    assert not v.armed and abs(v.pos[2]) < 0.02 and v.landed_state == LandedState.ON_GROUND and v.mode == "hold"
    assert v.arm(rig.t) == Result.ACCEPTED  # ready to fly again


def test_no_arming_in_a_landing_mode():
    v = Vehicle((0.0, 0.0))
    for mode in ("land", "rtl", "manual"):
        v.set_mode(mode, 0.0)
        assert v.arm(0.0) == Result.DENIED and not v.armed
    v.set_mode("hold", 0.0)
    assert v.arm(0.0) == Result.ACCEPTED


def test_rtl_returns_to_home_and_lands():
    rig = airborne(3.0)
    v = rig.v
    assert v.params.set("RTL_RETURN_ALT", 5.0) is None  # PX4 SIH's 30 m would take a minute
    rig.offboard()
    rig.run(4.0, (1.5, 1.5, 0.0))
    assert np.linalg.norm(v.pos[:2] - v.home[:2]) > 5.0
    assert v.set_mode("rtl", rig.t) == Result.ACCEPTED
    rig.run(30.0)
    assert not v.armed and np.linalg.norm(v.pos[:2] - v.home[:2]) < 0.35 and abs(v.pos[2]) < 0.02


def test_local_ned_is_relative_to_start():
    rig = airborne(4.0)
    p, _vel = rig.v.local_ned()
    assert np.allclose(p, (0.0, 0.0, -4.0), atol=0.15)


def test_gps_loss_in_flight_lands():
    rig = airborne(3.0)
    rig.offboard()
    assert rig.v.inject_failure("gps", off=True) == Result.ACCEPTED
    rig.run(0.1)
    assert rig.v.mode == "land"
    rig.run(8.0)
    assert not rig.v.armed and rig.v.on_ground


def test_critical_battery_lands():
    rig = airborne(3.0)
    rig.v.params.battery_drain_s, rig.v.params.battery_min_pct = 12.0, 5.0  # PX4 SITL's SIM_BAT_DRAIN / _MIN_PCT
    assert rig.v.params.battery_action == 3  # SITL's default: RTL at critical
    assert rig.v.params.set("COM_LOW_BAT_ACT", 2) is None  # land
    rig.run(12.0)
    assert any(e.startswith("battery low") for e in rig.events)
    assert any(e.startswith("battery critical") for e in rig.events) and rig.v.mode == "land"
    rig.run(6.0)
    assert not rig.v.armed and rig.v.on_ground and rig.v.battery.remaining == 0.05  # stops at SIM_BAT_MIN_PCT
    assert rig.v.arm(rig.t) == Result.DENIED  # preflight check: battery critical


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
