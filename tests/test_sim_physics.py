"""The simulated multirotor flies like one under PX4: JSBSim rigid body, motors, wind, contacts."""

from __future__ import annotations

import math

import numpy as np

from companion.control.response import PX4_DEFAULT
from companion.scenario import SCENARIO_DIR, load_scenario
from companion.settings import parse_model
from sim_bridge.sim.fleet import Wind
from sim_bridge.sim.setpoint import Target
from sim_bridge.sim.simulator import TICK_S, Simulator
from sim_bridge.sim.vehicle import Result
from tests.flight_rig import Rig


def test_velocity_step_follows_px4s_identified_response():
    """A 1 m/s step answered as PX4 SIH answers it: companion.control.response's model (fitted to PX4 SIH's
    recordings within 0.069 m/s rms) predicts the simulated vehicle's speed within that much."""
    rig = Rig()
    rig.airborne(3.0)
    rig.offboard()
    trace: list[tuple[float, float]] = []
    start = rig.t
    rig.run(5.0, (0.0, 1.0, 0.0), each=lambda t: trace.append((t - start, rig.v.vel[1])))
    t, north = np.array(trace).T
    model = np.array([PX4_DEFAULT.discrete(s - PX4_DEFAULT.delay)[1][1] if s > PX4_DEFAULT.delay else 0.0 for s in t])
    assert np.sqrt(np.mean((north - model) ** 2)) < 0.069
    assert north[0] < 0.2 and north.max() < 1.0  # it does not teleport, and the integrator is slow: no overshoot


def test_hover_holds_altitude_and_tilt_follows_acceleration():
    rig = Rig()
    rig.airborne(5.0)
    z: list[float] = []
    rig.run(20.0, each=lambda _t: z.append(rig.v.pos[2]))
    assert max(abs(np.array(z) - 5.0)) < 0.2
    rig.offboard()
    pitch: list[float] = []
    rig.run(0.6, (0.0, 2.0, 0.0), each=lambda _t: pitch.append(rig.v.attitude()[1]))
    assert min(pitch) < -math.radians(5)  # nose down to accelerate north (the vehicle faces north)


def test_one_motor_off_loses_control_and_falls():
    rig = Rig()
    rig.airborne(5.0)
    rig.v.params.failure_injection = 1
    assert rig.v.inject_failure("motor", off=True, instance=1) == Result.ACCEPTED
    tilt: list[float] = []
    rig.run(4.0, each=lambda _t: tilt.append(max(abs(a) for a in rig.v.attitude()[:2])))
    assert max(tilt) > math.radians(60)  # a quad cannot hold attitude on three rotors
    assert rig.v.pos[2] < 1.0  # it came down


def test_steady_wind_pushes_but_hold_keeps_position():
    rig = Rig(wind=Wind.from_heading(3.0, 270.0))  # 3 m/s from the west
    rig.airborne(5.0)
    anchor = rig.v.target().pos  # hold's position (the takeoff's): the wind has pushed it off already
    off: list[float] = []
    roll: list[float] = []
    rig.run(20.0, each=lambda _t: (off.append(np.linalg.norm(rig.v.pos - anchor)), roll.append(rig.v.attitude()[0])))
    assert 0.1 < max(off) < 1.0  # SIH's drag: 3 N on 1 kg, until the slow velocity integrator takes it
    assert max(off[-50:]) < 0.15  # then hold is back at its position
    assert np.mean(roll[-50:]) < -math.radians(1)  # leaning west, into the wind (facing north: roll left)


def test_turbulence_shakes_the_vehicle():
    calm, gusty = Rig(), Rig(wind=Wind.from_heading(5.0, 0.0, "moderate"))
    spread = []
    for rig in (calm, gusty):
        rig.airborne(5.0)
        speed: list[float] = []
        rig.run(10.0, each=lambda _t, r=rig, out=speed: out.append(np.hypot(*r.v.vel[:2])))
        spread.append(np.mean(speed))
    assert spread[1] > 0.01 and spread[1] > 20 * spread[0], spread  # gusts keep moving it, calm air does not


