"""PRC: predictive reconfiguration control (thesis chapter 4), one drone's MPC.

Each tick: check the inputs, estimate the passage width (DBSCAN, `width.py`), update
mode and kappa (`reconfiguration.py`), build the reference trajectory from the
neighbours' shared predictions shifted by their age (`references.py`), reduce the
lidar scan to the nearest return per angular sector, solve the NLP of `problem.py`
from the cheapest of its starts (the previous plan shifted by the elapsed time, chase
the reference, cruise along u_ref, hold the velocity, brake, and round a blocking wall
through its opening; see `PrcSolver.start`), and send the first predicted velocity.

Where we go beyond the thesis, and why:
- A wall that faces the drone inside its own corridor ahead ("blocked") counts as a
  passage no wider than lambda*r, so the drone goes single file even when it sees
  only that one wall: the authors' drones above the 1 m gap of passage 2 saw a single
  wall, kept their formation and flew into it. A wall is facing when its returns near
  the corridor run more across u_ref than along it (a passage's side walls do not).
- Obstacle avoidance does not depend on the mode or the width: the clearance penalty
  (`problem.r_clearance`) acts on every drone every tick, with symmetric acceleration
  bounds so it can brake (the authors bounded x-acceleration to >= 0).
- The measured velocity is clipped to v_max before the solve, so the bounds are
  always feasible (u = 0 keeps |v|); an answer that is still not usable, or a solve
  past its time budget, is replaced by the previous plan shifted in time (if recent)
  or by braking at u_max, flagged "fallback-..." in the Decision's status. The budget
  is on the solve's own work (its thread's CPU time), not the wall clock: a solve that
  the OS preempted has done nothing wrong, and its lateness is the tick's, which the
  daemon's deadline watch counts and acts on. So a flight in lockstep (`swarm-sil
  eval`) is the same on a loaded machine as on an idle one; on the wall clock one
  preempted solve under a load of 60 on 2 cores changed a passage-2 flight's formation
  error from 0.31 to 0.51 m.
Altitude is held with a bounded P term, as in ERC; yaw is not an output.

`reconfigure=False` is PFC, the thesis' predictive formation control without
reconfiguration (after Soria et al. 2021): the same NLP and solver, the formation
always at kappa 1, never single file, no blocking-wall steering. The width is still
estimated and reported, driving nothing, so metrics tell the open field from a passage
the same way for both.
"""

from __future__ import annotations

import math
import time

import numpy as np
from pydantic import Field

from companion.control.formation import formation_width, offsets_enu, slot_gap
from companion.control.prc.problem import Dims, Problem, build_problem
from companion.control.prc.solver import DEFAULT_VARIANT, VARIANTS, PrcSolver
from companion.control.prediction import read_paths
from companion.control.reconfiguration import Reconfiguration, ReconfigurationTuning
from companion.control.references import formation_reference, leader_index, tailgating_reference
from companion.control.types import ControllerSetup, Decision, Mode, Observation, checked_geometry
from companion.control.width import estimate_width, lateral

_PROBLEMS: dict[Dims, Problem] = {}  # symbolic problems are immutable; built once per size per process


def _problem(dims: Dims) -> Problem:
    if dims not in _PROBLEMS:
        _PROBLEMS[dims] = build_problem(dims)
    return _PROBLEMS[dims]


