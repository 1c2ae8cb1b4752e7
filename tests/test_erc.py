"""ERC: the registry, single-tick contracts, and closed-loop flights a user would watch."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.control.erc import ErcController, ErcParams
from companion.control.registry import CONTROLLERS, make_controller
from sim_bridge.eval.harness import fly, setups_for
from tests.controller_rig import nb, obs, scenario, wall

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


def test_setups_the_chapter_rules_out_are_refused():
    from dataclasses import replace

    with pytest.raises(ValueError, match="slot"):
        ErcController(replace(SETUP, drone_id=9))
    with pytest.raises(ValueError, match="2r"):  # d_ref > 2r: a file at d_ref <= 2r touches
        make_controller("erc", SETUP, {"d_ref": 2 * SETUP.radius})
    with pytest.raises(ValueError, match="sensing range"):  # r_a <= r_s: it cannot be alerted by what it cannot see
        make_controller("erc", SETUP, {"alert_neighbour": SETUP.sensing_range + 0.1})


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


def test_the_command_asks_the_lagging_vehicle_for_at_most_u_max():
    """The autopilot follows a command as a first-order lag: a step of u_max * lag starts it at u_max."""
    lag = SETUP.response.lag
    d = ErcController(SETUP).decide(obs())
    assert np.linalg.norm(d.velocity[:2]) <= SETUP.max_accel * max(SETUP.dt, lag) + 1e-9
    back = ErcController(SETUP).decide(obs(velocity=(-1.0, 0.0, 0.0)))  # flying backwards: v_des is 2 m/s away
    assert np.linalg.norm(back.velocity[:2] - [-1.0, 0.0]) == pytest.approx(SETUP.max_accel * lag)


def test_a_close_wall_pushes_away():
    wall = np.column_stack([np.linspace(-1, 1, 21), np.full(21, 2.7)])  # 0.3 m below the drone
    d = ErcController(SETUP).decide(obs(velocity=(1.0, 0.0, 0.0), points=wall))
    assert d.velocity[1] > 0.2


def test_an_obstacle_pushes_once_however_many_returns_it_gives():
    """M_i holds one point per obstacle (eqs. 3.11-3.12): a denser scan must not push harder."""
    sparse, dense = wall(-1, 1, 2.7, n=11), wall(-1, 1, 2.7, n=81)
    push = [ErcController(SETUP).decide(obs(points=w)).diagnostics["obstacle_push"] for w in (sparse, dense)]
    assert push[0] > 0.2 and push[1] == pytest.approx(push[0], rel=0.05)
    both = ErcController(SETUP).decide(obs(points=np.vstack([wall(-1, 1, 2.7), wall(-1, 1, 3.3)])))
    assert abs(both.velocity[1]) < 1e-9  # two walls as close: their pushes cancel


def test_a_close_neighbour_pushes_away():
    d = ErcController(SETUP).decide(obs(velocity=(1.0, 0.0, 0.0), neighbours=[nb(1, (0.0, 3.45, 5.0))]))
    assert d.velocity[1] < -0.2


def slots_around(p, kappa=1.0, shift=(0.0, 0.0), only=None):
    """Neighbours 1-4 in drone 0's formation scaled by kappa, cruising at v_ref; `shift` moves them (or `only` one)."""
    off = np.asarray(SETUP.offsets)  # u_ref = +x: [forward, left] is ENU
    return [
        nb(j, (*(np.asarray(p[:2]) + kappa * (off[j] - off[0]) + (shift if only in (None, j) else 0.0)), 5.0))
        for j in range(1, len(off))
    ]


def test_formation_pull_is_the_sum_over_neighbours_of_eq_3_7():
    p = (0.0, 3.0, 5.0)
    cruise = dict(position=p, velocity=(1.0, 0.0, 0.0))
    in_slot = ErcController(SETUP).decide(obs(**cruise, neighbours=slots_around(p)))
    assert in_slot.velocity[:2] == pytest.approx([1.0, 0.0], abs=1e-9)  # in its slot: migration alone
    one = ErcController(SETUP).decide(obs(**cruise, neighbours=slots_around(p, shift=(0.0, 0.1), only=2)))
    all4 = ErcController(SETUP).decide(obs(**cruise, neighbours=slots_around(p, shift=(0.0, 0.1))))
    k_f = ErcParams().k_form
    assert one.velocity[1] == pytest.approx(k_f * 0.1, rel=1e-6)  # k_f (p_j - p_i - (delta_j - delta_i))
    assert all4.velocity[1] == pytest.approx(4 * k_f * 0.1, rel=1e-6)  # summed over the neighbours, not averaged
    far = ErcController(SETUP).decide(obs(**cruise, neighbours=slots_around(p, shift=(0.0, 3.0))))
    assert far.velocity[1] == pytest.approx(ErcParams().form_cap * SETUP.v_ref)  # bounded: waits, not chases


