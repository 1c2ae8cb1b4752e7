"""The safety filter between controller and link: closed loops on the harness' lagged plant
(PX4's velocity loop, shaped by the core's `ResponseShaper`) at the 10 Hz control rate, each commanding
something unsafe."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from companion.control.response import ResponseShaper
from companion.control.types import NeighbourState, Observation
from companion.flight.drift import DriftTracker
from companion.flight.settings import SafetySection
from companion.geometry import polygon_edges, ray_distances
from companion.safety.filter import SafetyEnvelope, SafetyFilter
from companion.scenario import load_scenario
from sim_bridge.eval.harness import (
    PLANT_MAX_ACCEL_XY,
    PLANT_MAX_ACCEL_Z,
    PLANT_RESPONSE,
    Plant,
    PointMasses,
    fly,
    plant_step,
)

ENV = SafetyEnvelope()
DT, SUB = 0.1, 10
RAYS = np.linspace(0.0, 2.0 * np.pi, 72, endpoint=False)
PASSAGE = load_scenario(Path(__file__).resolve().parent.parent / "configs" / "scenarios" / "thesis-passage-1.toml")


def _loop(pos, commands, seconds, observe, env=ENV, silent=()):
    """Fly N drones each commanding `commands[i]` through the filter; returns the (T, N, 3) positions.

    Each command goes the way the flight core sends it: the filter, then the `ResponseShaper` that makes PX4's
    loop the lag the filter counts on, then the harness' plant (PX4's loop after its delay)."""
    guard = SafetyFilter(env)
    plant = PointMasses(np.array(pos, dtype=float), DT, PLANT_RESPONSE, PLANT_MAX_ACCEL_XY, PLANT_MAX_ACCEL_Z, SUB, 0)
    shapers = [ResponseShaper(PLANT_RESPONSE) for _ in pos]
    for k in range(int(seconds / DT)):
        now, p, v = k * DT, plant.state.pos, plant.state.vel
        cmds = []
        for i, shaper in enumerate(shapers):
            kept = guard.apply(observe(now, i, p, v), commands[i], silent).velocity
            cmds.append(shaper.shape(kept, v[i], now))
            shaper.sent(cmds[-1], now)
        plant.setpoints(cmds, now)
        plant.run_until(now + DT)
    return np.array(plant.samples_p)


def test_two_drones_commanded_head_on_at_2_mps_keep_the_minimum_separation():
    def observe(t, i, pos, vel):
        j = 1 - i
        return Observation(t, pos[i].copy(), vel[i].copy(), (NeighbourState(j, t, pos[j].copy(), vel[j].copy()),))

    track = _loop([[0.0, 0.0, 5.0], [10.0, 0.0, 5.0]], np.array([[2.0, 0, 0], [-2.0, 0, 0]]), 12.0, observe)
    gap = np.linalg.norm(track[:, 0] - track[:, 1], axis=1)
    assert gap.min() >= ENV.min_separation - 1e-3
    assert gap[-1] < ENV.min_separation + 0.1  # they were stopped at the limit, not turned away early


def test_a_drone_commanded_into_a_wall_stops_outside_it():
    wall = np.array([[5.0, -20.0], [6.0, -20.0], [6.0, 20.0], [5.0, 20.0]])
    edges = polygon_edges([wall])

    def observe(t, i, pos, vel):
        d = ray_distances(pos[i], RAYS, edges, 3.0)
        hit = np.isfinite(d)
        pts = pos[i, :2] + d[hit, None] * np.column_stack([np.cos(RAYS[hit]), np.sin(RAYS[hit])])
        return Observation(t, pos[i].copy(), vel[i].copy(), (), pts)

    track = _loop([[0.0, 0.0, 5.0]], np.array([[2.0, 0.4, 0.0]]), 10.0, observe)
    clearance = 5.0 - track[:, 0, 0] - ENV.radius
    assert clearance.min() > 0.0
    assert clearance[-1] < ENV.obstacle_margin + 0.1  # it came up to the wall
    assert track[-1, 0, 1] > 3.0  # and still slid along it, as commanded


def test_margins_grow_with_the_reported_position_uncertainty_so_the_truth_keeps_the_wall():
    """The autopilot's estimate is 0.3 m off towards a wall (2 sigma of a reported 0.15 m): told its sigma, the
    filter keeps the true body out of the wall; not told (sigma unknown), the estimate keeps it and the truth
    does not."""
    wall = np.array([[5.0, -20.0], [6.0, -20.0], [6.0, 20.0], [5.0, 20.0]])
    edges = polygon_edges([wall])
    bias = np.array([-0.3, 0.0, 0.0])  # the estimate lags the truth towards the wall

    def observer(sigma):
        def observe(t, i, pos, vel):
            seen = pos[i] + bias
            d = ray_distances(seen, RAYS, edges, 3.0)
            hit = np.isfinite(d)
            pts = seen[:2] + d[hit, None] * np.column_stack([np.cos(RAYS[hit]), np.sin(RAYS[hit])])
            return Observation(t, seen, vel[i].copy(), (), pts, position_sigma=sigma)

        return observe

    told = 5.0 - _loop([[0.0, 0.0, 5.0]], np.array([[1.0, 0.0, 0.0]]), 12.0, observer(0.15))[:, 0, 0] - ENV.radius
    blind = 5.0 - _loop([[0.0, 0.0, 5.0]], np.array([[1.0, 0.0, 0.0]]), 12.0, observer(0.0))[:, 0, 0] - ENV.radius
    assert told.min() > 0.0, f"the truth came {-told.min():.2f} m into the wall"
    assert told[-1] < ENV.obstacle_margin + 0.1  # it still came up to the wall: the margin is sigma's, no more
    assert blind.min() < -0.1  # without the sigma, the estimate's error is the truth's wall entry


def test_a_drone_commanded_out_of_the_geofence_stays_inside():
    fence = np.array([[-5.0, -5.0], [5.0, -5.0], [5.0, 5.0], [-5.0, 5.0]])
    env = SafetyEnvelope(geofence=fence)
    track = _loop(
        [[0.0, 0.0, 5.0]], np.array([[0.0, -3.0, 0.0]]), 8.0, lambda t, i, p, v: Observation(t, p[i], v[i]), env
    )
    assert track[:, 0, 1].min() > -5.0 + ENV.radius - 1e-3


def test_a_neighbour_handed_to_its_autopilot_ahead_is_not_counted_on_to_make_room():
    """Drone 1, 0.8 m ahead, flies at 1 m/s, then its companion hands it to the autopilot's hold: it brakes and no
    longer filters, while the state drone 0 hears (a tick late, as over the bus) still carries the plan it flew.
    Trusted to follow that plan and share the correction, drone 1 lets drone 0 close below the separation;
    seen as not cooperating (the bus's IN_MISSION bit), drone 0 stops in time."""

    def fly(trusted: bool) -> float:
        guard = SafetyFilter(ENV)
        pos, vel = np.array([[0.0, 0.0, 5.0], [0.8, 0.0, 5.0]]), np.array([[1.0, 0, 0], [1.0, 0, 0]])
        state = Plant(pos, vel, PLANT_RESPONSE.cruise_integrator(vel) * np.array([1.0, 1.0, 0.0]))
        heard = None
        gaps = []
        for k in range(40):
            t = k * DT
            held = t >= 1.0
            ahead = () if heard is None else (heard,)
            cmd0 = guard.apply(Observation(t, pos[0].copy(), vel[0].copy(), ahead), np.array([1.0, 0, 0])).velocity
            plan = pos[1] + np.outer(np.arange(1, 21) * DT, [1.0, 0.0, 0.0])  # its controller's, flown or not
            heard = NeighbourState(1, t, pos[1].copy(), vel[1].copy(), trajectory=plan, trajectory_dt=DT,
                                   cooperative=trusted or not held)  # fmt: skip
            cmds = np.array([cmd0, np.zeros(3) if held else np.array([1.0, 0, 0])])  # the hold brakes drone 1
            for _ in range(SUB):
                state = plant_step(state, cmds, DT / SUB, PLANT_RESPONSE, PLANT_MAX_ACCEL_XY, PLANT_MAX_ACCEL_Z)
                pos, vel = state.pos, state.vel
                gaps.append(float(np.linalg.norm(pos[1] - pos[0])))
        return min(gaps)

    assert fly(trusted=True) < ENV.min_separation - 0.05
    assert fly(trusted=False) >= ENV.min_separation - 0.01


def test_a_silent_neighbour_is_kept_clear_of_where_it_may_be():
    # drone 1 was heard hovering 4 m ahead, 3 s ago: its disc has grown by 1.5 m (the cap)
    last = NeighbourState(1, 0.0, np.array([4.0, 0.0, 5.0]), np.zeros(3))
    guard = SafetyFilter(ENV)
    obs = Observation(3.0, np.array([0.0, 0.0, 5.0]), np.zeros(3))
    fast = np.array([3.0, 0.0, 0.0])
    assert np.allclose(guard.apply(obs, fast).velocity, fast)  # not told of it, it would fly on
    kept = guard.apply(obs, fast, silent=(last,))
    assert kept.bound == ("silent 1",) and kept.velocity[0] < 3.0
    track = _loop([[0.0, 0.0, 5.0]], fast[None], 6.0, lambda t, i, p, v: Observation(3.0, p[i], v[i]), ENV, (last,))
    assert (4.0 - track[:, 0, 0]).min() >= ENV.min_separation + 1.5 - 0.05  # within a few cm at 3 m/s

    def at(x: float, t: float) -> float:
        return guard.apply(Observation(t, np.array([x, 0.0, 5.0]), np.zeros(3)), fast, (last,)).velocity[0]

    assert at(2.1, 3.0) < 0.0  # 1.9 m from its last place, inside 0.5 + 1.5 m: it backs out
    assert at(1.9, 20.0) >= 0.0  # 20 s on, the disc is still 1.5 m: 2.1 m away is outside it


def test_speed_altitude_band_and_a_non_finite_command_are_bounded():
    guard = SafetyFilter(SafetyEnvelope(altitude_band=(1.0, 10.0), max_speed=3.0))
    here = Observation(0.0, np.array([0.0, 0.0, 9.9]), np.zeros(3))
    fast = guard.apply(here, np.array([30.0, 0.0, 5.0]))
    assert np.hypot(*fast.velocity[:2]) <= 3.0 + 1e-9 and fast.velocity[2] < 0.5
    assert set(fast.bound) == {"speed", "vertical"}
    bad = guard.apply(here, np.array([np.nan, 1.0, 0.0]))
    assert np.all(np.isfinite(bad.velocity)) and np.hypot(*bad.velocity[:2]) == 0.0


def test_formation_flight_passes_nearly_untouched_and_a_blind_controller_is_kept_off_walls():
    """PRC flies passage 1 nearly as without the filter (changed on 6 % of its ticks on PX4's loop); ERC, which
    asks for closing speeds PX4's 0.82 s response cannot stop from, is trimmed on 18 % and still flies it;
    `straight`, which ignores everything, hits the walls without it and nothing with it."""
    formation = fly(PASSAGE, "prc", seed=1)  # the evaluation's drones fly with the filter, as SIL drones do
    assert formation.done and formation.filtered.mean() < 0.1
    baseline = fly(PASSAGE, "erc", seed=1)
    assert baseline.done and baseline.metrics()["collisions"] == 0
    blind = fly(PASSAGE, "straight", seed=1, time_limit=40.0, safety=SafetySection(filter=False))
    assert blind.min_clearance() < 0.0 and not blind.filtered.any()
    kept = fly(PASSAGE, "straight", seed=1, time_limit=40.0)
    assert kept.min_clearance() > 0.0 and kept.min_separation() > 2 * ENV.radius
    assert kept.filtered.any()


def test_a_wall_is_kept_by_the_estimate_even_when_its_position_runs_ahead_of_its_velocity():
    """The estimate's position closes on a wall at 0.3 m/s for 2 s while its reported velocity (the truth's) runs
    along it, as PX4's EKF2 pulling its position to a fix does. Told that drift (`DriftTracker`, as the core
    does), the filter keeps the estimated body outside the wall; blind to it, the estimate goes in."""
    wall = np.array([[5.0, -20.0], [6.0, -20.0], [6.0, 20.0], [5.0, 20.0]])
    edges = polygon_edges([wall])

    def bias(t: float) -> np.ndarray:
        return np.array([0.3 * min(max(t - 1.0, 0.0), 2.0), 0.0, 0.0])

    def estimated_clearance(told: bool) -> float:
        tracker = DriftTracker()
        seen_x = []

        def observe(t, i, pos, vel):
            seen = pos[i] + bias(t)
            seen_x.append(seen[0])
            d = ray_distances(seen, RAYS, edges, 3.0)
            hit = np.isfinite(d)
            pts = seen[:2] + d[hit, None] * np.column_stack([np.cos(RAYS[hit]), np.sin(RAYS[hit])])
            drift = tracker.update(t, seen, vel[i]) if told else np.zeros(2)
            return Observation(t, seen, vel[i].copy(), (), pts, drift=drift)

        _loop([[4.3, 0.0, 5.0]], np.array([[0.0, 1.0, 0.0]]), 6.0, observe)
        return 5.0 - max(seen_x) - ENV.radius

    told, blind = estimated_clearance(True), estimated_clearance(False)
    assert told > 0.0, f"the estimate came {-told:.2f} m into the wall"
    assert blind < 0.0, f"blind to the drift the estimate still kept {blind:.3f} m"


def test_the_drift_is_what_the_position_did_beyond_the_velocity():
    tracker = DriftTracker()
    for k in range(10):  # the position moves at 0.3 m/s east while the velocity says 1 m/s north
        t = 0.1 * k
        drift = tracker.update(t, np.array([0.3 * t, t, 5.0]), np.array([0.0, 1.0, 0.0]))
    assert np.allclose(drift, [0.3, 0.0], atol=1e-9)
    consistent = DriftTracker()
    for k in range(10):
        t = 0.1 * k
        drift = consistent.update(t, np.array([t * t, 0.0, 5.0]), np.array([2.0 * t, 0.0, 0.0]))
    assert np.allclose(drift, 0.0, atol=1e-9)  # accelerating, but the velocity accounts for all of it
    assert np.allclose(consistent.update(0.0, np.array([9.0, 0.0, 5.0]), np.zeros(3)), 0.0)  # the clock went back


def test_boxed_in_between_a_wall_and_a_neighbour_it_keeps_the_wall_and_gives_way_on_the_neighbour():
    """A wall 0.5 m to the left, a neighbour 0.55 m to the right closing at 1 m/s: no velocity keeps both barriers.
    The neighbour's is relaxed (it filters too and makes room), never the wall's: relaxing both alike sent the
    drone at the wall at 1.28 m/s where the wall allows 0.31 (swarm-sim, passage 1, 5 drones: 0.07 m into it)."""
    wall = np.column_stack([np.arange(-2.0, 2.01, 0.1), np.full(41, 0.5)])
    here, still = np.array([0.0, 0.0, 5.0]), np.zeros(3)
    pressing = NeighbourState(1, 0.0, np.array([0.0, -0.55, 5.0]), np.array([0.0, 1.0, 0.0]))
    f = SafetyFilter(ENV)
    wall_only = f.apply(Observation(0.0, here, still, (), wall), np.array([0.0, 5.0, 0.0])).velocity[1]
    boxed = f.apply(Observation(0.0, here, still, (pressing,), wall), np.zeros(3))
    assert 0.0 < wall_only < 0.4 and "neighbour 1" in boxed.bound
    assert boxed.velocity[1] <= wall_only + 1e-6, (boxed.velocity, wall_only)
    assert boxed.velocity[1] > 0.9 * wall_only  # and as far from the neighbour as the wall allows