class PrcParams(ReconfigurationTuning):
    """PRC tuning. Weights start from the authors' (W_sep 2, W_dir 1, W_nav 5, W_u 0.4, W_obs 5, W_col 2)."""

    w_track: float = Field(default=6.0, ge=0.0, description="J_t tracking weight")
    w_speed: float = Field(default=5.0, ge=0.0, description="J_s speed weight")
    w_dir: float = Field(default=1.0, ge=0.0, description="J_d direction weight")
    w_obs: float = Field(default=5.0, ge=0.0, description="J_o logistic obstacle weight")
    w_col: float = Field(default=2.0, ge=0.0, description="J_i inter-agent weight")
    w_u: float = Field(default=0.4, ge=0.0, description="J_u effort weight")
    w_clear: float = Field(default=8000.0, ge=0.0, description="J_c clearance penalty weight (hard-ish)")
    w_bounds: float = Field(default=1000.0, ge=0.0, description="J_b penalty on |v| > v_max, |u| > u_max")
    alpha: float = Field(default=4.0, gt=0.0, description="logistic steepness, 1/m")
    beta: float = Field(default=3.0, gt=2.0, description="inter-agent cost within beta * r")
    margin_obstacle: float = Field(default=0.15, ge=0.0, description="clearance kept beyond r from obstacles, m")
    margin_neighbour: float = Field(default=0.4, ge=0.0, description="clearance kept beyond 2r from neighbours, m")
    horizon_steps: int = Field(default=15, ge=2, le=60, description="P")
    step: float = Field(default=0.3, gt=0.0, le=2.0, description="prediction step, s")
    max_neighbours: int = Field(default=6, ge=1, le=32, description="neighbour slots in the NLP")
    max_points: int = Field(default=16, ge=4, le=72, description="obstacle points (angular sectors) in the NLP")
    kappa_rise_rate: float = Field(default=0.4, gt=0.0, description="kappa's largest growth rate, 1/s")
    piece_radius: float = Field(
        default=0.5, gt=0.0, description="returns within this of a sector's nearest form its piece, m"
    )
    block_range: float = Field(default=2.5, ge=0.0, description="a facing wall this far ahead in the corridor blocks")
    block_corridor: float | None = Field(default=None, gt=0.0, description="corridor half-width, m (r + 0.15)")
    solver: str = Field(default=DEFAULT_VARIANT, description="solver variant (see prc.solver.VARIANTS)")
    time_budget_s: float = Field(
        default=0.05, gt=0.0, description="a solve that worked longer (CPU s) is replaced by the fallback"
    )
    plan_max_age_s: float = Field(default=0.6, ge=0.0, description="the previous plan is reused this long at most")
    reconfigure: bool = Field(default=True, description="False: PFC, the full formation always (kappa 1)")
    shared_kappa: bool = Field(
        default=True, description="in formation, the smallest kappa of the drones flying it: the shape shrinks as one"
    )
    keep_file: bool = Field(default=True, description="stay in single file while the drone followed is in it")


