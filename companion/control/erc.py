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
    BehaviourTuning,
    bounded_command,
    clip_norm,
    hold_decision,
    planned_decision,
    read_surroundings,
    tick_dt,
)
from companion.control.formation import formation_width
from companion.control.reconfiguration import Reconfiguration, ReconfigurationTuning
from companion.control.references import formation_reference, leader_index, tailgating_reference
from companion.control.types import ControllerSetup, Decision, Observation, checked_geometry
from companion.control.width import estimate_width


class ErcParams(ReconfigurationTuning, BehaviourTuning):
    """ERC tuning: the reconfiguration's (gap, mode switch, width) and the shared behaviour tuning, plus the gains."""

    k_form: float = Field(default=0.4, ge=0.0, description="formation gain k_f per neighbour, 1/s")
    k_tail: float = Field(default=1.0, ge=0.0, description="tailgating gain k_t, 1/s")


class ErcController:
    """One drone's ERC. State across ticks: the mode filter and the last tick's time."""

    name = "erc"

    def __init__(self, setup: ControllerSetup, params: ErcParams | None = None) -> None:
        offsets, u_ref = checked_geometry(setup)
        self.setup = setup
        self.params = p = params or ErcParams()
        self.u_ref = u_ref
        self.offsets = offsets
        self.alerts = p.alert_radii(setup.radius)
        self.d_ref = p.gap(setup.radius)
        self.width_params = p.width_params()
        self.reconf = Reconfiguration(setup.radius, formation_width(offsets), p.reconfig_params())
        self._last_t: float | None = None

    # -- the tick ----------------------------------------------------------------------------
    def decide(self, obs: Observation) -> Decision:
        t0 = time.perf_counter()
        s, prm, lead = self.setup, self.params, self.params.lead_time
        see = read_surroundings(obs, s.drone_id, lead, s.max_speed)
        if see is None:
            return hold_decision(t0, "bad-own-state", prm.horizon_dt, self.reconf.mode, self.reconf.kappa)
        dt = tick_dt(self._last_t, obs.t, s.dt)
        self._last_t = obs.t
        p, p_lead, nbr_ids = see.p, see.p_lead, see.nbr_ids

        est = estimate_width(p, see.pts, self.u_ref, s.sensing_range, self.width_params)
        mode, kappa = self.reconf.update(None if est is None else est.width, dt)

        # shape behaviour: formation or tailgating, evaluated where the drone will be in `lead` s
        u = self.u_ref
        leader = -1
        if mode == "formation":
            v_des = s.v_ref * u
            ref = formation_reference(s.drone_id, see.nbr_lead, nbr_ids, self.offsets, u, kappa)
            if ref is not None:
                n_slot = int(np.count_nonzero((nbr_ids >= 0) & (nbr_ids < len(self.offsets))))
                v_des = v_des + clip_norm(prm.k_form * n_slot * (ref - p_lead), prm.form_cap * s.v_ref)
        else:
            k = leader_index(p, see.nbr, u)
            if k is None:
                v_des = s.v_ref * u
            else:
                leader = int(nbr_ids[k])
                ff = (
                    float(np.clip(see.nbr_vel[k] @ u, -s.max_speed, s.max_speed)) * u
                )  # along-track only: lateral jitter must not travel down the file
                v_des = ff + prm.k_tail * (tailgating_reference(see.nbr_lead[k], u, self.d_ref) - p_lead)

        # repulsion from the nearest point of each obstacle and from each neighbour
        v_obs, v_col = see.avoidance(prm, prm.dbscan_eps, self.alerts, lead, s.max_speed)
        v_des = v_des + v_obs + v_col

        # saturation: the change from the measured velocity, then the speed; vertical first
        vz = prm.climb_rate(s.altitude, float(see.pos3[2]), s.max_speed)
        cmd = bounded_command(v_des, see.v, vz, dt, prm.response_time, s.max_speed, s.max_accel)
        diag = see.diagnostics(v_obs, v_col) | {
            "width": -1.0 if est is None else est.width,
            "leader_id": float(leader),
            "d_ref": self.d_ref,
        }
        return planned_decision(t0, see.pos3, cmd, prm, mode, kappa, diag)
