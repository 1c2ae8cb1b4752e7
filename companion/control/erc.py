"""ERC: event-based reconfiguration control (thesis chapter 3), a potential-field baseline.

Each tick the desired horizontal velocity is a sum of behaviours,
    formation mode:  v_ref u_ref + k_f sum_j (p_j - p_i - kappa (delta_j - delta_i)) + v_obs + v_col
    tailgating mode: v_leader + k_t (p_leader - d_ref u_ref - p_i) + v_obs + v_col
                     (the drone that leads the file: v_ref u_ref + v_obs + v_col)
then the change from the last command is cut at u_max * dt and the speed at v_max.
Repulsion from each obstacle and each neighbour within its alert radius r_a has
magnitude c (1/d - 1/r_a) / d^2, away from it. Mode and kappa come from the passage
width (`width.py`) through the filtered law in `reconfiguration.py`.

Where we differ from the authors' code, and why:
- Tailgating feeds the leader's velocity forward *instead of* adding migration. The
  authors add both, which puts the steady-state gap at d_ref - v_ref/k_t (zero with
  their numbers), so only neighbour repulsion spaced the file.
- Obstacle repulsion uses the nearest point of each obstacle (points grouped with
  DBSCAN), as the authors' nearest point per polygon. Summing every lidar return
  would make the push grow with the beam count.
- The acceleration cut applies to the previous command, not the measured velocity: a
  real autopilot tracks a setpoint with lag, and cutting against the measured velocity
  would throttle the vehicle far below u_max. The command is kept within track_gap of
  the measured velocity so it cannot wind up when the vehicle does not follow.
- The defaults are tuned for the thesis drone (r = 0.2 m, 1.2 m pentagon) flown at
  10 Hz with 0.1-0.2 s of extra latency: a softer formation gain than the authors'
  (consensus over 4 neighbours multiplies it by 5) and d_ref = 5r, not 3r, so a
  file keeps clear of the neighbour alert radius.
Altitude is held with a bounded P term; yaw is not an output (DESIGN.md section 2).
"""

from __future__ import annotations

import math
import time

import numpy as np
import sklearn
from pydantic import Field
from sklearn.cluster import DBSCAN

from companion.control.formation import formation_width
from companion.control.reconfiguration import ReconfigParams, Reconfiguration
from companion.control.references import formation_reference, leader_index, tailgating_reference
from companion.control.types import ControllerSetup, Decision, Observation
from companion.control.width import WidthParams, estimate_width
from companion.settings import Strict

_MIN_DIST = 0.05  # m: repulsion is evaluated no closer than this, so it stays finite


class ErcParams(Strict):
    """ERC tuning. Distances default to multiples of the drone radius r when None."""

    k_form: float = Field(default=0.4, ge=0.0, description="formation gain per neighbour, 1/s")
    k_tail: float = Field(default=1.0, ge=0.0, description="tailgating gain, 1/s")
    w_obs: float = Field(default=8.0, ge=0.0, description="obstacle repulsion weight")
    c_obs: float = Field(default=0.5, ge=0.0, description="obstacle repulsion strength, m^3/s")
    w_col: float = Field(default=8.0, ge=0.0, description="neighbour repulsion weight")
    c_col: float = Field(default=2.0, ge=0.0, description="neighbour repulsion strength, m^3/s")
    alert_obstacle: float | None = Field(default=None, gt=0.0, description="obstacle alert radius, m (3r)")
    alert_neighbour: float | None = Field(default=None, gt=0.0, description="neighbour alert radius, m (3r)")
    d_ref: float | None = Field(default=None, gt=0.0, description="gap behind the leader in single file, m (5r)")
    lam: float = Field(default=12.0, gt=2.0, description="tailgating when the width <= lam * r")
    exit_band: float = Field(default=0.4, ge=0.0, description="m above lam*r before leaving tailgating")
    exit_hold_s: float = Field(default=0.5, ge=0.0, description="the wide passage must hold this long, s")
    kappa_rise_rate: float = Field(default=0.5, gt=0.0, description="kappa's largest growth rate, 1/s")
    dbscan_eps: float = Field(default=0.4, gt=0.0, description="DBSCAN radius for grouping points, m")
    dbscan_min_samples: int = Field(default=2, ge=1)
    k_alt: float = Field(default=1.0, ge=0.0, description="altitude P gain, 1/s")
    max_climb: float = Field(default=1.0, gt=0.0, description="|vz| bound, m/s")
    track_gap: float = Field(default=1.0, gt=0.0, description="command kept within this of measured velocity, m/s")
    horizon_steps: int = Field(default=15, ge=1, le=200, description="predicted trajectory length")
    horizon_dt: float = Field(default=0.1, gt=0.0, description="predicted trajectory step, s")


