"""PRC single-tick contracts: registry, bounded commands for any input, safe fallbacks, blocking walls."""

from __future__ import annotations

import shutil
from dataclasses import replace
from functools import partial

import numpy as np
import pytest

from companion.control.prc import PrcController, PrcParams
from companion.control.prc import solver as prc_solver
from companion.control.prc.controller import _problem
from companion.control.prc.problem import Dims
from companion.control.registry import CONTROLLERS, make_controller
from companion.control.types import controller_setup
from companion.mission import FormationSpec, MissionSpec, VehicleSpec
from tests import controller_rig as rig
from tests.controller_rig import nb, wall

MISSION = MissionSpec(direction=(1.0, 0.0), speed=1.0, altitude=5.0, goal_line=22.0)
SETUP = controller_setup(0, 5, MISSION, FormationSpec(shape="pentagon", spacing=1.2), VehicleSpec(), 0.1)
CTRL = PrcController(SETUP)  # built (and compiled, first time on a machine) once for the module


def fresh(**params) -> PrcController:
    return PrcController(SETUP, PrcParams(**params))


obs = partial(rig.obs, velocity=(1.0, 0.0, 0.0))  # PRC's ticks start at cruise


def bounded(d) -> bool:
    return (
        np.all(np.isfinite(d.velocity))
        and np.linalg.norm(d.velocity) <= SETUP.max_speed + 1e-9
        and np.all(np.isfinite(d.trajectory))
    )


def test_registry_makes_prc_and_checks_params():
    assert "prc" in CONTROLLERS
    c = make_controller("prc", SETUP, {"w_track": 3.0})
    assert c.name == "prc" and c.params.w_track == 3.0
    with pytest.raises(ValueError, match="w_trak"):
        make_controller("prc", SETUP, {"w_trak": 1.0})
    with pytest.raises(ValueError, match="solver"):
        PrcController(SETUP, PrcParams(solver="nope"))
    with pytest.raises(ValueError, match="slot"):
        PrcController(replace(SETUP, drone_id=7))


def test_alone_in_the_open_it_flies_u_ref_at_v_ref_and_publishes_its_plan():
    c = fresh()
    for k in range(20):
        d = c.decide(obs(position=(0.1 * k, 3.0, 4.5), t=0.1 * k))
    assert d.status == "ok" and d.mode == "formation" and d.kappa == 1.0
    assert d.velocity[:2] == pytest.approx([1.0, 0.0], abs=0.05)
    assert 0.0 < d.velocity[2] <= 1.0  # climbs back to the altitude, bounded
    assert d.trajectory.shape == (15, 3) and d.trajectory_dt == pytest.approx(0.3)
    assert np.all(d.trajectory[:, 2] == 5.0)
    assert d.trajectory[0, 0] == pytest.approx(1.9 + 0.3, abs=0.05)
    assert d.diagnostics["d_ref"] == pytest.approx(1.0) and d.diagnostics["width"] == -1.0
    assert d.solve_time_s > 0.0


def test_two_walls_ahead_give_the_width_and_single_file_behind_the_leader():
    walls = np.vstack([wall(-1, 3, 2.5), wall(-1, 3, 3.5)])
    d = CTRL.decide(obs(points=walls, neighbours=[nb(1, (1.0, 3.0, 5.0)), nb(2, (-1.0, 3.0, 5.0))]))
    assert d.diagnostics["width"] == pytest.approx(1.0, abs=0.05)
    assert d.mode == "tailgating" and d.kappa == 0.0 and d.diagnostics["leader_id"] == 1
    assert bounded(d)


@pytest.mark.parametrize("leader_mode", ["tailgating", "formation"])
def test_in_the_open_a_drone_leaves_the_file_only_after_the_one_it_follows(leader_mode):
    walls = np.vstack([wall(-1, 3, 2.5), wall(-1, 3, 3.5)])
    c = fresh()
    assert c.decide(obs(points=walls, neighbours=[nb(1, (1.0, 3.0, 5.0))])).mode == "tailgating"
    for k in range(1, 31):  # 3 s in the open (pushed back out of the passage's mouth), the leader 1 m ahead
        t = 0.1 * k
        leader = replace(nb(1, (1.0 + t, 3.0, 5.0), t=t), mode=leader_mode)
        d = c.decide(obs(position=(t, 3.0, 5.0), neighbours=[leader], t=t))
    assert d.mode == leader_mode