def test_a_narrowing_shrinks_the_formation_to_the_kappa_law():
    """Walls 2.6 m apart: narrower than the pentagon (w_f + 2r = 2.68 m), wider than lambda r = 2.4 m."""
    p = (0.0, 3.0, 5.0)
    walls = np.vstack([wall(-1, 3, 3.0 - 1.3), wall(-1, 3, 3.0 + 1.3)])
    w_f = np.ptp(np.asarray(SETUP.offsets)[:, 1])
    kappa = (2.6 - 2 * SETUP.radius) / w_f
    full = ErcController(SETUP).decide(obs(p, (1.0, 0.0, 0.0), slots_around(p), walls))
    assert full.mode == "formation" and full.kappa == pytest.approx(kappa)
    front = np.asarray(SETUP.offsets)[0, 0]  # drone 0 is the front slot: the shrunken shape is behind it
    assert full.velocity[:2] == pytest.approx([1.0 - ErcParams().k_form * 5 * (1 - kappa) * front, 0.0])
    shrunk = ErcController(SETUP).decide(obs(p, (1.0, 0.0, 0.0), slots_around(p, kappa), walls))
    assert shrunk.velocity[:2] == pytest.approx([1.0, 0.0], abs=1e-6)  # the shrunken shape is the reference


def passage_1m(*neighbours, position=(0.0, 3.0, 5.0), velocity=(1.0, 0.0, 0.0), t=0.0):
    return obs(position, velocity, neighbours, np.vstack([wall(-1, 3, 2.5), wall(-1, 3, 3.5)]), t)


def test_narrow_passage_means_single_file_behind_the_leader():
    ctrl = ErcController(SETUP)
    d = ctrl.decide(passage_1m(nb(1, (1.0, 3.0, 5.0)), nb(2, (-1.0, 3.0, 5.0))))
    assert d.mode == "tailgating" and d.kappa == 0.0
    assert d.diagnostics["leader_id"] == 1  # the nearest ahead, not the one behind
    assert d.diagnostics["width"] == pytest.approx(1.0, abs=0.05)
    assert d.velocity[:2] == pytest.approx([1.0, 0.0], abs=1e-6)  # d_ref behind a leader at v_ref: hold the gap


def test_in_single_file_the_gap_settles_at_d_ref_whatever_the_leader_speed():
    d_ref = ErcParams().gap(SETUP.radius)
    slow = (0.5, 0.0, 0.0)
    at_gap = ErcController(SETUP).decide(passage_1m(nb(1, (d_ref, 3.0, 5.0), slow), velocity=slow))
    assert at_gap.velocity[:2] == pytest.approx([0.5, 0.0], abs=1e-6)  # matches the slow leader, does not close in
    behind = ErcController(SETUP).decide(passage_1m(nb(1, (d_ref + 0.3, 3.0, 5.0), slow), velocity=slow))
    assert behind.velocity[0] == pytest.approx(0.5 + ErcParams().k_tail * 0.3, abs=1e-6)  # k_t on the gap error
    alone = ErcController(SETUP).decide(passage_1m(nb(2, (-d_ref, 3.0, 5.0))))
    assert alone.mode == "tailgating" and alone.diagnostics["leader_id"] == -1
    assert alone.velocity[:2] == pytest.approx([1.0, 0.0], abs=1e-6)  # the file's leader migrates


