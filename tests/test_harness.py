"""The in-process harness itself: plant, lidar, delays, determinism, scoring agreement, command line."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from companion.control.erc import ErcController
from companion.flight.lifecycle import Want
from companion.flight.state import FlightMode, VehicleState
from companion.geometry import polygon_edges, ray_distances
from companion.scenario import ObstacleSpec, load_scenario
from sim_bridge.eval import harness
from sim_bridge.eval.harness import PLANT_RESPONSE, Plant, PointMasses, fly, fly_many, plant_step
from sim_bridge.eval.loop import cast_rays, reported
from sim_bridge.sim.estimate import GRADES, EstimateError

SCENARIOS = Path(__file__).resolve().parent.parent / "configs" / "scenarios"
OPEN = load_scenario(SCENARIOS / "open-field.toml").with_positioning("ideal")  # the harness's mechanics, exactly
PASSAGE = load_scenario(SCENARIOS / "thesis-passage-1.toml")


@pytest.fixture(scope="module")
def open_flight():
    return fly(OPEN, "erc", seed=2)


def test_vectorised_lidar_matches_the_geometry_module():
    edges = polygon_edges(PASSAGE.polygons())
    angles = np.linspace(0.0, 2.0 * np.pi, 72, endpoint=False)
    origins = np.random.default_rng(0).uniform([-8.0, -1.0, 5.0], [20.0, 7.0, 5.0], (40, 3))
    got = cast_rays(origins, angles, edges, 3.0)
    want = np.array([ray_distances(p, angles, edges, 3.0) for p in origins])
    assert np.array_equal(np.isinf(got), np.isinf(want))
    assert np.allclose(got[np.isfinite(got)], want[np.isfinite(want)])
    assert np.isfinite(got).any() and np.isinf(got).any()


def test_plant_follows_the_identified_px4_response_and_bounds_the_acceleration():
    """The lagged plant is companion.control.response's model: its 0.15 s delay, then the closed loop's
    exact step response (expm), within the explicit integration's error; a large step is clipped."""
    plant = PointMasses(np.zeros((2, 3)), 0.1, PLANT_RESPONSE, 3.0, 4.0, 50, 0)
    plant.setpoints([np.array([0.5, 0.0, 0.0]), np.array([5.0, 0.0, 0.0])], 0.0)
    vs = []
    for k in range(30):  # 3 s
        prev = plant.state.vel.copy()
        plant.run_until(0.1 * (k + 1))
        vs.append(plant.state.vel[0, 0])
        assert np.all(np.linalg.norm(plant.state.vel - prev, axis=1) <= 3.0 * 0.1 + 1e-9)
    ad, bd = PLANT_RESPONSE.discrete(3.0 - PLANT_RESPONSE.delay)
    assert vs[-1] == pytest.approx((bd * 0.5)[1], abs=5e-3)
    assert vs[0] < 0.5 * (1 - np.exp(-0.1 / 0.3))  # slower than the old 0.3 s lag, the delay first
    ideal = plant_step(
        Plant(np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, 3))), np.ones((1, 3)), 0.1, None, 3.0, 4.0
    )
    assert np.array_equal(ideal.vel, np.ones((1, 3))) and np.allclose(ideal.pos, 0.1)


def test_the_velocity_loop_flies_on_the_estimate_as_px4_does():
    """PX4 holds its estimated velocity at the setpoint: told 1 m/s east with an estimate 0.1 m/s fast, the
    vehicle settles at 0.9 m/s (and the core's copy of PX4's integrator, summed from the reports, stays PX4's)."""

    class Fast:
        position = np.zeros(3)
        velocity = np.array([0.1, 0.0, 0.0])

    plant = PointMasses(np.zeros((1, 3)), 0.1, PLANT_RESPONSE, 3.0, 4.0, 5, 0, errors=[Fast()])
    plant.setpoints([np.array([1.0, 0.0, 0.0])], 0.0)
    for k in range(400):  # 40 s: the slow integrator pole (~0.15 /s) settles
        plant.run_until(0.1 * (k + 1))
    assert plant.state.vel[0] == pytest.approx([0.9, 0.0, 0.0], abs=0.01)


def test_a_drone_handed_to_its_autopilot_holds_where_it_was_by_its_estimate():
    """PX4's Hold keeps its estimated position, so the truth wanders with the estimate's error, not further. PX4
    SIH with stock EKF2, held 85 s: the truth up to 1.9 m from where the estimate hovered on average. Here, at
    gps-stock, 85 s for each of 5 vehicles: within 1.6 m, 0.65 m on average. A hold that only zeroed the
    velocity on that estimate random-walked off: 7.3 m, 5 m on average."""
    for seed in range(1, 6):
        error = EstimateError(GRADES["gps-stock"], (seed, 0))
        plant = PointMasses(np.array([[0.0, 0.0, 5.0]]), 0.1, PLANT_RESPONSE, 3.0, 4.0, 5, 0, errors=[error])
        plant.carry_out(0, Want("set_mode", FlightMode.HOLD), 0.0)
        held = plant.estimated()[0].copy()
        away = []
        for k in range(1, 851):
            plant.setpoints([np.array([1.0, 0.0, 0.0])], 0.1 * k)  # a stale offboard setpoint: not flown in hold
            plant.run_until(0.1 * k)
            error.step(0.1)
            away.append(np.linalg.norm(plant.state.pos[0] - held))
        assert max(away) < 2.5 and np.mean(away) < 1.0, (seed, max(away), np.mean(away))


