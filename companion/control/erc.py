"""ERC: event-based reconfiguration control (thesis chapter 3), a potential-field baseline.

Each tick the desired horizontal velocity is a sum of behaviours,
    formation mode:  v_ref u_ref + k_f sum_j (p_j - p_i - kappa (delta_j - delta_i)) + v_obs + v_col
    tailgating mode: <v_leader, u_ref> u_ref + k_t (p_leader - d_ref u_ref - p_i) + v_obs + v_col
                     (the drone that leads the file: v_ref u_ref + v_obs + v_col)
then the change from the measured velocity is cut (u_max) and the speed at v_max.
Repulsion from each obstacle and each neighbour within its alert radius r_a has
magnitude c (1/d - 1/r_a) / d^2, away from it. Mode and kappa come from the passage
width (`width.py`) through the filtered law in `reconfiguration.py`.

Where we differ from the authors' code (ideal plant at 20 Hz), and why: the same
behaviours must fly a lagging autopilot at 10 Hz with 0.1-0.2 s of link latency.
- Lead: behaviours act on where things will be in lead_time (0.4 s ~ autopilot
  response + latency): formation and tailgating errors use p + lead v and the
  neighbours' shared predictions; repulsion uses the closest approach within
  lead_time. Without it the steep repulsion bounced drones off the 1 m passage walls.
- Softer repulsion (w_obs 0.4, w_col 0.5 instead of 8): the authors' profile is ~170 /s
  stiff in the middle of a 1 m passage, far past what a 10 Hz loop can hold; ours is
  ~9 /s there and still > 3 m/s at 0.1 m from contact. Neighbour alert radius 4r.
- One contact per obstacle (returns grouped with DBSCAN, the mean of those near the
  closest one), like the authors' nearest point per polygon: summing every return
  would scale the push with the beam count, and the bare nearest return hops between
  beams under range noise.
- Tailgating feeds the leader's along-track velocity forward *instead of* adding
  migration (the authors add both, putting the steady gap at d_ref - v_ref/k_t, zero
  with their numbers); d_ref = 5r, clear of the neighbour alert radius.
- The formation pull is bounded by form_cap * v_ref (0.5): a drone out of the passage
  first slows to wait for the others instead of flying back into the file, which
  would block it; the gain is per neighbour (k_f 0.4; the authors' 1 times 4
  neighbours oscillates with the lag).
- The acceleration cut bounds the command's distance from the measured velocity by
  u_max * max(dt, response_time): the autopilot closes that gap in about
  response_time, so the vehicle accelerates at up to u_max without the command
  winding up when it lags.
Altitude is held with a bounded P term; yaw is not an output (DESIGN.md section 2).
"""

from __future__ import annotations

import time

import numpy as np
from pydantic import Field

from companion.control.behaviours import (
    bounded_command,
    clip_norm,
    closest_approach,
    obstacle_contacts,
    read_neighbours,
    read_points,
    repulsion,
)
from companion.control.formation import formation_width
from companion.control.reconfiguration import Reconfiguration, ReconfigurationTuning
from companion.control.references import formation_reference, leader_index, tailgating_reference
from companion.control.types import ControllerSetup, Decision, Observation, checked_geometry
from companion.control.width import estimate_width


class ErcParams(ReconfigurationTuning):
    """ERC tuning. Distances default to multiples of the drone radius r when None."""

    k_form: float = Field(default=0.4, ge=0.0, description="formation gain per neighbour, 1/s")
    k_tail: float = Field(default=1.0, ge=0.0, description="tailgating gain, 1/s")
    w_obs: float = Field(default=0.4, ge=0.0, description="obstacle repulsion weight (authors: 8)")
    c_obs: float = Field(default=0.5, ge=0.0, description="obstacle repulsion strength, m^3/s")
    w_col: float = Field(default=0.5, ge=0.0, description="neighbour repulsion weight (authors: 8)")
    c_col: float = Field(default=2.0, ge=0.0, description="neighbour repulsion strength, m^3/s")
    alert_obstacle: float | None = Field(default=None, gt=0.0, description="obstacle alert radius, m (3r)")
    alert_neighbour: float | None = Field(default=None, gt=0.0, description="neighbour alert radius, m (4r)")
    contact_band: float = Field(
        default=0.1, ge=0.0, description="obstacle contact = mean of returns this close to the nearest, m"
    )
    response_time: float = Field(default=0.3, ge=0.0, description="autopilot velocity time constant, s")
    lead_time: float = Field(default=0.4, ge=0.0, le=2.0, description="behaviours act on positions this far ahead, s")
    form_cap: float = Field(default=0.5, ge=0.0, description="formation pull bounded by form_cap * v_ref")
    horizon_steps: int = Field(default=15, ge=1, le=200, description="predicted trajectory length")
    horizon_dt: float = Field(default=0.1, gt=0.0, description="predicted trajectory step, s")


