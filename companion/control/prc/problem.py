"""The PRC optimal-control problem, declared once per problem size (DESIGN.md section 5).

Single shooting: the decision variables are the P planar accelerations u_0..u_{P-1}
(2P numbers); the states are eliminated through the exact zero-order-hold double
integrator
    v_{k+1} = v_k + h u_k,   p_{k+1} = p_k + h v_k + h^2/2 u_k,
so the NLP has 2P variables with the box |u_x|, |u_y| <= u_max and nothing else: the norm
bounds |u_k| <= u_max, |v_k| <= v_max are a steep penalty (J_b). As constraints, their
linearisation at u = 0 is void and the QP steps ran away; qrqp then failed on about one
solve in five. With only bounds every QP is a box QP, which it solves every time.

Every cost term is a sum of squared residuals, J = sum ||r||^2, so one Gauss-Newton
Hessian 2 J_r^T J_r (positive semi-definite: the QP stays convex with no
regularisation) serves the solver; each term is a small function of its own so tests
can evaluate it alone:
    J_t tracking   w_t  sum_k ||p*_k - p_k||^2                      (only with a reference)
    J_s speed      w_s  sum_k (|v_k|^2 - v_ref^2)^2
    J_d direction  w_d  sum_k (1 - s(<v_k,u_ref>)/(|v_k|^2 + eps))^2, s(x) = x|x|:
                   the authors' form squares <v,u>, so flying backwards was free; with
                   the signed square it costs 4x a sideways step and braking 1x
    J_o obstacle   w_o  sum_k 1/(1 + exp(alpha (d_min,k - r)))      (the thesis' logistic)
    J_i neighbours w_i  sum_k sum_j F_kj^2, F = max(0, (beta r - d_kj)/((beta - 2) r)),
                   on the neighbours' predicted positions; the thesis' ramp squared so it
                   is smooth at beta r (F = 1 at contact, as in the thesis)
    J_u effort     w_u  sum_k |u_k|^2
    J_b bounds     w_b  sum_k [max(0, |v_k|^2 - v_max^2)^2 + max(0, |u_k|^2 - u_max^2)^2]
    J_c clearance  w_c  sum_k [sum_m max(0, r + m_o - d_km)^2 + sum_j max(0, 2r + m_n - d_kj)^2]
                   the hard-ish part: the logistic and the ramp alone lose against the
                   tracking term (the authors' drones flew through the walls), a steep
                   quadratic penalty on entering r + margin does not.
Obstacles are a fixed number of surface pieces (around the nearest return per angular
sector, see `controller.py`; distances signed, `obstacle_distance`), neighbours a fixed number of predicted trajectories; unused slots
have mask 0. Weights, radii and bounds are parameters too, so tuning never rebuilds
the solver: its shape depends only on `Dims`.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

FORMULATION = "prc-ss-gn-v4"  # bump when the maths changes: it keys the compiled-solver cache
DIST_EPS = 1e-4  # m^2 added under square roots so distances stay differentiable at 0
DIR_EPS = 0.01  # (m/s)^2 in the direction term's denominator
LOGIT_CLIP = 30.0  # the logistic's argument is clipped to +-30 (cost < 1e-13 beyond)
W_EPS = 1e-12  # under the square root of a weight, so a zero weight has a finite derivative


@dataclass(frozen=True)
class Dims:
    horizon: int = 15  # P prediction steps
    neighbours: int = 6  # padded neighbour slots
    points: int = 16  # padded obstacle points

    @property
    def key(self) -> str:
        return f"{FORMULATION}-P{self.horizon}-N{self.neighbours}-M{self.points}"


# scalar parameters, in the order they sit at the start of the parameter vector
SCALARS = (
    "h",  # prediction step, s
    "v_ref",
    "v_max",
    "u_max",
    "radius",
    "has_ref",  # 1 with a tracking reference, 0 without (leading the file, alone)
    "w_t",
    "w_s",
    "w_d",
    "w_o",
    "w_i",
    "w_u",
    "w_c",
    "w_b",
    "alpha",
    "beta",
    "margin_obstacle",
    "margin_neighbour",
)


class Layout:
    """Where each named block lives in the flat parameter vector (column-major blocks)."""

    def __init__(self, dims: Dims) -> None:
        P, N, M = dims.horizon, dims.neighbours, dims.points
        blocks: list[tuple[str, tuple[int, int]]] = [(s, (1, 1)) for s in SCALARS]
        blocks += [
            ("x0", (4, 1)),  # p (2), v (2)
            ("u_dir", (2, 1)),
            ("p_ref", (2, P)),
            ("nbr", (2 * N, P)),  # rows 2j, 2j+1: neighbour j; column k-1: step k
            ("nbr_mask", (N, 1)),
            ("pts", (6, M)),  # obstacle pieces: rows a (2), b (2), outward normal n (2)
            ("pts_mask", (M, 1)),
        ]
        self.dims = dims
        self.slices: dict[str, tuple[slice, tuple[int, int]]] = {}
        at = 0
        for name, shape in blocks:
            size = shape[0] * shape[1]
            self.slices[name] = (slice(at, at + size), shape)
            at += size
        self.size = at

    def unpack(self, p: ca.SX) -> dict[str, ca.SX]:
        out = {}
        for name, (sl, shape) in self.slices.items():
            out[name] = ca.reshape(p[sl.start : sl.stop], shape[0], shape[1])
        return out

    def pack(self, values: dict[str, np.ndarray | float]) -> np.ndarray:
        """The flat vector from named values (numpy, shapes as in the layout); every block is required."""
        vec = np.zeros(self.size)
        for name, (sl, shape) in self.slices.items():
            vec[sl] = np.asarray(values[name], dtype=float).reshape(shape).ravel(order="F")
        return vec


def rollout(x0: ca.SX, U: ca.SX, h: ca.SX) -> tuple[ca.SX, ca.SX]:
    """(2, P) positions and (2, P) velocities at steps 1..P from x0 = [p; v] and U (2, P)."""
    p, v = x0[0:2], x0[2:4]
    ps, vs = [], []
    for k in range(U.shape[1]):
        p = p + h * v + 0.5 * h * h * U[:, k]
        v = v + h * U[:, k]
        ps.append(p)
        vs.append(v)
    return ca.horzcat(*ps), ca.horzcat(*vs)


def _sqrtw(w: ca.SX) -> ca.SX:
    return ca.sqrt(w + W_EPS)


def _dist(a: ca.SX, b: ca.SX) -> ca.SX:
    d = a - b
    return ca.sqrt(d[0] ** 2 + d[1] ** 2 + DIST_EPS)


# -- cost terms of one prediction step as residual vectors (cost = sumsqr(residual)) ---------
# p, v: (2,) predicted position and velocity at step k; u: (2,) the acceleration that led there;
# nbr: (2N,) the neighbours' predicted positions at step k; pts: (6, M) obstacle pieces.


def obstacle_distance(p: ca.SX, piece: ca.SX) -> ca.SX:
    """Distance from p to an obstacle piece [a; b; n]: the segment a-b of a surface seen from the n side.

    Signed across the segment's interior (negative behind the surface), so a plan cannot
    hop through a wall between two samples, which the distance to points allowed; beyond
    the ends (and for a single point, a = b) the plain distance, so going round a wall's
    end is free.
    """
    a, b, n = piece[0:2], piece[2:4], piece[4:6]
    e = b - a
    ee = ca.sumsqr(e)
    s = ca.dot(p - a, e) / (ee + 1e-9)
    c = a + ca.fmin(ca.fmax(s, 0.0), 1.0) * e
    inside = ca.logic_and(ca.logic_and(s > 0.0, s < 1.0), ee > 1e-6)
    return ca.if_else(inside, ca.dot(p - c, n), _dist(p, c))


def r_tracking(p: ca.SX, p_ref: ca.SX, has_ref: ca.SX, w_t: ca.SX) -> ca.SX:
    return _sqrtw(w_t) * has_ref * (p_ref - p)


def r_speed(v: ca.SX, v_ref: ca.SX, w_s: ca.SX) -> ca.SX:
    return _sqrtw(w_s) * (ca.sumsqr(v) - v_ref**2)


def r_direction(v: ca.SX, u_dir: ca.SX, w_d: ca.SX) -> ca.SX:
    along = ca.dot(u_dir, v)
    return _sqrtw(w_d) * (1.0 - along * ca.fabs(along) / (ca.sumsqr(v) + DIR_EPS))


def r_obstacle(p: ca.SX, pts: ca.SX, mask: ca.SX, alpha: ca.SX, radius: ca.SX, w_o: ca.SX) -> ca.SX:
    """sqrt of the logistic of the nearest point's distance; masked points count as 1 km away."""
    d_min = ca.SX(1e3)
    for m in range(pts.shape[1]):
        d_min = ca.fmin(d_min, obstacle_distance(p, pts[:, m]) + (1.0 - mask[m]) * 1e3)
    z = ca.fmin(ca.fmax(alpha * (d_min - radius), -LOGIT_CLIP), LOGIT_CLIP)  # no 0 * inf in the derivative
    return _sqrtw(w_o) / ca.sqrt(1.0 + ca.exp(z))