def test_a_follower_far_behind_catches_up_gently_and_keeps_lining_up():
    walls = np.vstack([wall(-1, 3, 1.9), wall(-1, 3, 4.1)])  # 2.2 m: single file, walls out of reach
    d = ErcController(SETUP).decide(obs((0.0, 3.2, 5.0), (1.0, 0.0, 0.0), [nb(1, (4.0, 3.0, 5.0))], walls))
    assert d.mode == "tailgating" and d.diagnostics["leader_id"] == 1
    v_des = np.array([1.0 + ErcParams().form_cap * SETUP.v_ref, -ErcParams().k_tail * 0.2])  # 3 m behind, 0.2 m off
    assert d.velocity[:2] == pytest.approx(v_des * min(1.0, SETUP.max_speed / np.hypot(*v_des)))


def test_past_the_choke_it_reforms_only_once_the_wide_passage_holds():
    ctrl = ErcController(SETUP)
    assert ctrl.decide(passage_1m(t=0.0)).mode == "tailgating"
    open_ = [ctrl.decide(obs(velocity=(1.0, 0.0, 0.0), t=0.1 * k)) for k in range(1, 12)]
    modes = [d.mode for d in open_]
    assert modes[:4] == ["tailgating"] * 4 and modes[-1] == "formation"  # 0.5 s of open space first
    kappas = [d.kappa for d in open_ if d.mode == "formation"]
    assert kappas[0] == 1.0 and open_[-1].velocity[:2] == pytest.approx([1.0, 0.0])  # the original shape again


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


# -- closed loop: chapter 3's flights, with the multi-process SIL's latency --------------------
# One flight per picture (seed sweeps are harness commands: `python -m sim_bridge.eval.harness`).
SIL_LAG = dict(neighbour_delay=2, command_delay=1)


def test_open_field_forms_the_pentagon_and_reaches_the_goal():
    flight = fly(OPEN, "erc", seed=1, **SIL_LAG)
    assert flight.done, "the swarm did not reach the goal line"
    err = flight.formation_errors().mean(axis=1)  # mean over drones of |p_i - p*_i| (kappa = 1) per tick
    assert err[flight.t >= 10.0].max() < 0.3
    assert flight.min_separation() > 2 * OPEN.vehicle.radius


def _check_passage(flight, sc):
    r = sc.vehicle.radius
    x = flight.positions[..., 0]
    assert flight.done, "not every drone crossed x = 22"
    assert flight.min_separation() > 2 * r
    assert flight.min_clearance() > 0.0  # body clear of the walls
    shrink = (flight.modes == "formation") & (flight.kappas < 0.99) & (x > -1.0) & (x < 10.0)
    assert shrink.any(), "the formation never shrank in the narrowing"
    for i in range(flight.positions.shape[1]):  # everyone flew single file through the 1 m part
        inside = (x[:, i] >= 11.0) & (x[:, i] <= 14.0)
        assert inside.any() and np.all(flight.modes[inside, i] == "tailgating")
    assert np.all(flight.modes[-1] == "formation") and np.all(flight.kappas[-1] == 1.0)  # the original shape again


@pytest.fixture(scope="module")
def passage_flight():
    return fly(PASSAGE, "erc", seed=1, range_noise=0.02, **SIL_LAG)


def test_passage_1_shrinks_goes_single_file_and_gets_through(passage_flight):
    _check_passage(passage_flight, PASSAGE)
    assert passage_flight.travel_time() < 60.0


def test_in_the_1m_part_the_file_is_one_line_at_d_ref(passage_flight):
    f, d_ref = passage_flight, ErcParams().gap(PASSAGE.vehicle.radius)
    x, y = f.positions[..., 0], f.positions[..., 1]
    inside = (x > 10.5) & (x < 14.5)
    ticks = np.flatnonzero((inside.sum(axis=1) >= 3) & np.all(f.modes == "tailgating", axis=1))
    assert len(ticks) >= 10
    for k in ticks:
        gaps = -np.diff(np.sort(x[k, inside[k]])[::-1])
        assert np.all(np.abs(gaps - d_ref) < 0.2), f"t={f.t[k]:.1f}: gaps {gaps}"
        assert np.ptp(y[k, inside[k]]) < 0.2  # on one line, not merely inside the 1 m walls


def test_passage_1_in_a_v_configuration():
    """Table 3.1's second configuration: the same controller with the V's slots."""
    sc = scenario("thesis-passage-1", shape="v")
    _check_passage(fly(sc, "erc", seed=1, range_noise=0.02, **SIL_LAG), sc)
