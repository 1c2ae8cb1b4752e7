"""V-shape (thesis chapter 2): the registry, single-tick contracts, and an open-field flight in a V."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from companion.control.registry import CONTROLLERS, make_controller
from companion.control.vshape import VshapeController, vshape_leader, wing_sides
from sim_bridge.eval.harness import fly, setups_for
from tests.controller_rig import nb, obs, scenario

OPEN_V = scenario("open-field", shape="v")
SETUPS = setups_for(OPEN_V)
LEADER = vshape_leader(np.asarray(SETUPS[0].offsets))
FOLLOWER = next(s for s in SETUPS if s.drone_id != LEADER)


def test_registry_makes_it_and_rejects_unknown_params():
    assert "vshape" in CONTROLLERS
    ctrl = make_controller("vshape", SETUPS[0], {"k_form": 0.7})
    assert ctrl.name == "vshape" and isinstance(ctrl, VshapeController) and ctrl.params.k_form == 0.7
    with pytest.raises(ValueError, match="k_frm"):
        make_controller("vshape", SETUPS[0], {"k_frm": 1.0})
    with pytest.raises(ValueError, match="w_obs"):
        make_controller("vshape", SETUPS[0], {"w_obs": -1.0})
    with pytest.raises(ValueError, match="slot"):
        VshapeController(replace(SETUPS[0], drone_id=9))


def test_leader_and_wings_come_from_the_slots():
    offsets = np.asarray(SETUPS[0].offsets)
    assert LEADER == int(np.argmax(offsets[:, 0]))  # the V's tip
    sides = wing_sides(offsets, LEADER)
    assert sides[LEADER] == 0 and set(sides[np.arange(5) != LEADER]) == {-1, 1}
    assert np.all(np.sign(offsets[:, 1] - offsets[LEADER, 1]) == sides)
    # ties at the front go to the drone nearest the centre line
    assert vshape_leader(np.array([[1.0, 1.0], [1.0, 0.1], [0.0, -1.1]])) == 1


def test_alone_it_migrates_at_v_ref_and_holds_altitude():
    for setup in (SETUPS[LEADER], FOLLOWER):  # a follower that hears nobody migrates too
        d = VshapeController(setup).decide(obs(velocity=(1.0, 0.0, 0.0), position=(0.0, 3.0, 4.0)))
        assert d.status == "ok" and d.mode == "formation" and d.kappa == 1.0
        assert d.velocity[:2] == pytest.approx([1.0, 0.0], abs=1e-9)
        assert 0.0 < d.velocity[2] <= 1.0
        assert d.trajectory.shape == (15, 3)
        assert d.trajectory[0] == pytest.approx(np.array([0.0, 3.0, 4.0]) + d.trajectory_dt * d.velocity)
    far = VshapeController(SETUPS[LEADER]).decide(obs(position=(0.0, 3.0, -50.0)))
    assert far.velocity[2] == pytest.approx(1.0)


def test_a_follower_steers_to_its_slot_behind_the_leader():
    slots = np.asarray(SETUPS[0].offsets)
    i = FOLLOWER.drone_id
    leader_at = np.array([0.0, 3.0, 5.0])
    slot = leader_at[:2] + (slots[i] - slots[LEADER])  # u_ref = +x: [forward, left] is ENU
    d = VshapeController(FOLLOWER).decide(
        obs(position=(*slot, 5.0), velocity=(1.0, 0.0, 0.0), neighbours=[nb(LEADER, leader_at)])
    )
    assert d.velocity[:2] == pytest.approx([1.0, 0.0], abs=0.02)  # in its slot: the leader's velocity
    assert d.diagnostics["hears_leader"] == 1.0
    behind = VshapeController(FOLLOWER).decide(
        obs(position=(slot[0] - 1.0, slot[1], 5.0), velocity=(1.0, 0.0, 0.0), neighbours=[nb(LEADER, leader_at)])
    )
    assert behind.velocity[0] > 1.2  # catches up


def test_a_close_wall_pushes_away():
    wall = np.column_stack([np.linspace(-1, 1, 21), np.full(21, 2.7)])  # 0.3 m to the right of the drone
    d = VshapeController(SETUPS[LEADER]).decide(obs(velocity=(1.0, 0.0, 0.0), points=wall))
    assert d.velocity[1] > 0.2


def test_bounded_from_rest():
    setup = SETUPS[LEADER]
    d = VshapeController(setup).decide(obs(neighbours=[nb(FOLLOWER.drone_id, (0.0, 3.3, 5.0))]))
    assert np.linalg.norm(d.velocity[:2]) <= setup.max_accel * max(setup.dt, setup.response.lag) + 1e-9
    assert np.linalg.norm(d.velocity) <= setup.max_speed + 1e-9


def test_garbage_inputs_give_a_bounded_command():
    pts = np.array([[np.nan, 1.0], [np.inf, 2.0], [0.5, -np.inf], [0.3, 3.0]])
    a, b, c = (i for i in range(5) if i not in (LEADER, FOLLOWER.drone_id))
    nbrs = [
        nb(LEADER, (np.nan, 0.0, 5.0)),
        nb(a, (0.5, 3.0, 5.0), velocity=(np.inf, 0.0, 0.0)),
        nb(b, (1e300, -1e300, 5.0)),
        nb(c, (0.1, 3.0, 5.0)),
        nb(7, (0.2, 3.2, 5.0)),  # no slot
        nb(FOLLOWER.drone_id, (0.0, 3.0, 5.0)),  # our own echo
    ]
    ctrl = VshapeController(FOLLOWER)
    for k in range(3):
        d = ctrl.decide(obs(velocity=(1.0, 0.0, 0.0), points=pts, neighbours=nbrs, t=0.1 * k))
        assert d.status == "ok" and np.all(np.isfinite(d.velocity)) and np.all(np.isfinite(d.trajectory))
        assert np.linalg.norm(d.velocity) <= FOLLOWER.max_speed + 1e-9
    assert d.diagnostics["dropped_points"] == 3 and d.diagnostics["dropped_neighbours"] == 2
    assert d.diagnostics["hears_leader"] == 0.0  # the leader's state was garbage
    bad = ctrl.decide(obs(position=(np.nan, 0.0, 5.0)))
    assert bad.status != "ok" and np.array_equal(bad.velocity, np.zeros(3)) and bad.mode == "formation"


def test_open_field_flies_the_v_without_collision():
    """Seed 2 let two drones of one wing touch while forming up before every pair was repelled."""
    f = fly(OPEN_V, "vshape", seed=2)
    m = f.metrics()
    assert f.done and m["reached_goal"], "not every drone passed the goal line"
    assert m["collisions"] == 0 and f.min_separation() > 2 * OPEN_V.vehicle.radius
    assert f.open_field_mask().sum() >= 50
    assert f.open_field_formation_error() < 0.1
    assert np.all(f.statuses == "ok") and np.all(f.modes == "formation")
    # the vehicles keep the speed bound (the setpoints sent carry the core's shaping for PX4's integrator and drag)
    assert np.linalg.norm(f.track.velocity, axis=2).max() <= OPEN_V.vehicle.max_speed