class PrcController:
    """One drone's PRC. State across ticks: mode filter, previous plan (warm start, fallback)."""

    name = "prc"

    def __init__(self, setup: ControllerSetup, params: PrcParams | None = None) -> None:
        offsets, u_ref = checked_geometry(setup)
        self.setup = setup
        self.params = prm = params or PrcParams()
        if prm.solver not in VARIANTS:
            raise ValueError(f"prc: unknown solver {prm.solver!r}; allowed: {', '.join(VARIANTS)}")
        r = setup.radius
        self.u_ref = u_ref
        self.offsets = offsets
        self.slots = offsets_enu(offsets, self.u_ref)
        self.d_ref = prm.gap(r)
        self.corridor = prm.block_corridor or r + 0.15
        self.width_params = prm.width_params()
        self.reconf = Reconfiguration(
            r, formation_width(offsets), prm.reconfig_params(), (2.0 * r + prm.margin_neighbour) / slot_gap(offsets)
        )
        self.dims = Dims(prm.horizon_steps, prm.max_neighbours, prm.max_points)
        self.problem = _problem(self.dims)
        self.solver = PrcSolver(self.problem, prm.solver)
        self.layout = self.problem.layout
        P = prm.horizon_steps
        self._u = np.zeros((2, P))  # previous plan's accelerations
        self._plan_t: float | None = None  # when the previous plan was made
        self._plan_pos = np.zeros((0, 2))  # its positions at plan_t + (k+1) h
        self._plan_vel = np.zeros((0, 2))
        self._last_t: float | None = None
        self._fixed: dict[str, np.ndarray | float] = {
            "h": prm.step,
            "v_ref": setup.v_ref,
            "v_max": setup.max_speed,
            "u_max": setup.max_accel,
            "radius": r,
            "w_t": prm.w_track,
            "w_s": prm.w_speed,
            "w_d": prm.w_dir,
            "w_o": prm.w_obs,
            "w_i": prm.w_col,
            "w_u": prm.w_u,
            "w_c": prm.w_clear,
            "w_b": prm.w_bounds,
            "alpha": prm.alpha,
            "beta": prm.beta,
            "margin_obstacle": prm.margin_obstacle,
            "margin_neighbour": prm.margin_neighbour,
            "u_dir": self.u_ref,
        }

    # -- inputs ------------------------------------------------------------------------------
    def _neighbours(self, obs: Observation) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
        """(m, P+1, 2) neighbours' positions at t + k h (k = 0..P), (m,) ids, (m,) tailgating flags, (m,)
        their kappas, (m,) cooperative flags; how many were dropped (`prediction.read_paths`)."""
        P, h = self.params.horizon_steps, self.params.step
        others = [nb for nb in obs.neighbours if nb.drone_id != self.setup.drone_id]
        paths, keep, dropped = read_paths(others, obs.t + h * np.arange(P + 1), limit=1e6)
        kept = [others[i] for i in np.flatnonzero(keep)]
        ids = np.array([int(nb.drone_id) for nb in kept], dtype=int)
        tail = np.array([nb.mode == "tailgating" for nb in kept], dtype=bool)
        kappas = np.array([float(nb.kappa) for nb in kept], dtype=float)
        coop = np.array([nb.cooperative for nb in kept], dtype=bool)
        return paths[keep, :, :2], ids, tail, kappas, coop, dropped

    @staticmethod
    def _points(obs: Observation) -> tuple[np.ndarray, int]:
        try:
            pts = np.asarray(obs.obstacle_points, dtype=float).reshape(-1, 2)
        except (ValueError, TypeError):
            return np.zeros((0, 2)), -1
        ok = np.all(np.isfinite(pts), axis=1) & np.all(np.abs(pts) < 1e6, axis=1)
        return pts[ok], int(len(pts) - ok.sum())

    def _obstacle_pieces(self, p: np.ndarray, pts: np.ndarray) -> np.ndarray:
        """(K, 6) surface pieces [a, b, n], K <= max_points, from the scan.

        Centre: the nearest return in each angular sector (within the sensing range).
        Piece: the line through it along the principal direction of the returns within
        piece_radius of it, cut to their extent; n its normal towards the drone. A lone
        return gives a point (a = b, n towards the drone).
        """
        if len(pts) == 0:
            return np.zeros((0, 6))
        rel = pts - p
        d = np.hypot(rel[:, 0], rel[:, 1])
        keep = d <= self.setup.sensing_range
        if not keep.any():
            return np.zeros((0, 6))
        pts, rel, d = pts[keep], rel[keep], d[keep]
        m = self.params.max_points
        sector = np.floor((np.arctan2(rel[:, 1], rel[:, 0]) + math.pi) / (2 * math.pi) * m).astype(int) % m
        order = np.lexsort((d, sector))
        first = np.ones(len(order), dtype=bool)
        first[1:] = sector[order][1:] != sector[order][:-1]
        centre = pts[order[first]]  # (K, 2)
        off = pts[None, :, :] - centre[:, None, :]  # (K, R, 2)
        near = np.hypot(off[..., 0], off[..., 1]) <= self.params.piece_radius  # (K, R), includes the centre
        cnt = near.sum(axis=1)
        mean = (off * near[..., None]).sum(axis=1) / cnt[:, None]
        dev = (off - mean[:, None, :]) * near[..., None]
        sxx, syy, sxy = (dev[..., 0] ** 2).sum(1), (dev[..., 1] ** 2).sum(1), (dev[..., 0] * dev[..., 1]).sum(1)
        ang = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)
        tan = np.column_stack([np.cos(ang), np.sin(ang)])  # (K, 2)
        proj = np.where(near, (off * tan[:, None, :]).sum(axis=2), np.nan)
        lo, hi = np.nanmin(proj, axis=1), np.nanmax(proj, axis=1)
        single = (cnt < 2) | (hi - lo < 1e-3)
        lo[single] = hi[single] = 0.0
        a = centre + lo[:, None] * tan
        b = centre + hi[:, None] * tan
        nrm = np.column_stack([-tan[:, 1], tan[:, 0]])
        to_drone = p - centre
        side = np.sign((nrm * to_drone).sum(axis=1))
        nrm = nrm * np.where(side == 0.0, 1.0, side)[:, None]
        dist = np.hypot(to_drone[:, 0], to_drone[:, 1])
        nrm[single] = to_drone[single] / np.maximum(dist[single], 1e-9)[:, None]
        return np.column_stack([a, b, nrm])

    def _blocked(self, p: np.ndarray, pts: np.ndarray) -> float | None:
        """Lateral offset of the opening to steer for when a facing wall blocks the corridor ahead, else None.

        Blocked: returns within the corridor (|lateral| < corridor) less than block_range
        ahead, on a surface that runs more across u_ref than along it (a passage's side
        walls do not). The opening: the lateral gap, wide enough for 2(r + margin), in the
        returns of the wall's front layer that is nearest to the travel line.
        """
        if len(pts) < 2 or self.params.block_range <= 0.0:
            return None
        rel = pts - p
        along = rel @ self.u_ref
        lat = lateral(rel, self.u_ref)
        ahead = (along > 0.0) & (along < self.params.block_range)
        hit = ahead & (np.abs(lat) < self.corridor)
        if not hit.any():
            return None
        nearest = pts[hit][np.argmin(along[hit])]
        local = rel[np.hypot(*(pts - nearest).T) < self.params.piece_radius]
        if len(local) >= 2:
            spread = local - local.mean(axis=0)
            _, vec = np.linalg.eigh(spread.T @ spread)
            if abs(float(vec[:, 1] @ self.u_ref)) >= math.cos(math.radians(45.0)):
                return None  # runs along the travel direction: a side wall, not a block
        a_face = float(along[hit].min())
        layer = np.sort(lat[(along > a_face - 0.2) & (along < a_face + 0.6)])
        need = 2.0 * (self.setup.radius + self.params.margin_obstacle)
        cands = [layer[0] - need, layer[-1] + need]  # round either end of what is seen
        wide = np.diff(layer) > need
        cands += list(0.5 * (layer[:-1][wide] + layer[1:][wide]))
        return float(min(cands, key=abs))

    # -- the tick ----------------------------------------------------------------------------
    def decide(self, obs: Observation) -> Decision:
        t0 = time.perf_counter()
        s, prm = self.setup, self.params
        try:
            pos3 = np.asarray(obs.position, dtype=float).reshape(-1)[:3]
            vel3 = np.asarray(obs.velocity, dtype=float).reshape(-1)[:3]
            t = float(obs.t)
        except (ValueError, TypeError):
            return self._fallback(t0, 0.0, np.zeros(3), np.zeros(3), "fallback-bad-own-state", {})
        if len(pos3) < 3 or len(vel3) < 3 or not (np.all(np.isfinite(pos3)) and np.all(np.isfinite(vel3))):
            return self._fallback(t0, t if math.isfinite(t) else 0.0, None, None, "fallback-bad-own-state", {})
        if not math.isfinite(t):
            return self._fallback(t0, 0.0, pos3, vel3, "fallback-bad-time", {})
        p, v = pos3[:2], vel3[:2]
        dt = s.dt if self._last_t is None or not 0.0 < t - self._last_t < 1.0 else t - self._last_t
        self._last_t = t

        nbr, ids, tail, kappas, coop, dropped_nbrs = self._neighbours(obs)
        pts, dropped_pts = self._points(obs)

        est = estimate_width(p, pts, self.u_ref, s.sensing_range, self.width_params)
        width = None if est is None else est.width
        # a drone its companion no longer flies (landing, holding, overridden) is avoided, never followed: its
        # autopilot may be lost (PX4 SIH landing blind: its estimate ran off at 1.5 m/s, and the others with it)
        flying = np.flatnonzero(coop)
        k_in = leader_index(p, nbr[flying, 0], self.u_ref) if len(flying) else None
        k_lead = int(flying[k_in]) if k_in is not None else None
        if prm.reconfigure:
            opening = self._blocked(p, pts)
            blocked = opening is not None
            # a drone in the file stays in it while the one it follows does: the file leaves the
            # passage front first, and one pushed back into the open at the mouth keeps its place
            queued = self.reconf.mode == "tailgating" and k_lead is not None and bool(tail[k_lead])
            w_eff = width
            if blocked or (queued and prm.keep_file):
                w_eff = min(width if width is not None else math.inf, self.reconf.enter_width)
            mode, kappa = self.reconf.update(w_eff, dt)
            if mode == "formation" and prm.shared_kappa:
                # each drone's own kappa would have the front, at a narrowing, shrink towards a rear
                # still at full scale, so the rest held it back at the mouth (10 drones stalled there)
                heard = kappas[coop & ~tail & np.isfinite(kappas)]
                kappa = float(min(kappa, np.clip(heard, 0.0, 1.0).min(initial=1.0)))
        else:  # PFC: the width is only reported; self.reconf stays at formation, kappa 1 (the fallback reads it)
            opening, blocked, mode, kappa = None, False, "formation", 1.0

        # reference trajectory p*_i at t + k h, k = 1..P
        P = prm.horizon_steps
        ref = np.zeros((P, 2))
        has_ref = 0.0
        v_ref = s.v_ref
        leader = -1
        if len(ids):
            if mode == "formation":
                # the formation is the drones flying it: one still in single file is not waited for (it
                # follows its leader's speed, so a formation waiting for it would hold the whole file)
                ok = (ids >= 0) & (ids < len(self.offsets)) & ~tail & coop
                c = formation_reference(
                    s.drone_id, np.zeros((int(ok.sum()), 2)), ids[ok], self.offsets, self.u_ref, kappa
                )
                if c is not None:
                    ref = nbr[ok, 1:].mean(axis=0) + c
                    has_ref = 1.0
            elif k_lead is not None:
                leader = int(ids[k_lead])
                ref = nbr[k_lead, 1:] + tailgating_reference(np.zeros(2), self.u_ref, self.d_ref)
                has_ref = 1.0
                # in file the desired speed is the leader's (along u_ref), not v_ref: a follower
                # that keeps v_ref while the leader slows at the gap overtakes it there
                lead_v = float((nbr[k_lead, 1] - nbr[k_lead, 0]) @ self.u_ref) / prm.step
                v_ref = float(np.clip(lead_v, 0.0, s.v_ref))
        if has_ref == 0.0 and opening is not None:  # leading into a blocking wall: steer for its opening
            ref, has_ref = self._opening_path(p, opening), 1.0

        # neighbours in the NLP: the nearest max_neighbours over the horizon
        N, M = prm.max_neighbours, prm.max_points
        nbr_block = np.zeros((2 * N, P))
        nbr_mask = np.zeros(N)
        if len(ids):
            closest = np.argsort(np.hypot(*(nbr[:, :, :] - p).transpose(2, 0, 1)).min(axis=1))[:N]
            for slot, j in enumerate(closest):
                nbr_block[2 * slot : 2 * slot + 2] = nbr[j, 1:].T
                nbr_mask[slot] = 1.0
        sec = self._obstacle_pieces(p, pts)
        pts_block = np.zeros((6, M))
        pts_mask = np.zeros(M)
        pts_block[:, : len(sec)] = sec.T
        pts_mask[: len(sec)] = 1.0
        far = np.concatenate([p + 1e3, p + 1e3, [1.0, 0.0]])
        pts_block[:, len(sec) :] = far[:, None]  # far away: inert even where unmasked terms read them

        v_clip = v * min(1.0, s.max_speed / max(float(np.hypot(*v)), 1e-9))
        values = dict(self._fixed)
        values.update(
            has_ref=has_ref,
            v_ref=v_ref,
            x0=np.concatenate([p, v_clip]),
            p_ref=ref.T,
            nbr=nbr_block,
            nbr_mask=nbr_mask,
            pts=pts_block,
            pts_mask=pts_mask,
        )
        pvec = self.layout.pack(values)
        way = self._opening_path(p, opening) if opening is not None else None
        res = self.solver.solve(pvec, self._starts(t, p, v_clip, v_ref, ref if has_ref else None, way))

        diag = {
            "width": -1.0 if width is None else width,
            "blocked": float(blocked),
            "neighbours": float(len(ids)),
            "leader_id": float(leader),
            "d_ref": self.d_ref,
            "has_ref": has_ref,
            "obstacle_points": float(len(pts)),
            "obstacle_pieces": float(len(sec)),
            "dropped_points": float(dropped_pts),
            "dropped_neighbours": float(dropped_nbrs),
            "min_obstacle_distance": float(np.hypot(*(pts - p).T).min()) if len(pts) else -1.0,
            "min_neighbour_distance": float(np.hypot(*(nbr[:, 0] - p).T).min()) if len(ids) else -1.0,
            "nlp_time_s": res.solve_time_s,
            "cost": res.cost if math.isfinite(res.cost) else -1.0,
        }
        if not res.ok or res.cpu_time_s > prm.time_budget_s:
            why = res.why if not res.ok else "overrun"
            if res.ok:
                self._u = res.u  # too late for this tick, still the best warm start for the next
            return self._fallback(t0, t, pos3, vel3, f"fallback-{why}", diag)

        pos, vel = self.problem.trajectory(res.u.T.ravel(), pvec)
        pos, vel = np.asarray(pos).T, np.asarray(vel).T  # (P, 2)
        self._u, self._plan_t, self._plan_pos, self._plan_vel = res.u, t, pos, vel
        return self._decision(t0, pos3, vel[0], pos, mode, kappa, "ok", diag)

    # -- helpers -----------------------------------------------------------------------------
    def _opening_path(self, p: np.ndarray, offset: float) -> np.ndarray:
        """(P, 2) reference at v_ref: sideways to the opening's line (offset across u_ref), then along u_ref."""
        P, h, v = self.params.horizon_steps, self.params.step, self.setup.v_ref
        left = np.array([-self.u_ref[1], self.u_ref[0]])
        dist = v * h * np.arange(1, P + 1)
        side = np.minimum(dist, abs(offset))
        fwd = np.maximum(dist - abs(offset), 0.0)
        return p + np.outer(np.sign(offset) * side, left) + np.outer(fwd, self.u_ref)

    def _starts(
        self, t: float, p: np.ndarray, v: np.ndarray, v_ref: float, ref: np.ndarray | None, way: np.ndarray | None
    ) -> np.ndarray:
        """(K, 2, P) candidate starts for the solver: the shifted previous plan, chase the reference (if any),
        cruise along u_ref, hold, brake, and round a blocking wall through its opening (`way`, if one blocks).
        The last is for a follower whose leader's path lies beyond the wall's corner: none of the others leads
        round it, and from them the solve settled in the pocket beside a passage's mouth."""
        P = self.params.horizon_steps
        velocities = np.stack([np.tile(w, (P, 1)) for w in (self.u_ref * v_ref, v, np.zeros(2))])  # (3, P, 2)
        starts = [self._shifted_u(t)[None], self._towards(p, v, velocities, chase=False)]
        for path in (ref, way):
            if path is not None:
                starts.append(self._towards(p, v, path[None], chase=True))
        return np.concatenate(starts)

    def _towards(self, p: np.ndarray, v: np.ndarray, targets: np.ndarray, chase: bool) -> np.ndarray:
        """(K, 2, P) accelerations (each axis within u_max) that bring the velocity to targets[:, k] at step k,
        or with `chase`, the position onto targets[:, k] (a velocity towards it, closing in 1 s, within v_max)."""
        h, u_max, v_max = self.params.step, self.setup.max_accel, self.setup.max_speed
        K, P = targets.shape[:2]
        u = np.empty((K, 2, P))
        p, v = np.tile(p, (K, 1)), np.tile(v, (K, 1))
        for k in range(P):
            want = targets[:, k]
            if chase:
                want = want - p
                want = want * np.minimum(1.0, v_max / np.maximum(np.hypot(want[:, 0], want[:, 1]), 1e-9))[:, None]
            uk = np.minimum(np.maximum((want - v) / h, -u_max), u_max)
            u[:, :, k] = uk
            p = p + h * v + 0.5 * h * h * uk
            v = v + h * uk
        return u

    def _shifted_u(self, t: float) -> np.ndarray:
        """The previous plan's accelerations advanced by the time since it was made (last one held)."""
        if self._plan_t is None or not 0.0 <= t - self._plan_t <= self.params.plan_max_age_s * 4:
            return np.zeros_like(self._u)
        P, h = self.params.horizon_steps, self.params.step
        src = h * np.arange(P)
        at = np.clip(src + (t - self._plan_t), 0.0, src[-1])
        return np.array([np.interp(at, src, self._u[a]) for a in range(2)])

    def _decision(
        self,
        t0: float,
        pos3: np.ndarray,
        v_h: np.ndarray,
        path: np.ndarray,
        mode: Mode,
        kappa: float,
        status: str,
        diag: dict[str, float],
    ) -> Decision:
        s = self.setup
        vz = self.params.climb_rate(s.altitude, float(pos3[2]), s.max_speed)
        limit = math.sqrt(max(s.max_speed**2 - vz**2, 0.0))
        n = float(np.hypot(*v_h))
        if not math.isfinite(n):
            v_h, n = np.zeros(2), 0.0
        if n > limit:
            v_h = v_h * (limit / n)
        traj = np.column_stack([path, np.full(len(path), s.altitude)])
        if not np.all(np.isfinite(traj)):
            traj = np.zeros((0, 3))
        return Decision(
            velocity=np.array([v_h[0], v_h[1], vz]),
            trajectory=traj,
            trajectory_dt=self.params.step,
            mode=mode,
            kappa=float(kappa),
            status=status,
            solve_time_s=time.perf_counter() - t0,
            diagnostics=diag,
            reach_s=self.params.step,  # the plan's velocity one step on, where the plan has it (response.py)
        )

    def _fallback(
        self, t0: float, t: float, pos3: np.ndarray | None, vel3: np.ndarray | None, why: str, diag: dict[str, float]
    ) -> Decision:
        """No fresh plan: follow the previous one shifted in time if recent, else brake at u_max."""
        prm, s = self.params, self.setup
        P, h = prm.horizon_steps, prm.step
        mode, kappa = self.reconf.mode, self.reconf.kappa
        if pos3 is None or vel3 is None:  # own state unusable: ask to hold still
            return Decision(np.zeros(3), np.zeros((0, 3)), h, mode, kappa, why, time.perf_counter() - t0, diag)
        age = t - self._plan_t if self._plan_t is not None else math.inf
        if 0.0 <= age <= prm.plan_max_age_s and len(self._plan_pos):
            times = h * np.arange(1, P + 1)
            at = age + times
            path = np.column_stack([np.interp(at, times, self._plan_pos[:, a]) for a in range(2)])
            beyond = at > times[-1]
            path[beyond] += (at[beyond] - times[-1])[:, None] * self._plan_vel[-1]
            v_cmd = np.array([np.interp(age + h, times, self._plan_vel[:, a]) for a in range(2)])
            return self._decision(t0, pos3, v_cmd, path, mode, kappa, why + "-plan", diag)
        # brake: the velocity shrinks by u_max per second along the current direction
        v = vel3[:2] * min(1.0, s.max_speed / max(float(np.hypot(*vel3[:2])), 1e-9))
        speed = float(np.hypot(*v))
        unit = v / speed if speed > 1e-9 else np.zeros(2)
        times = h * np.arange(1, P + 1)
        stop = speed / max(s.max_accel, 1e-9)
        tt = np.minimum(times, stop)
        path = pos3[:2] + unit * (speed * tt - 0.5 * s.max_accel * tt**2)[:, None]
        v_cmd = unit * max(0.0, speed - s.max_accel * h)
        return self._decision(t0, pos3, v_cmd, path, mode, kappa, why + "-brake", diag)