def test_a_decision_the_machine_delays_is_no_overrun_in_an_evaluation(monkeypatch):
    """Simulated time does not wait for the wall clock: a decision that took 0.15 s of it (here a sleep: the OS
    running something else) but no CPU is not the overrun that would brake the drone and then hold it."""
    real = harness.make_controller

    class Delayed:
        def __init__(self, inner):
            self.inner, self.name = inner, inner.name

        def decide(self, obs):
            time.sleep(0.15)
            return self.inner.decide(obs)

    monkeypatch.setattr(harness, "make_controller", lambda *a, **k: Delayed(real(*a, **k)))
    f = fly(OPEN.with_drones(1), "erc", time_limit=2.0)
    records = [row[0] for row in f.run.records]
    assert len(records) >= 19 and all(r.phase == "mission" and r.failsafe is None for r in records)


def test_erc_in_the_open_reaches_the_goal_and_the_metrics_agree_with_the_track(open_flight):
    f, sc = open_flight, open_flight.scenario
    m = f.metrics()
    assert f.done and m["reached_goal"] and m["success"]
    assert m["controller"] == "erc" and m["drones"] == 5 and m["scenario"] == "open-field"
    p = f.track.position
    # recompute by brute force from the track (separation in 3-D, as collisions)
    seps = [np.linalg.norm(p[:, i] - p[:, j], axis=1).min() for i in range(5) for j in range(i + 1, 5)]
    assert m["min_separation_m"] == pytest.approx(min(seps))
    first = next(k for k in range(len(f.track.t)) if np.all(p[k, :, 0] >= sc.mission.goal_line))
    assert m["travel_time_s"] == pytest.approx(f.track.t[first])
    assert f.travel_time() == pytest.approx(f.track.t[first])
    assert m["min_obstacle_clearance_m"] is None  # no walls in the open field
    # the track is every substep, the ticks every 0.1 s, and it stops soon after the goal
    assert np.allclose(np.diff(f.track.t), 0.02) and np.allclose(np.diff(f.t), 0.1)
    assert np.array_equal(f.track.position[::5], f.positions)
    assert f.t[-1] - f.track.t[first] <= 0.6 + 1e-9
    assert np.all(f.track.mode == "offboard") and f.track.armed.all()
    # a formed-up pentagon in the open: the helper sees open ticks and a small error there
    assert f.open_field_mask().sum() > 50
    assert f.open_field_formation_error() < 0.1
    flying = np.array([[r.phase == "mission" for r in row] for row in f.run.records])
    assert flying[0].all() and np.all(f.statuses == "ok")
    assert np.all(f.solve_times[flying] > 0.0)  # (past the goal nothing is solved: nothing would use it)
    assert f.traces[0].d_ref == pytest.approx(1.0) and not f.traces[0].tailgating.any()


def test_the_same_seed_flies_the_same_flight(open_flight):
    again = fly(OPEN, "erc", seed=2, time_limit=5.0)
    k = len(again.t)
    assert np.array_equal(again.positions, open_flight.positions[:k])
    other = fly(OPEN, "erc", seed=3, time_limit=0.2)
    assert not np.allclose(other.positions[0], open_flight.positions[0])  # another random start
    noisy = [fly(PASSAGE, "erc", seed=1, range_noise=0.05, time_limit=12.0) for _ in range(2)]
    assert np.array_equal(noisy[0].positions, noisy[1].positions)
    clean = fly(PASSAGE, "erc", seed=1, time_limit=12.0)
    assert not np.array_equal(noisy[0].widths, clean.widths)


@pytest.mark.parametrize("delay", [1, 3])
def test_neighbours_are_seen_delay_ticks_late(monkeypatch, delay):
    seen: dict[int, list] = {}
    original = ErcController.decide

    def recording(self, obs):
        seen.setdefault(self.setup.drone_id, []).append(obs)
        return original(self, obs)

    monkeypatch.setattr(ErcController, "decide", recording)
    f = fly(OPEN, "erc", seed=1, neighbour_delay=delay, time_limit=2.0)
    for k, obs in enumerate(seen[0]):
        assert obs.t == pytest.approx(f.t[k])
        if k < delay:
            assert obs.neighbours == ()
            continue
        assert sorted(nb.drone_id for nb in obs.neighbours) == [1, 2, 3, 4]
        for nb in obs.neighbours:
            assert nb.t == pytest.approx(f.t[k - delay])
            assert np.array_equal(nb.position, f.positions[k - delay, nb.drone_id])
            assert np.array_equal(nb.velocity, f.velocities[k - delay, nb.drone_id])
            assert nb.trajectory.shape == (15, 3) and nb.trajectory_dt > 0.0
            assert nb.mode == f.modes[k - delay, nb.drone_id] and nb.kappa == f.kappas[k - delay, nb.drone_id]