def r_inter_agent(p: ca.SX, nbr: ca.SX, mask: ca.SX, beta: ca.SX, radius: ca.SX, w_i: ca.SX) -> ca.SX:
    out = []
    for j in range(mask.shape[0]):
        d = _dist(p, nbr[2 * j : 2 * j + 2])
        out.append(mask[j] * ca.fmax(0.0, (beta * radius - d) / ((beta - 2.0) * radius)))
    return _sqrtw(w_i) * ca.vertcat(*out)


def r_effort(u: ca.SX, w_u: ca.SX) -> ca.SX:
    return _sqrtw(w_u) * u


def r_bounds(v: ca.SX, u: ca.SX, v_max: ca.SX, u_max: ca.SX, w_b: ca.SX) -> ca.SX:
    """The norm bounds |v| <= v_max, |u| <= u_max as a steep penalty (u also has the box +-u_max)."""
    return _sqrtw(w_b) * ca.vertcat(ca.fmax(0.0, ca.sumsqr(v) - v_max**2), ca.fmax(0.0, ca.sumsqr(u) - u_max**2))


def r_clearance(
    p: ca.SX,
    pts: ca.SX,
    pts_mask: ca.SX,
    nbr: ca.SX,
    nbr_mask: ca.SX,
    radius: ca.SX,
    margin_obstacle: ca.SX,
    margin_neighbour: ca.SX,
    w_c: ca.SX,
) -> ca.SX:
    out = []
    for m in range(pts.shape[1]):
        out.append(pts_mask[m] * ca.fmax(0.0, radius + margin_obstacle - obstacle_distance(p, pts[:, m])))
    for j in range(nbr_mask.shape[0]):
        out.append(nbr_mask[j] * ca.fmax(0.0, 2.0 * radius + margin_neighbour - _dist(p, nbr[2 * j : 2 * j + 2])))
    return _sqrtw(w_c) * ca.vertcat(*out)