class ErcController:
    """One drone's ERC. State across ticks: the mode filter and the last command."""

    name = "erc"

    def __init__(self, setup: ControllerSetup, params: ErcParams | None = None) -> None:
        offsets, u_ref = checked_geometry(setup)
        self.setup = setup
        self.params = params or ErcParams()
        p, r = self.params, setup.radius
        self.u_ref = u_ref
        self.offsets = offsets
        self.alert_obstacle = p.alert_obstacle or 3.0 * r
        self.alert_neighbour = p.alert_neighbour or 4.0 * r
        self.d_ref = p.gap(r)
        self.width_params = p.width_params()
        self.reconf = Reconfiguration(r, formation_width(offsets), p.reconfig_params())
        self._last_t: float | None = None

    # -- the tick ----------------------------------------------------------------------------
    def decide(self, obs: Observation) -> Decision:
        t0 = time.perf_counter()
        s, prm = self.setup, self.params
        pos3 = np.asarray(obs.position, dtype=float).reshape(-1)[:3]
        vel3 = np.asarray(obs.velocity, dtype=float).reshape(-1)[:3]
        if len(pos3) < 3 or len(vel3) < 3 or not (np.all(np.isfinite(pos3)) and np.all(np.isfinite(vel3))):
            return self._fallback(t0, "bad-own-state")
        p, v = pos3[:2], vel3[:2]
        dt = s.dt if self._last_t is None or not 0.0 < obs.t - self._last_t < 1.0 else obs.t - self._last_t
        self._last_t = obs.t
        lead = prm.lead_time
        p_lead = p + lead * clip_norm(v, s.max_speed)

        nbr, nbr_lead, nbr_vel, nbr_ids, dropped_nbrs = read_neighbours(obs, s.drone_id, lead)
        pts, dropped_pts = read_points(obs)

        est = estimate_width(p, pts, self.u_ref, s.sensing_range, self.width_params)
        mode, kappa = self.reconf.update(None if est is None else est.width, dt)

        # shape behaviour: formation or tailgating, evaluated where the drone will be in `lead` s
        u = self.u_ref
        leader = -1
        if mode == "formation":
            v_des = s.v_ref * u
            ref = formation_reference(s.drone_id, nbr_lead, nbr_ids, self.offsets, u, kappa)
            if ref is not None:
                n_slot = int(np.count_nonzero((nbr_ids >= 0) & (nbr_ids < len(self.offsets))))
                v_des = v_des + clip_norm(prm.k_form * n_slot * (ref - p_lead), prm.form_cap * s.v_ref)
        else:
            k = leader_index(p, nbr, u)
            if k is None:
                v_des = s.v_ref * u
            else:
                leader = int(nbr_ids[k])
                ff = (
                    float(np.clip(nbr_vel[k] @ u, -s.max_speed, s.max_speed)) * u
                )  # along-track only: lateral jitter must not travel down the file
                v_des = ff + prm.k_tail * (tailgating_reference(nbr_lead[k], u, self.d_ref) - p_lead)

        # repulsion from the nearest point of each obstacle and from each neighbour
        rel_pts = p - pts
        dist_pts = np.hypot(rel_pts[:, 0], rel_pts[:, 1])
        near = dist_pts < self.alert_obstacle + lead * s.max_speed
        v_own = clip_norm(v, s.max_speed)
        away = closest_approach(rel_pts[near], np.broadcast_to(v_own, (int(near.sum()), 2)), lead)
        contacts = obstacle_contacts(pts[near], away, prm.dbscan_eps, prm.contact_band)
        v_obs = prm.w_obs * repulsion(contacts, self.alert_obstacle, prm.c_obs)
        nbr_motion = nbr_vel
        v_col = prm.w_col * repulsion(
            closest_approach(p - nbr, v_own - nbr_motion, lead), self.alert_neighbour, prm.c_col
        )
        v_des = v_des + v_obs + v_col

        # saturation: the change from the measured velocity, then the speed; vertical first
        vz = prm.climb_rate(s.altitude, float(pos3[2]), s.max_speed)
        cmd = bounded_command(v_des, v, vz, dt, prm.response_time, s.max_speed, s.max_accel)

        steps = prm.horizon_dt * np.arange(1, prm.horizon_steps + 1)
        traj = pos3[None, :] + steps[:, None] * cmd[None, :]
        diag = {
            "width": -1.0 if est is None else est.width,
            "neighbours": float(len(nbr)),
            "leader_id": float(leader),
            "d_ref": self.d_ref,
            "obstacle_points": float(len(pts)),
            "dropped_points": float(dropped_pts),
            "dropped_neighbours": float(dropped_nbrs),
            "min_obstacle_distance": float(dist_pts.min()) if len(pts) else -1.0,
            "min_neighbour_distance": float(np.hypot(*(p - nbr).T).min()) if len(nbr) else -1.0,
            "obstacle_push": float(np.hypot(*v_obs)),
            "neighbour_push": float(np.hypot(*v_col)),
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

    def _fallback(self, t0: float, why: str) -> Decision:
        """Own state unusable: ask to hold still (zero velocity) and say why."""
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
