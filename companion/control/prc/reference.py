"""The PRC problem in plain numpy, solved as the authors did: SciPy SLSQP, finite-difference gradients.

The benchmark's baseline and the cross-check of `problem.py`: `cost(u, p, layout)`
evaluates the same NLP (same parameter vector, same formulas, written again with
numpy) and a test asserts it equals the CasADi cost at random points, so the two
solvers really solve one problem.
"""

from __future__ import annotations

import time

import numpy as np
from scipy.optimize import minimize

from companion.control.prc.problem import DIR_EPS, DIST_EPS, LOGIT_CLIP, TERMS, W_EPS, Layout


def unpack(p: np.ndarray, layout: Layout) -> dict[str, np.ndarray | float]:
    out: dict[str, np.ndarray | float] = {}
    for name, (sl, shape) in layout.slices.items():
        block = np.asarray(p[sl], dtype=float).reshape(shape, order="F")
        out[name] = float(block[0, 0]) if shape == (1, 1) else block
    return out


def rollout(u: np.ndarray, q: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(P, 2) positions, velocities and accelerations at steps 1..P."""
    U = np.asarray(u, dtype=float).reshape(-1, 2)
    h, x0 = q["h"], q["x0"].ravel()
    pos, vel = np.empty_like(U), np.empty_like(U)
    p, v = x0[:2].copy(), x0[2:].copy()
    for k, uk in enumerate(U):
        p = p + h * v + 0.5 * h * h * uk
        v = v + h * uk
        pos[k], vel[k] = p, v
    return pos, vel, U


def _obstacle_distance(p: np.ndarray, pieces: np.ndarray) -> np.ndarray:
    """(P, M) signed-in-the-interior distance of each position to each piece [a; b; n] (6, M)."""
    a, b, n = pieces[0:2].T, pieces[2:4].T, pieces[4:6].T  # (M, 2)
    e = b - a
    ee = (e * e).sum(axis=1)
    rel = p[:, None, :] - a[None]  # (P, M, 2)
    s = (rel * e[None]).sum(axis=2) / (ee + 1e-9)
    c = a[None] + np.clip(s, 0.0, 1.0)[..., None] * e[None]
    diff = p[:, None, :] - c
    inside = (s > 0.0) & (s < 1.0) & (ee > 1e-6)[None]
    return np.where(inside, (diff * n[None]).sum(axis=2), np.sqrt((diff**2).sum(axis=2) + DIST_EPS))


def term_costs(u: np.ndarray, p: np.ndarray, layout: Layout) -> np.ndarray:
    """The cost of each term (TERMS order) for accelerations u (2P,) and parameters p."""
    q = unpack(p, layout)
    N = layout.dims.neighbours
    pos, vel, U = rollout(u, q)
    sw = {k: np.sqrt(q[k] + W_EPS) for k in ("w_t", "w_s", "w_d", "w_o", "w_i", "w_u", "w_c", "w_b")}
    r, radius = q["radius"], q["radius"]
    nbr = np.transpose(q["nbr"]).reshape(-1, N, 2)  # (P, N, 2)
    nmask, pmask = np.ravel(q["nbr_mask"]), np.ravel(q["pts_mask"])
    speed2 = (vel**2).sum(axis=1)
    along = vel @ np.ravel(q["u_dir"])
    d_pts = _obstacle_distance(pos, np.asarray(q["pts"]))  # (P, M)
    d_nbr = np.sqrt(((pos[:, None, :] - nbr) ** 2).sum(axis=2) + DIST_EPS)  # (P, N)
    d_min = np.minimum(1e3, (d_pts + (1.0 - pmask)[None] * 1e3).min(axis=1))
    z = np.clip(q["alpha"] * (d_min - radius), -LOGIT_CLIP, LOGIT_CLIP)
    beta = q["beta"]
    ramp = np.maximum(0.0, (beta * r - d_nbr) / ((beta - 2.0) * r)) * nmask[None]
    clear_o = pmask[None] * np.maximum(0.0, r + q["margin_obstacle"] - d_pts)
    clear_n = nmask[None] * np.maximum(0.0, 2.0 * r + q["margin_neighbour"] - d_nbr)
    res = {
        "tracking": sw["w_t"] * q["has_ref"] * (np.transpose(q["p_ref"]) - pos),
        "speed": sw["w_s"] * (speed2 - q["v_ref"] ** 2),
        "direction": sw["w_d"] * (1.0 - along * np.abs(along) / (speed2 + DIR_EPS)),
        "obstacle": sw["w_o"] / np.sqrt(1.0 + np.exp(z)),
        "inter_agent": sw["w_i"] * ramp,
        "effort": sw["w_u"] * U,
        "clearance": sw["w_c"] * np.concatenate([clear_o, clear_n], axis=1),
        "bounds": sw["w_b"]
        * np.column_stack(
            [np.maximum(0.0, speed2 - q["v_max"] ** 2), np.maximum(0.0, (U**2).sum(axis=1) - q["u_max"] ** 2)]
        ),
    }
    return np.array([float((res[t] ** 2).sum()) for t in TERMS])


def cost(u: np.ndarray, p: np.ndarray, layout: Layout) -> float:
    return float(term_costs(u, p, layout).sum())


def solve_slsqp(p: np.ndarray, layout: Layout, u0: np.ndarray, max_iter: int = 200) -> tuple[np.ndarray, float, bool]:
    """SLSQP over the 2P accelerations in the box +-u_max, finite-difference gradients (SciPy's default), as the authors'."""
    q = unpack(p, layout)
    u_max = q["u_max"]
    t0 = time.perf_counter()
    res = minimize(
        cost,
        np.asarray(u0, dtype=float).ravel(),
        args=(p, layout),
        method="SLSQP",
        bounds=[(-u_max, u_max)] * len(np.ravel(u0)),
        options={"maxiter": max_iter, "ftol": 1e-6},
    )
    return res.x, time.perf_counter() - t0, bool(res.success)
