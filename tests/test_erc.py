"""ERC: the registry, single-tick contracts, and closed-loop flights a user would watch."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.control.erc import ErcController, ErcParams
from companion.control.registry import CONTROLLERS, make_controller
from sim_bridge.harness import fly, setups_for, with_seed
from tests.controller_rig import nb, obs, scenario

PASSAGE = scenario("thesis-passage-1")
OPEN = scenario("open-field")
SETUP = setups_for(PASSAGE)[0]


# -- registry --------------------------------------------------------------------------------


def test_registry_makes_erc():
    assert "erc" in CONTROLLERS
    ctrl = make_controller("erc", SETUP, {"k_form": 0.3})
    assert ctrl.name == "erc" and isinstance(ctrl, ErcController)
    assert ctrl.params.k_form == 0.3


def test_registry_rejects_unknown_names_and_keys():
    with pytest.raises(ValueError, match="erc"):
        make_controller("mpc9000", SETUP)
    with pytest.raises(ValueError, match="k_frm"):
        make_controller("erc", SETUP, {"k_frm": 1.0})
    with pytest.raises(ValueError, match="w_obs"):
        make_controller("erc", SETUP, {"w_obs": -1.0})


def test_setup_without_a_slot_is_refused():
    bad = setups_for(PASSAGE)[0]
    from dataclasses import replace

    with pytest.raises(ValueError, match="slot"):
        ErcController(replace(bad, drone_id=9))


# -- one tick --------------------------------------------------------------------------------


def test_alone_in_open_field_it_migrates_and_holds_altitude():
    ctrl = ErcController(SETUP)
    d = ctrl.decide(obs(velocity=(1.0, 0.0, 0.0), position=(0.0, 3.0, 4.0)))
    assert d.status == "ok" and d.mode == "formation" and d.kappa == 1.0
    assert d.velocity[:2] == pytest.approx([1.0, 0.0], abs=1e-9)
    assert 0.0 < d.velocity[2] <= 1.0
    assert d.trajectory.shape == (15, 3) and d.trajectory_dt > 0
    assert d.trajectory[0] == pytest.approx(np.array([0.0, 3.0, 4.0]) + d.trajectory_dt * d.velocity)
    assert d.diagnostics["neighbours"] == 0 and d.diagnostics["leader_id"] == -1
    assert d.solve_time_s > 0.0
    far = ErcController(SETUP).decide(obs(position=(0.0, 3.0, -50.0)))
    assert far.velocity[2] == pytest.approx(1.0)  # |vz| bounded


def test_acceleration_is_bounded_from_rest():
    d = ErcController(SETUP).decide(obs())
    assert np.linalg.norm(d.velocity[:2]) <= SETUP.max_accel * 0.4 + 1e-9


def test_a_close_wall_pushes_away():
    wall = np.column_stack([np.linspace(-1, 1, 21), np.full(21, 2.7)])  # 0.3 m below the drone
    d = ErcController(SETUP).decide(obs(velocity=(1.0, 0.0, 0.0), points=wall))
    assert d.velocity[1] > 0.2


def test_a_close_neighbour_pushes_away():
    d = ErcController(SETUP).decide(obs(velocity=(1.0, 0.0, 0.0), neighbours=[nb(1, (0.0, 3.45, 5.0))]))
    assert d.velocity[1] < -0.2


def test_narrow_passage_means_single_file_behind_the_leader():
    walls = np.vstack(
        [
            np.column_stack([np.linspace(-1, 3, 41), np.full(41, 2.5)]),
            np.column_stack([np.linspace(-1, 3, 41), np.full(41, 3.5)]),
        ]
    )
    ctrl = ErcController(SETUP)
    d = ctrl.decide(
        obs(velocity=(1.0, 0.0, 0.0), points=walls, neighbours=[nb(1, (1.0, 3.0, 5.0)), nb(2, (-1.0, 3.0, 5.0))])
    )
    assert d.mode == "tailgating" and d.kappa == 0.0
    assert d.diagnostics["leader_id"] == 1
    assert d.diagnostics["width"] == pytest.approx(1.0, abs=0.05)


def test_garbage_inputs_are_dropped_and_the_command_stays_bounded():
    pts = np.array([[np.nan, 1.0], [np.inf, 2.0], [0.5, -np.inf], [0.3, 3.0]])
    nbrs = [
        nb(1, (np.nan, 0.0, 5.0)),
        nb(2, (0.5, 3.0, 5.0), velocity=(np.inf, 0.0, 0.0)),
        nb(3, (1e300, -1e300, 5.0)),
        nb(4, (0.1, 3.0, 5.0)),
        nb(0, (0.0, 3.0, 5.0)),  # our own echo
    ]
    d = ErcController(SETUP).decide(obs(velocity=(1.0, 0.0, 0.0), points=pts, neighbours=nbrs))
    assert np.all(np.isfinite(d.velocity)) and np.linalg.norm(d.velocity) <= SETUP.max_speed + 1e-9
    assert np.all(np.isfinite(d.trajectory))
    assert d.diagnostics["dropped_points"] == 3
    assert d.diagnostics["dropped_neighbours"] == 2


def test_unusable_own_state_asks_to_hold():
    d = ErcController(SETUP).decide(obs(position=(np.nan, 0.0, 5.0)))
    assert d.status != "ok"
    assert np.array_equal(d.velocity, np.zeros(3))


finite = st.floats(-50, 50, allow_nan=False)
anyf = st.one_of(finite, st.just(np.nan), st.just(np.inf), st.just(-np.inf), st.floats(-1e9, 1e9))


@settings(max_examples=150, deadline=None)
@given(
    pos=st.tuples(finite, finite, finite),
    vel=st.tuples(st.floats(-3, 3), st.floats(-3, 3), st.floats(-3, 3)),
    pts=st.lists(st.tuples(anyf, anyf), max_size=30),
    nbrs=st.lists(st.tuples(st.integers(-2, 7), anyf, anyf, anyf, anyf), max_size=6),
    age=st.floats(0.0, 2.0),
)
def test_command_is_always_finite_and_bounded(pos, vel, pts, nbrs, age):
    ctrl = ErcController(SETUP)
    neighbours = [nb(i, (x, y, 5.0), (vx, 0.0, 0.0), t=-age) for i, x, y, vx, _ in nbrs]
    for k in range(2):
        d = ctrl.decide(obs(pos, vel, neighbours, np.array(pts, float).reshape(-1, 2), t=0.1 * k))
        assert np.all(np.isfinite(d.velocity))
        assert np.linalg.norm(d.velocity) <= SETUP.max_speed + 1e-9
        assert 0.0 <= d.kappa <= 1.0


# -- closed loop -----------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_open_field_forms_the_pentagon_and_reaches_the_goal(seed):
    sc = with_seed(OPEN, seed)
    flight = fly(sc, "erc", neighbour_delay=2, command_delay=1)
    assert flight.done, "the swarm did not reach the goal line"
    err = flight.formation_errors().mean(axis=1)  # mean over drones of |p_i - p*_i| (kappa = 1) per tick
    settled = flight.t >= 10.0
    assert err[settled].max() < 0.3
    assert flight.min_separation() > 2 * sc.vehicle.radius


def _check_passage(flight, sc):
    r = sc.vehicle.radius
    x = flight.positions[..., 0]
    assert flight.done, "not every drone crossed x = 22"
    assert flight.min_separation() > 2 * r
    assert flight.min_clearance() > 0.0  # body clear of the walls
    assert np.any((flight.modes == "tailgating") & (x >= 10.0) & (x <= 15.0))
    shrink = (flight.modes == "formation") & (flight.kappas < 0.99) & (x > -1.0) & (x < 10.0)
    assert shrink.any(), "the formation never shrank in the narrowing"
    # everyone flew single file through the 1 m part
    for i in range(flight.positions.shape[1]):
        inside = (x[:, i] >= 11.0) & (x[:, i] <= 14.0)
        assert np.all(flight.modes[inside, i] == "tailgating")


@pytest.mark.parametrize("seed", [1, 2, 3, 4])
def test_passage_1_shrinks_goes_single_file_and_gets_through(seed):
    sc = with_seed(PASSAGE, seed)
    flight = fly(sc, "erc")
    _check_passage(flight, sc)
    assert flight.travel_time() < 60.0


@pytest.mark.parametrize("seed", [1, 4])
def test_passage_1_with_a_tick_of_extra_latency_and_range_noise(seed):
    """What the multi-process SIL adds: neighbour states and commands a tick later, noisy ranges."""
    flight = fly(PASSAGE, "erc", neighbour_delay=2, command_delay=1, range_noise=0.02, seed=seed)
    _check_passage(flight, flight.scenario)


def test_passage_1_from_a_line_abreast_start():
    starts = [(-7.0, 1.0), (-7.0, 2.0), (-7.0, 3.0), (-7.0, 4.0), (-7.0, 5.0)]
    sc = PASSAGE.model_copy(update={"swarm": PASSAGE.swarm.model_copy(update={"start_positions": starts})})
    _check_passage(fly(sc, "erc"), sc)


def test_passage_1_with_custom_params_through_the_registry():
    sc = with_seed(PASSAGE, 2)
    flight = fly(sc, "erc", {"lead_time": 0.5, "d_ref": 1.2}, neighbour_delay=2)
    _check_passage(flight, sc)
    assert ErcParams().lead_time != 0.5