@pytest.mark.parametrize("delay", [0, 2])
def test_commands_take_effect_delay_ticks_late(delay):
    f = fly(OPEN, "erc", seed=1, response=None, command_delay=delay, time_limit=3.0)  # ideal plant: v = command
    assert np.all(f.velocities[: delay + 1] == 0.0)
    assert np.array_equal(f.velocities[delay + 1 :], f.commands[: len(f.t) - delay - 1])


def test_the_cores_see_the_estimate_at_the_scenarios_grade_and_the_track_keeps_the_truth():
    """The same seeded error as swarm-sim's vehicle i at (swarm.seed, i), stepped every tick; PX4's sigma."""
    sc = OPEN.with_positioning("gps-stock")
    f = fly(sc, "erc", seed=1, time_limit=3.0)
    grade = GRADES["gps-stock"]
    for i in range(sc.swarm.drones):
        e, want = EstimateError(grade, (1, i)), []
        for _ in f.t:
            want.append(e.position)
            e.step(0.1)
        assert np.allclose(f.positions[:, i] - f.track.position[::5, i], want, atol=1e-9)
    assert f.metrics()["positioning"] == "gps-stock"
    e = EstimateError(grade, (1, 0))
    told = reported(VehicleState(position=np.zeros(3)), e)
    assert told.position_sigma == grade.reported.sigma_h and np.array_equal(told.position, e.position)
    blind = VehicleState()
    assert reported(blind, e) is blind  # no fix: nothing to be off from


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="neighbour_delay"):
        fly(OPEN, "erc", neighbour_delay=0)
    with pytest.raises(ValueError, match="unknown controller"):
        fly(OPEN, "nope")


def test_a_process_pool_flies_the_same_flights(open_flight):
    flights = fly_many(OPEN, "erc", [2, 1], workers=2, time_limit=4.0)
    assert np.array_equal(flights[0].positions, open_flight.positions[: len(flights[0].t)])
    assert flights[1].scenario.swarm.seed == 1
    assert flights[0]._metrics is not None  # scored in the worker


def test_command_line_prints_a_line_per_seed_and_a_summary(capsys):
    with pytest.raises(SystemExit) as exit_:
        harness.main(["open-field", "--controller", "erc", "--seeds", "1-2", "--workers", "1"])
    out = capsys.readouterr().out.strip().splitlines()
    assert exit_.value.code == 0
    assert [line.split()[0] for line in out] == ["seed=1", "seed=2", "summary"]
    assert "success=True" in out[0] and "success 2/2" in out[2]


def test_command_line_bad_controller_is_one_line(capsys):
    with pytest.raises(SystemExit) as exit_:
        harness.main(["open-field", "--controller", "mpc9000"])
    err = capsys.readouterr().err.strip().splitlines()
    assert exit_.value.code == 2 and len(err) == 1 and "mpc9000" in err[0]


def test_the_stall_rule_watches_the_rearmost_drones_progress():
    def first_stall(rear_x) -> float | None:
        watch = harness.StallWatch(np.array([1.0, 0.0]), window_s=2.0, margin_m=0.5)
        for k in range(100):
            t = 0.1 * k
            pos = np.array([[rear_x(t), 0.0, 5.0], [rear_x(t) + 3.0, 1.0, 5.0]])  # the front drone is irrelevant
            if watch.stalled(t, pos):
                return t
        return None

    assert first_stall(lambda t: 0.3 * t) is None  # slow but steady: 0.6 m per window
    assert first_stall(lambda t: 0.3 * min(t, 3.0)) == pytest.approx(3.4)  # stops at 3 s: < 0.5 m gained from 3.4 s
    assert first_stall(lambda t: 0.0) == pytest.approx(2.0)  # never moves: stalled once a whole window has passed


def test_a_blocked_swarm_ends_as_stalled_and_a_free_one_at_the_goal(open_flight):
    assert open_flight.ended == "goal" and open_flight.done
    wall = ObstacleSpec(polygon=[(-4.0, -5.0), (-3.0, -5.0), (-3.0, 10.0), (-4.0, 10.0)])  # across the whole way
    blocked = OPEN.with_drones(3).model_copy(update={"obstacles": [wall]})
    f = fly(blocked, "erc", seed=1, response=None, stall_window_s=3.0, time_limit=40.0)
    assert f.ended == "stalled" and not f.done
    assert f.t[-1] < 10.0  # at the wall after about 3 s, then one window
    rear = f.positions[..., 0].min(axis=1)
    assert rear[-1] - rear[-31] < 0.5 and rear[-1] > -6.0  # it did fly up to the wall first
    assert fly(blocked, "erc", seed=1, response=None, stall_window_s=None, time_limit=5.0).ended == "time limit"