def _repulsion(rel: np.ndarray, alert: float, strength: float) -> np.ndarray:
    """Sum of c (1/d - 1/r_a)/d^2 along rel/d for the (k, 2) away-vectors rel within r_a."""
    if len(rel) == 0 or strength == 0.0:
        return np.zeros(2)
    d = np.hypot(rel[:, 0], rel[:, 1])
    near = d < alert
    if not near.any():
        return np.zeros(2)
    rel, d = rel[near], d[near]
    dc = np.maximum(d, _MIN_DIST)
    unit = np.where(d[:, None] > 1e-9, rel / np.maximum(d, 1e-9)[:, None], 0.0)
    mag = strength * (1.0 / dc - 1.0 / alert) / dc**2
    return (mag[:, None] * unit).sum(axis=0)


def _nearest_per_obstacle(rel: np.ndarray, eps: float) -> np.ndarray:
    """For drone-relative points (k, 2): the nearest point of each obstacle (single-linkage groups at eps)."""
    if len(rel) <= 1:
        return rel
    with sklearn.config_context(assume_finite=True, skip_parameter_validation=True):
        labels = DBSCAN(eps=eps, min_samples=1, algorithm="brute").fit(rel).labels_
    d = np.hypot(rel[:, 0], rel[:, 1])
    out = [rel[labels == lab][np.argmin(d[labels == lab])] for lab in np.unique(labels)]
    return np.array(out)


def _clip_norm(v: np.ndarray, limit: float) -> np.ndarray:
    n = float(np.hypot(*v))
    return v * (limit / n) if n > limit else v