def test_in_formation_the_shape_shrinks_as_one():
    shrunk = replace(nb(1, (1.0, 3.0, 5.0)), kappa=0.5)  # a neighbour at a narrowing this drone does not see yet
    queued = replace(nb(2, (2.0, 3.0, 5.0)), mode="tailgating", kappa=0.0)
    d = fresh().decide(obs(neighbours=[shrunk, queued]))
    assert d.mode == "formation" and d.kappa == 0.5  # the file's kappa 0 is not the formation's
    assert fresh(shared_kappa=False).decide(obs(neighbours=[shrunk, queued])).kappa == 1.0


def test_one_facing_wall_in_the_way_means_single_file_and_braking():
    face = np.column_stack([np.full(41, 1.0), np.linspace(3.5, 6.5, 41)])  # x = 1, from y 3.5 up; drone at y 4.5
    c = fresh()
    d = c.decide(obs(position=(0.0, 4.5, 5.0), points=face))
    assert d.diagnostics["width"] == -1.0  # one side only: no width ...
    assert d.diagnostics["blocked"] == 1.0 and d.mode == "tailgating"  # ... still a narrowing
    assert d.velocity[0] < 1.0  # brakes
    past = d.trajectory[:, 0] > 1.0 - SETUP.radius
    assert np.all(d.trajectory[past, 1] < 3.5 - SETUP.radius)  # plans round the wall's end, not through it
    assert d.trajectory[-1, 1] < 3.5  # and steers for the opening below y = 3.5
    side = wall(-1, 3, 3.7)  # a side wall along the travel direction does not block
    assert fresh().decide(obs(points=side)).diagnostics["blocked"] == 0.0


def test_a_close_neighbour_ahead_is_avoided_on_its_predicted_path():
    coming = nb(
        1, (2.0, 3.0, 5.0), velocity=(-1.0, 0.0, 0.0), trajectory=[(2.0 - 0.3 * k, 3.0, 5.0) for k in range(1, 16)]
    )
    d = fresh().decide(obs(neighbours=[coming]))
    assert d.velocity[0] < 0.9 or abs(d.velocity[1]) > 0.2
    gaps = np.linalg.norm(d.trajectory[:, :2] - np.array(coming.trajectory)[:, :2], axis=1)
    assert gaps.min() > 2 * SETUP.radius


@pytest.mark.parametrize("n_nbrs", [0, 1, 4, 9])
@pytest.mark.parametrize("n_pts", [0, 1, 20, 72])
def test_bounded_finite_commands_for_any_number_of_neighbours_and_points(n_nbrs, n_pts):
    rng = np.random.default_rng(n_nbrs * 100 + n_pts)
    ang = np.linspace(0, 2 * np.pi, 72, endpoint=False)[:n_pts]
    rad = rng.uniform(0.3, 3.0, n_pts)
    pts = np.array([0.0, 3.0]) + rad[:, None] * np.column_stack([np.cos(ang), np.sin(ang)])
    nbrs = [nb(i + 1, (rng.uniform(-2, 2), rng.uniform(1, 5), 5.0), t=-0.2) for i in range(n_nbrs)]
    d = CTRL.decide(obs(velocity=tuple(rng.uniform(-1.5, 1.5, 3)), points=pts, neighbours=nbrs))
    assert bounded(d) and d.diagnostics["d_ref"] > 0
    assert d.status == "ok" or d.status.startswith("fallback-")


def test_nan_and_garbage_in_the_observation_give_a_safe_decision():
    bad_pts = np.array([[np.nan, 1.0], [np.inf, 2.0], [0.5, -np.inf], [0.3, 3.0], [1e300, 0.0]])
    nbrs = [nb(1, (np.nan, 0.0, 5.0)), nb(2, (0.5, 3.0, 5.0), velocity=(np.inf, 0, 0)), nb(0, (0.0, 3.0, 5.0))]
    d = fresh().decide(obs(points=bad_pts, neighbours=nbrs))
    assert bounded(d) and d.diagnostics["dropped_points"] == 4 and d.diagnostics["dropped_neighbours"] == 2
    d = fresh().decide(obs(position=(np.nan, 3.0, 5.0)))
    assert d.status.startswith("fallback-") and np.array_equal(d.velocity, np.zeros(3))
    d = fresh().decide(obs(t=np.nan))
    assert d.status.startswith("fallback-") and bounded(d)