def _two_vehicle_sim(world: dict) -> Simulator:
    data = load_scenario(SCENARIO_DIR / "open-field.toml").model_dump()
    data["swarm"] = {"drones": 2, "start_positions": [[0.0, 0.0], [4.0, 0.0]]}
    data.update(world)
    return Simulator(parse_model(type(load_scenario(SCENARIO_DIR / "open-field.toml")), data, "test"), base_port=31900)


def _fly(sim: Simulator, seconds: float, setpoints: dict[int, tuple[float, float, float]]) -> None:
    for _ in range(round(seconds / TICK_S)):
        now = sim.fleet.t + TICK_S
        for i, sp in setpoints.items():
            sim.vehicles[i].velocity_setpoint(now, np.array(sp))
        sim.tick(now)


def _take_off(sim: Simulator) -> None:
    for v in sim.vehicles:
        assert v.arm(sim.fleet.t) == Result.ACCEPTED and v.takeoff(sim.fleet.t, 3.0) == Result.ACCEPTED
    _fly(sim, 9.0, {})
    for v in sim.vehicles:
        assert v.set_mode("offboard", sim.fleet.t) != Result.ACCEPTED  # no stream yet
    _fly(sim, 1.2, dict.fromkeys(range(len(sim.vehicles)), (0.0, 0.0, 0.0)))
    for v in sim.vehicles:
        assert v.set_mode("offboard", sim.fleet.t) == Result.ACCEPTED


def test_vehicles_that_touch_crash_and_fall():
    sim = _two_vehicle_sim({})
    events: list[str] = []
    sim._log = events.append
    _take_off(sim)
    _fly(sim, 6.0, {0: (1.0, 0.0, 0.0), 1: (-1.0, 0.0, 0.0)})
    assert [(c.kind, c.ids) for c in sim.contact_log] == [("vehicle", (0, 1))]
    assert all(v.crashed and not v.armed for v in sim.vehicles)
    assert any("crashed: collision with vehicle 2" in e for e in events)
    _fly(sim, 3.0, {})
    assert all(v.on_ground for v in sim.vehicles)
    assert sim.vehicles[0].arm(sim.fleet.t) == Result.DENIED  # a crashed vehicle stays down


def test_vehicle_that_touches_a_wall_crashes():
    wall = [[1.5, -3.0], [2.0, -3.0], [2.0, 3.0], [1.5, 3.0]]
    sim = _two_vehicle_sim({"obstacles": [{"polygon": wall}]})
    sim.vehicles[1].home[:] = (4.0, 0.0, 0.0)
    _take_off(sim)
    _fly(sim, 3.0, {0: (1.0, 0.0, 0.0), 1: (0.0, 0.0, 0.0)})
    assert [(c.kind, c.ids) for c in sim.contact_log] == [("obstacle", (0,))]
    assert sim.vehicles[0].crashed and not sim.vehicles[1].crashed


def test_offboard_position_and_acceleration_setpoints_are_flown():
    rig = Rig()
    rig.airborne(3.0)
    rig.offboard()
    goal = np.array([4.0, -2.0, 4.0])
    for _ in range(round(8.0 / TICK_S / 2)):  # a position setpoint at 25 Hz
        rig.v.offboard_setpoint(rig.t, Target.position(goal))
        rig.run(2 * TICK_S)
    assert np.linalg.norm(rig.v.pos - goal) < 0.15 and np.linalg.norm(rig.v.vel) < 0.1
    for _ in range(round(1.0 / TICK_S / 2)):  # then acceleration alone: 1 m/s^2 east, open loop
        rig.v.offboard_setpoint(rig.t, Target(acc=np.array([1.0, 0.0, 0.0])))
        rig.run(2 * TICK_S)
    drag = 1.0  # SIH_KDV / SIH_MASS, 1/s: after 1 s of 1 m/s^2 against it, 1 - e^-1 m/s
    assert abs(rig.v.vel[0] - (1.0 - math.exp(-drag))) < 0.15 and abs(rig.v.vel[1]) < 0.2