class ErcController:
    """One drone's ERC. State across ticks: the mode filter and the last command."""

    name = "erc"

    def __init__(self, setup: ControllerSetup, params: ErcParams | None = None) -> None:
        offsets = np.asarray(setup.offsets, dtype=float)
        if offsets.ndim != 2 or offsets.shape[1] != 2 or not 0 <= setup.drone_id < len(offsets):
            raise ValueError(f"drone_id {setup.drone_id} has no slot in offsets of shape {offsets.shape}")
        u = np.asarray(setup.u_ref, dtype=float)[:2]
        if not np.all(np.isfinite(u)) or np.hypot(*u) < 1e-9:
            raise ValueError("u_ref must be a finite non-zero 2-D vector")
        self.setup = setup
        self.params = params or ErcParams()
        p, r = self.params, setup.radius
        self.u_ref = u / np.hypot(*u)
        self.offsets = offsets
        self.alert_obstacle = p.alert_obstacle or 3.0 * r
        self.alert_neighbour = p.alert_neighbour or 3.0 * r
        self.d_ref = p.d_ref or 5.0 * r
        self.width_params = WidthParams(eps=p.dbscan_eps, min_samples=p.dbscan_min_samples)
        self.reconf = Reconfiguration(
            r,
            formation_width(offsets),
            ReconfigParams(lam=p.lam, exit_band=p.exit_band, exit_hold_s=p.exit_hold_s, kappa_rise_rate=p.kappa_rise_rate),
        )
        self._last_t: float | None = None
        self._last_cmd: np.ndarray | None = None  # (2,) horizontal

    # -- inputs ------------------------------------------------------------------------------
    def _neighbours(self, obs: Observation) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
        """Neighbours' (m, 2) positions at obs.t, (m, 2) velocities, (m,) ids; and how many were dropped."""
        pos, vel, ids, dropped = [], [], [], 0
        for nb in obs.neighbours:
            if nb.drone_id == self.setup.drone_id:
                continue
            try:
                q = np.asarray(nb.position_at(obs.t), dtype=float).reshape(3)
                w = np.asarray(nb.velocity, dtype=float).reshape(3)
            except (ValueError, TypeError, IndexError):
                dropped += 1
                continue
            if not (np.all(np.isfinite(q)) and np.all(np.isfinite(w))):
                dropped += 1
                continue
            pos.append(q[:2])
            vel.append(w[:2])
            ids.append(nb.drone_id)
        if not pos:
            return np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, dtype=int), dropped
        return np.array(pos), np.array(vel), np.array(ids, dtype=int), dropped

    @staticmethod
    def _points(obs: Observation) -> tuple[np.ndarray, int]:
        try:
            pts = np.asarray(obs.obstacle_points, dtype=float).reshape(-1, 2)
        except (ValueError, TypeError):
            return np.zeros((0, 2)), -1
        ok = np.all(np.isfinite(pts), axis=1)
        return pts[ok], int(len(pts) - ok.sum())

    # -- the tick ----------------------------------------------------------------------------
    def decide(self, obs: Observation) -> Decision:
        t0 = time.perf_counter()
        s, prm = self.setup, self.params
        pos3 = np.asarray(obs.position, dtype=float).reshape(-1)[:3]
        vel3 = np.asarray(obs.velocity, dtype=float).reshape(-1)[:3]
        if len(pos3) < 3 or len(vel3) < 3 or not (np.all(np.isfinite(pos3)) and np.all(np.isfinite(vel3))):
            return self._fallback(obs, t0, "bad-own-state")
        p, v = pos3[:2], vel3[:2]
        dt = s.dt if self._last_t is None or not 0.0 < obs.t - self._last_t < 1.0 else obs.t - self._last_t
        self._last_t = obs.t

        nbr, nbr_vel, nbr_ids, dropped_nbrs = self._neighbours(obs)
        pts, dropped_pts = self._points(obs)

        est = estimate_width(p, pts, self.u_ref, s.sensing_range, self.width_params)
        mode, kappa = self.reconf.update(None if est is None else est.width, dt)

        # behaviours
        u = self.u_ref
        leader = -1
        if mode == "formation":
            v_des = s.v_ref * u
            ref = formation_reference(s.drone_id, nbr, nbr_ids, self.offsets, u, kappa)
            if ref is not None:
                n_slot = int(np.count_nonzero((nbr_ids >= 0) & (nbr_ids < len(self.offsets))))
                v_des = v_des + prm.k_form * n_slot * (ref - p)
        else:
            k = leader_index(p, nbr, u)
            if k is None:
                v_des = s.v_ref * u
            else:
                leader = int(nbr_ids[k])
                ff = _clip_norm(nbr_vel[k], s.max_speed)
                v_des = ff + prm.k_tail * (tailgating_reference(nbr[k], u, self.d_ref) - p)

        rel_pts = p - pts
        if len(rel_pts):
            near = np.hypot(rel_pts[:, 0], rel_pts[:, 1]) < self.alert_obstacle
            v_obs = prm.w_obs * _repulsion(_nearest_per_obstacle(rel_pts[near], prm.dbscan_eps), self.alert_obstacle, prm.c_obs)
        else:
            v_obs = np.zeros(2)
        v_col = prm.w_col * _repulsion(p - nbr, self.alert_neighbour, prm.c_col)
        v_des = v_des + v_obs + v_col

        # saturation: acceleration (against the last command), then speed; vertical first
        vz = float(np.clip(prm.k_alt * (s.altitude - pos3[2]), -prm.max_climb, prm.max_climb))
        vz = float(np.clip(vz, -s.max_speed, s.max_speed))
        base = v if self._last_cmd is None else v + _clip_norm(self._last_cmd - v, prm.track_gap)
        step = _clip_norm(np.nan_to_num(v_des - base, nan=0.0, posinf=0.0, neginf=0.0), s.max_accel * dt)
        v_h = _clip_norm(base + step, math.sqrt(max(s.max_speed**2 - vz**2, 0.0)))
        self._last_cmd = v_h
        cmd = np.array([v_h[0], v_h[1], vz])

        steps = prm.horizon_dt * np.arange(1, prm.horizon_steps + 1)
        traj = pos3[None, :] + steps[:, None] * cmd[None, :]
        d_obs = float(np.hypot(rel_pts[:, 0], rel_pts[:, 1]).min()) if len(rel_pts) else -1.0
        d_nbr = float(np.hypot(*(p - nbr).T).min()) if len(nbr) else -1.0
        diag = {
            "width": -1.0 if est is None else est.width,
            "neighbours": float(len(nbr)),
            "leader_id": float(leader),
            "obstacle_points": float(len(pts)),
            "dropped_points": float(dropped_pts),
            "dropped_neighbours": float(dropped_nbrs),
            "min_obstacle_distance": d_obs,
            "min_neighbour_distance": d_nbr,
        }
        return Decision(
            velocity=cmd,
            trajectory=traj,
            trajectory_dt=prm.horizon_dt,
            mode=mode,
            kappa=kappa,
            status="ok",
            solve_time_s=time.perf_counter() - t0,
            diagnostics=diag,
        )

    def _fallback(self, obs: Observation, t0: float, why: str) -> Decision:
        """Own state unusable: ask to hold still (zero velocity) and say why."""
        self._last_cmd = None
        return Decision(
            velocity=np.zeros(3),
            trajectory=np.zeros((0, 3)),
            trajectory_dt=self.params.horizon_dt,
            mode=self.reconf.mode,
            kappa=self.reconf.kappa,
            status=why,
            solve_time_s=time.perf_counter() - t0,
            diagnostics={},
        )