def test_a_failed_solve_falls_back_to_the_previous_plan_then_to_braking():
    c = fresh()
    for k in range(5):
        ok = c.decide(obs(position=(0.1 * k, 3.0, 5.0), t=0.1 * k))
    assert ok.status == "ok"
    c.solver.box_scale = -1.0  # an infeasible bound: lbx > ubx
    d = c.decide(obs(position=(0.5, 3.0, 5.0), t=0.5))
    assert d.status.startswith("fallback-") and d.status.endswith("-plan") and bounded(d)
    assert d.velocity[0] == pytest.approx(1.0, abs=0.1)  # the previous plan's velocity
    d = c.decide(obs(position=(2.0, 3.0, 5.0), t=2.0))  # the plan is too old now
    assert d.status.endswith("-brake") and bounded(d)
    assert 0.0 <= d.velocity[0] < 1.0 and abs(d.velocity[1]) < 1e-9
    c.solver.box_scale = 1.0
    assert c.decide(obs(position=(2.1, 3.0, 5.0), t=2.1)).status == "ok"  # and recovers


def test_an_overrun_counts_as_a_failure():
    c = fresh(time_budget_s=1e-7)
    d = c.decide(obs())
    assert d.status == "fallback-overrun-brake" and bounded(d)


def test_without_a_c_compiler_the_uncompiled_solver_is_used(tmp_path, monkeypatch):
    monkeypatch.setattr(shutil, "which", lambda *_a, **_k: None)
    pb = _problem(Dims(horizon=4, neighbours=1, points=4))
    _fn, _cost, mode = prc_solver.make_solver_function(pb, prc_solver.VARIANTS[prc_solver.DEFAULT_VARIANT], tmp_path)
    assert mode == "casadi-vm" and not list(tmp_path.glob("*.so"))


def test_positions_at_matches_position_at():
    s = nb(
        3, (1.0, 2.0, 5.0), velocity=(0.5, -0.2, 0.0), t=1.0, trajectory=[(1 + 0.2 * k, 2.0, 5.0) for k in range(1, 6)]
    )
    times = np.linspace(0.5, 4.0, 23)
    np.testing.assert_allclose(s.positions_at(times), [s.position_at(t) for t in times])
    s0 = nb(4, (1.0, 2.0, 5.0), velocity=(0.5, -0.2, 0.0), t=1.0)
    np.testing.assert_allclose(s0.positions_at(times), [s0.position_at(t) for t in times])


def test_the_solve_starts_from_the_cheapest_candidate_and_never_ends_worse_than_it():
    c = fresh()
    seen = {}
    inner = c.solver.solve

    def spy(pvec, guess):
        seen.update(pvec=pvec, guess=guess)
        return inner(pvec, guess)

    c.solver.solve = spy
    c.decide(obs(neighbours=[nb(1, (1.0, 4.0, 5.0))], points=wall(0.0, 4.0, 2.2)))
    pvec, guess = seen["pvec"], seen["guess"]
    assert guess.shape == (5, 2, c.params.horizon_steps)  # shifted plan, cruise, hold, brake, chase the reference
    backwards = np.tile(np.array([[-2.0], [0.0]]), (1, c.params.horizon_steps))  # brake, then fly back
    starts = np.concatenate([backwards[None], guess])
    u0, f0 = c.solver.start(pvec, starts)
    costs = [c.solver._cost(u.T.ravel(), pvec) for u in starts]
    assert f0 == pytest.approx(min(costs)) and min(costs) < costs[0] and not np.allclose(u0, backwards)
    res = c.solver.solve(pvec, starts)
    assert res.ok and res.cost <= f0 + 1e-9
    alone = c.solver.solve(pvec, backwards)  # offered only a bad start, the answer is no worse than it
    assert alone.ok and alone.cost <= costs[0] + 1e-9


def test_a_neighbour_its_companion_no_longer_flies_is_avoided_not_followed():
    """PX4 SIH landing blind: the landing drone's estimate ran off backwards at 1.5 m/s, and the two drones in
    formation with it followed it 100 m. One not cooperative (landing, holding, overridden) sets no slot."""
    lost = replace(nb(1, (-6.0, 3.0, 5.0), velocity=(-1.5, 0.0, 0.0)), cooperative=False)
    c = fresh()
    for k in range(20):
        t = 0.1 * k
        d = c.decide(obs(position=(0.1 * k, 3.0, 5.0), velocity=(1.0, 0.0, 0.0), neighbours=[lost], t=t))
    assert d.mode == "formation" and d.velocity[0] == pytest.approx(1.0, abs=0.05)  # flies on, alone
    followed = replace(lost, cooperative=True)
    assert fresh().decide(obs(velocity=(1.0, 0.0, 0.0), neighbours=[followed])).velocity[0] < 0.5  # (it would)