TERMS = ("tracking", "speed", "direction", "obstacle", "inter_agent", "effort", "clearance", "bounds")


@dataclass
class Problem:
    """The NLP: x = vec(U) (2P,) in the box +-u_max, parameter p (layout.size,), cost f (g is empty)."""

    dims: Dims
    layout: Layout
    x: ca.MX
    p: ca.MX
    f: ca.MX
    g: ca.MX
    terms: ca.Function  # (x, p) -> (len(TERMS),) cost of each term
    trajectory: ca.Function  # (x, p) -> (positions (2, P), velocities (2, P))
    gn_hessian: ca.Function  # Hessian of the Lagrangian, Gauss-Newton for the cost part


def build_problem(dims: Dims) -> Problem:
    """The NLP from one prediction step's residual function mapped over the horizon.

    Mapping one small step function (and its 6-column Jacobian) keeps the generated C
    small and fast; the rollout is linear in U, so the Gauss-Newton Hessian is
    T^T blockdiag(J_k^T J_k) T with T = d(p, v, u)_k / dU.
    """
    layout = Layout(dims)
    P_, N, M = dims.horizon, dims.neighbours, dims.points
    ps = ca.SX.sym("p", layout.size)
    q = layout.unpack(ps)
    common_names = [n for n in layout.slices if n not in ("p_ref", "nbr", "x0")]
    common = ca.vertcat(*[ps[layout.slices[n][0]] for n in common_names])

    # one step: z = [p; v; u], its reference and neighbours -> residual, J^T J, per-term costs
    z = ca.SX.sym("z", 6)
    c = ca.SX.sym("c", common.shape[0])
    cq = dict(
        zip(
            common_names,
            ca.vertsplit(
                c, np.cumsum([0] + [layout.slices[n][1][0] * layout.slices[n][1][1] for n in common_names]).tolist()
            ),
            strict=True,
        )
    )
    pts = ca.reshape(cq["pts"], 6, M)
    pref_k = ca.SX.sym("pref", 2)
    nbr_k = ca.SX.sym("nbr", 2 * N)
    pk, vk, uk = z[0:2], z[2:4], z[4:6]
    parts = {
        "tracking": r_tracking(pk, pref_k, cq["has_ref"], cq["w_t"]),
        "speed": r_speed(vk, cq["v_ref"], cq["w_s"]),
        "direction": r_direction(vk, cq["u_dir"], cq["w_d"]),
        "obstacle": r_obstacle(pk, pts, cq["pts_mask"], cq["alpha"], cq["radius"], cq["w_o"]),
        "inter_agent": r_inter_agent(pk, nbr_k, cq["nbr_mask"], cq["beta"], cq["radius"], cq["w_i"]),
        "effort": r_effort(uk, cq["w_u"]),
        "clearance": r_clearance(
            pk,
            pts,
            cq["pts_mask"],
            nbr_k,
            cq["nbr_mask"],
            cq["radius"],
            cq["margin_obstacle"],
            cq["margin_neighbour"],
            cq["w_c"],
        ),
        "bounds": r_bounds(vk, uk, cq["v_max"], cq["u_max"], cq["w_b"]),
    }
    r = ca.vertcat(*[parts[t] for t in TERMS])
    Jz = ca.jacobian(r, z)
    step_f = ca.Function("prc_step", [z, pref_k, nbr_k, c], [ca.sumsqr(r)])
    step_terms = ca.Function(
        "prc_step_terms", [z, pref_k, nbr_k, c], [ca.vertcat(*[ca.sumsqr(parts[t]) for t in TERMS])]
    )
    step_gn = ca.Function("prc_step_gn", [z, pref_k, nbr_k, c], [ca.densify(2.0 * ca.mtimes(Jz.T, Jz))])

    # the rollout: Z (6, P) from U, linear; T = dvec(Z)/dU
    xs = ca.SX.sym("u", 2 * P_)
    U = ca.reshape(xs, 2, P_)
    Pos, Vel = rollout(q["x0"], U, q["h"])
    Zs = ca.vertcat(Pos, Vel, U)
    roll = ca.Function("prc_rollout", [xs, ps], [Zs, ca.jacobian(ca.vec(Zs), xs)])
    traj = ca.Function("prc_trajectory", [xs, ps], [Pos, Vel], ["u", "p"], ["pos", "vel"])
    Cf = ca.Function("prc_common", [ps], [common, q["p_ref"], ca.reshape(q["nbr"], 2 * N, P_)])

    x = ca.MX.sym("u", 2 * P_)
    p = ca.MX.sym("p", layout.size)
    Z, T = roll(x, p)
    cm, pref, nbr = Cf(p)
    f = ca.sum2(step_f.map(P_, [False, False, False, True], [False])(Z, pref, nbr, cm))
    terms_mx = ca.sum2(step_terms.map(P_, [False, False, False, True], [False])(Z, pref, nbr, cm))
    blocks = step_gn.map(P_, [False, False, False, True], [False])(Z, pref, nbr, cm)  # (6, 6P)
    B = ca.diagcat(*ca.horzsplit(blocks, 6))
    lam_f = ca.MX.sym("lam_f")
    lam_g = ca.MX.sym("lam_g", 0, 1)
    H = lam_f * ca.mtimes([T.T, B, T])
    gn = ca.Function("nlp_hess_l", [x, p, lam_f, lam_g], [H], ["x", "p", "lam_f", "lam_g"], ["hess_gamma_x_x"])
    terms = ca.Function("prc_terms", [x, p], [terms_mx], ["u", "p"], ["J"])
    return Problem(dims, layout, x, p, f, ca.MX(0, 1), terms, traj, gn)
