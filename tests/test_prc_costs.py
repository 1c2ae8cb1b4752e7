"""PRC cost terms on small cases with known answers; the numpy reference equals the CasADi NLP."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.control.prc.problem import DIST_EPS, SCALARS, TERMS, Dims, build_problem
from companion.control.prc.reference import term_costs

DIMS = Dims(horizon=6, neighbours=3, points=4)
PB = build_problem(DIMS)
P, N, M = DIMS.horizon, DIMS.neighbours, DIMS.points
W = {"w_t": 2.0, "w_s": 5.0, "w_d": 1.0, "w_o": 5.0, "w_i": 2.0, "w_u": 0.4, "w_c": 100.0, "w_b": 1000.0}


def params(**over) -> np.ndarray:
    """Drone at the origin at rest, nothing around, no reference; `over` replaces blocks."""
    vals = {s: 0.0 for s in SCALARS}
    vals.update(W, h=0.3, v_ref=1.0, v_max=1.5, u_max=2.0, radius=0.2, has_ref=0.0, alpha=4.0, beta=3.0)
    vals.update(margin_obstacle=0.15, margin_neighbour=0.1)
    vals.update(
        x0=np.zeros(4),
        u_dir=np.array([1.0, 0.0]),
        p_ref=np.zeros((2, P)),
        nbr=np.zeros((2 * N, P)),
        nbr_mask=np.zeros(N),
        pts=np.zeros((6, M)),
        pts_mask=np.zeros(M),
    )
    vals.update(over)
    return PB.layout.pack(vals)


def terms(p: np.ndarray, u: np.ndarray | None = None) -> dict[str, float]:
    u = np.zeros(2 * P) if u is None else u
    return dict(zip(TERMS, np.asarray(PB.terms(u, p)).ravel(), strict=True))


def point(x: float, y: float) -> np.ndarray:
    """A lone obstacle point as a piece [a; b; n] in slot 0."""
    pts = np.zeros((6, M))
    pts[:, 0] = [x, y, x, y, 1.0, 0.0]
    return pts


def mask(k: int, size: int) -> np.ndarray:
    m = np.zeros(size)
    m[:k] = 1.0
    return m


def test_tracking_counts_only_with_a_reference():
    ref = np.tile([[1.0], [0.0]], (1, P))
    assert terms(params(p_ref=ref))["tracking"] == 0.0
    assert terms(params(p_ref=ref, has_ref=1.0))["tracking"] == pytest.approx(W["w_t"] * P)


def test_speed_is_zero_at_v_ref_and_v_ref_to_the_fourth_at_rest():
    assert terms(params(x0=[0, 0, 1.0, 0]))["speed"] == pytest.approx(0.0, abs=1e-12)
    assert terms(params())["speed"] == pytest.approx(W["w_s"] * P)
    assert terms(params(v_ref=0.5))["speed"] == pytest.approx(W["w_s"] * P * 0.5**4)


def test_direction_costs_nothing_forward_one_sideways_four_backwards():
    assert terms(params(x0=[0, 0, 1.0, 0]))["direction"] == pytest.approx(0.0, abs=1e-3)
    assert terms(params(x0=[0, 0, 0, 1.0]))["direction"] == pytest.approx(W["w_d"] * P)
    assert terms(params(x0=[0, 0, -1.0, 0]))["direction"] == pytest.approx(4 * W["w_d"] * P, rel=0.05)


def test_obstacle_logistic_of_the_nearest_point():
    d = 0.7
    got = terms(params(pts=point(d, 0.0), pts_mask=mask(1, M)))["obstacle"]
    dd = math.sqrt(d * d + DIST_EPS)
    assert got == pytest.approx(W["w_o"] * P / (1.0 + math.exp(4.0 * (dd - 0.2))))
    assert terms(params(pts=point(d, 0.0)))["obstacle"] < 1e-9  # masked out
    two = np.zeros((6, M))
    two[:, 0] = [d, 0, d, 0, 1, 0]
    two[:, 1] = [2.0, 0, 2.0, 0, 1, 0]
    assert terms(params(pts=two, pts_mask=mask(2, M)))["obstacle"] == pytest.approx(got)  # only the nearest


def test_inter_agent_ramp_within_beta_r_on_the_predicted_positions():
    nbr = np.zeros((2 * N, P))
    nbr[0] = 0.5  # 0.5 m east all along the horizon: F = (0.6 - 0.5) / 0.2 = 0.5
    got = terms(params(nbr=nbr, nbr_mask=mask(1, N)))["inter_agent"]
    dd = math.sqrt(0.25 + DIST_EPS)
    assert got == pytest.approx(W["w_i"] * P * ((0.6 - dd) / 0.2) ** 2)
    nbr[0] = 0.7  # beyond beta r
    assert terms(params(nbr=nbr, nbr_mask=mask(1, N)))["inter_agent"] == 0.0


def test_effort_is_the_sum_of_squared_accelerations():
    u = np.tile([1.0, -1.0], P)
    assert terms(params(), u)["effort"] == pytest.approx(W["w_u"] * P * 2.0)


def test_bounds_penalise_only_beyond_v_max_and_u_max():
    assert terms(params(x0=[0, 0, 1.5, 0]))["bounds"] == 0.0
    over = terms(params(x0=[0, 0, 2.0, 0]))["bounds"]
    assert over == pytest.approx(W["w_b"] * P * (4.0 - 2.25) ** 2)
    u = np.tile([2.0, 1.0], P)  # |u|^2 = 5 > 4
    assert terms(params(x0=[0, 0, 0, 0], v_max=100.0), u)["bounds"] == pytest.approx(W["w_b"] * P * 1.0)


def test_clearance_penalises_entering_r_plus_margin_and_grows_behind_a_wall():
    wall = np.zeros((6, M))
    wall[:, 0] = [0.25, -1.0, 0.25, 1.0, -1.0, 0.0]  # the wall x = 0.25, seen from x < 0.25
    near = terms(params(pts=wall, pts_mask=mask(1, M)))["clearance"]
    assert near == pytest.approx(W["w_c"] * P * (0.35 - 0.25) ** 2)
    behind = wall.copy()
    behind[[0, 2]] = -0.25  # the drone is 0.25 m behind the surface: signed distance -0.25
    assert terms(params(pts=behind, pts_mask=mask(1, M)))["clearance"] == pytest.approx(W["w_c"] * P * 0.6**2)
    nbr = np.zeros((2 * N, P))
    nbr[1] = 0.4  # 0.4 m north: 2r + 0.1 - 0.4 = 0.1
    got = terms(params(nbr=nbr, nbr_mask=mask(1, N)))["clearance"]
    assert got == pytest.approx(W["w_c"] * P * (0.5 - math.sqrt(0.16 + DIST_EPS)) ** 2)


def test_numpy_reference_equals_the_casadi_problem_at_random_points():
    rng = np.random.default_rng(7)
    for trial in range(20):
        a = rng.normal(size=(2, M))
        b = a + rng.normal(size=(2, M)) * 0.4 * (rng.uniform(size=M) > 0.3)
        n = rng.normal(size=(2, M))
        n /= np.linalg.norm(n, axis=0)
        p = params(
            x0=rng.normal(size=4),
            has_ref=float(trial % 2),
            v_ref=rng.uniform(0.5, 1.5),
            p_ref=rng.normal(size=(2, P)),
            nbr=rng.normal(size=(2 * N, P)) * 0.5,
            nbr_mask=(rng.uniform(size=N) > 0.3).astype(float),
            pts=np.vstack([a, b, n]) * 0.7,
            pts_mask=(rng.uniform(size=M) > 0.2).astype(float),
        )
        u = rng.normal(size=2 * P) * 1.5  # beyond the bounds at times: J_b counts too
        ours = np.asarray(PB.terms(u, p)).ravel()
        ref = term_costs(u, p, PB.layout)
        np.testing.assert_allclose(ours, ref, rtol=1e-9, atol=1e-9)
