"""ERC: event-based reconfiguration control (thesis chapter 3), a potential-field baseline.

Chapter 3 item by item -> code. [lost] marks what the extracted thesis text lost; the
form then comes from chapter 4 or the authors' code (duynamrcv/erc), as said.
- Migration v_m = v_ref u_ref (section 3.3.1), in both modes -> `decide`.
- Formation, eq. 3.7: v_f = k_f sum_j (p_j - p_i - kappa (delta_j - delta_i)) over the neighbours
  heard -> `_formation`, as k_f n_i (p*_i - p_i) with p*_i = `formation_reference`.
- Leader l_i = argmin {p~_ij >= 0}, p~_ij = <p_j - p_i, u_ref> -> `references.leader_index`.
- Tailgating [lost: only "follow the leader at d_ref > 2r with gain k_t" survives; the authors'
  code: k_t (p_l - p_i - d_ref v_l/|v_l| + v_l)] -> `_tailgating`:
  v_t = k_t (p_l - d_ref u_ref - p_i) + (<v_l, u_ref> - v_ref) u_ref (catch-up bounded, below);
  the leader of the file: v_t = 0.
- Repulsion, eqs. 3.11-3.12: v_c = k_i sum_j v_ij, v_o = k_o sum_{o in M_i} v_io, M_i the nearest
  point of each obstacle [the profiles are lost; the authors': c (1/d - 1/r_a)/d^2 along p_ij/|p_ij|
  within r_a] -> `behaviours.Surroundings.avoidance`.
- Mode sum, eq. 3.15: formation v_f + v_m + v_c + v_o, tailgating v_t + v_m + v_c + v_o -> `decide`.
- Width, eq. 3.16: w_e = |(o_r - o_l) x u_ref|, the nearest points left and right ahead
  -> `width.estimate_width` (DBSCAN sides, as chapter 4's Algorithm 3).
- Events and kappa [eq. 3.17 lost; chapter 4's eq. 4.22 and the authors' code]: kappa = 1 at
  w_e >= w_f + 2r, (w_e - 2r)/w_f down to lambda r, tailgating at or below; no width: the full
  formation again -> `reconfiguration.Reconfiguration` (lambda 12 at r 0.2 switches at 2.4 m, as
  the authors' 8 at r 0.3).
- Saturation, eq. 3.18: u = u~ min(|u~|, u_max)/|u~|, u~(k+1) = (v~(k+1) - v~(k))/tau, then the
  speed at v_max [damaged: which velocity v~(k) is, and the step between; read as the authors'
  code does: from the current velocity, v(k) + u tau cut at v_max] -> `behaviours.bounded_command`.
- Constraints: r_a <= r_s (section 3.2) and d_ref > 2r (3.3.1): a ValueError otherwise.
- Parameters (section 3.4.1): r_a = 3r, d_ref = 1 m (5r here), tau = 0.1 s; the gains
  {k_f, k_t, k_i, k_o} came from an evolutionary search the thesis does not print.
- V-wing reconfiguration is chapter 2's (`vshape.py`): ERC flies a V as the slots of shape "v".

Where we deviate, and why: the same behaviours must fly a lagging autopilot at 10 Hz with
0.1-0.2 s of link latency (the authors' plant is ideal, at 20 Hz).
- Lead: behaviours act on where things will be in lead_time (0.4 s; the response's full 0.82 s
  latency took the V-shape's open-field error from 0.075 to 0.142 m, seed 2): formation and
  tailgating errors use p + lead v and the neighbours' shared predictions; repulsion uses the
  closest approach within lead_time. Without it the steep repulsion bounced drones off the 1 m
  passage walls.
- Softer repulsion (k_o 0.4, k_i 0.5; the authors' 8): their profile is ~170 /s stiff in the
  middle of a 1 m passage, far past what a 10 Hz loop holds; ours is ~9 /s there and still
  > 3 m/s at 0.1 m from contact. Drone alert radius 4r, not the chapter's 3r: 3r (seeds 1-10,
  lagged plant) kept 10/10 but brought the closest pair from 0.71 to 0.58 m in both passages
  and the open-field acceleration cost from 17 to 23, for 0.01-0.02 m less formation error.
- One contact per obstacle: the returns grouped with DBSCAN, the mean of those near the
  closest, where the authors take the nearest point of each known polygon; summing returns
  would scale the push with the beam count, the bare nearest return hops under range noise.
- Tailgating: the reference is chapter 4's p_l - d_ref u_ref (the leader's heading is noise
  under lag and undefined at rest); the velocity term is the leader's along-track speed
  relative to the migration, so the gap settles at d_ref whatever the leader's speed (the
  authors' sum settles at d_ref - v_ref/k_t, zero with their numbers) and lateral jitter does
  not travel down the file. d_ref = 5r, clear of the drone alert radius.
- In single file the catch-up is bounded like the formation pull: along the track v_t adds
  at most form_cap * v_ref to the leader's speed (braking is not bounded). A follower metres
  behind otherwise asks for v_max along the track, the speed cut leaves its lining up a sliver,
  and it meets the choke's corner off the file's line (passage 2, seed 4, SIL latency: contact).
- The leader is strictly ahead (p~ > 0): two drones abreast would take each other.
- The formation pull is bounded by form_cap * v_ref (0.5): a drone out of the passage first
  slows to wait for the others instead of flying back into the file; k_f 0.4 per neighbour
  (the authors' 1 oscillates with the lag).
- Events are filtered (`reconfiguration.py`): single file is left only after 0.5 s above
  lambda r + 0.4 m, kappa grows at no more than 0.5 /s.
- The acceleration cut is over max(tau, lag), not tau: the autopilot follows the command as a
  first-order lag (`ControllerSetup.response.lag`, 0.67 s with PX4's defaults once the core has
  shaped it), so a step of u_max lag starts the vehicle at u_max; cut at u_max tau from a lagging
  measured velocity it gets a fraction of that (passage 2, seeds 1-10, a 0.3 s lag: 7/10, three
  wall contacts). A fixed 0.3 s on the 0.67 s response left the vehicle 0.9 m/s^2 and the single
  file's gaps 0.13-0.21 m off d_ref over seeds 1-5 (0.10-0.18 m with the lag). The speed is cut
  after the climb rate.
Altitude is held with a bounded P term; yaw is not an output (DESIGN.md section 2).
"""

from __future__ import annotations

import time

import numpy as np
from pydantic import Field

from companion.control.behaviours import (
    BehaviourTuning,
    Surroundings,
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
        self.alerts = p.alert_radii(setup.radius, setup.sensing_range)
        self.d_ref = p.gap(setup.radius)
        if not self.d_ref > 2.0 * setup.radius:
            raise ValueError(f"d_ref {self.d_ref} m must exceed 2r = {2.0 * setup.radius} m: the file would touch")
        self.width_params = p.width_params()
        self.reconf = Reconfiguration(setup.radius, formation_width(offsets), p.reconfig_params())
        self._last_t: float | None = None

    def _formation(self, see: Surroundings, kappa: float) -> np.ndarray:
        """Eq. 3.7 at the lead, bounded by form_cap * v_ref; zero without a neighbour that has a slot."""
        s, prm = self.setup, self.params
        ref = formation_reference(s.drone_id, see.nbr_lead, see.nbr_ids, self.offsets, self.u_ref, kappa)
        if ref is None:
            return np.zeros(2)
        n_slot = int(np.count_nonzero((see.nbr_ids >= 0) & (see.nbr_ids < len(self.offsets))))
        return clip_norm(prm.k_form * n_slot * (ref - see.p_lead), prm.form_cap * s.v_ref)

    def _tailgating(self, see: Surroundings) -> tuple[np.ndarray, int]:
        """v_t behind the nearest drone ahead, and its id; (0, -1) for the drone that leads the file.

        Lining up on the leader's track keeps the full gain; closing the gap adds at most
        form_cap * v_ref to the leader's speed; opening it (braking) is not bounded.
        """
        s, u = self.setup, self.u_ref
        k = leader_index(see.p, see.nbr, u)
        if k is None:
            return np.zeros(2), -1
        speed = float(np.clip(see.nbr_vel[k] @ u, -s.max_speed, s.max_speed))
        pull = self.params.k_tail * (tailgating_reference(see.nbr_lead[k], u, self.d_ref) - see.p_lead)
        catch_up = min(float(pull @ u), self.params.form_cap * s.v_ref)  # braking is not bounded
        return pull - (pull @ u) * u + (catch_up + speed - s.v_ref) * u, int(see.nbr_ids[k])

    # -- the tick ----------------------------------------------------------------------------
    def decide(self, obs: Observation) -> Decision:
        t0 = time.perf_counter()
        s, prm, lead = self.setup, self.params, self.params.lead_time
        see = read_surroundings(obs, s.drone_id, lead, s.max_speed)
        if see is None:
            return hold_decision(t0, "bad-own-state", prm.horizon_dt, self.reconf.mode, self.reconf.kappa)
        dt = tick_dt(self._last_t, obs.t, s.dt)
        self._last_t = obs.t

        est = estimate_width(see.p, see.pts, self.u_ref, s.sensing_range, self.width_params)
        mode, kappa = self.reconf.update(None if est is None else est.width, dt)
        if mode == "formation":
            v_shape, leader = self._formation(see, kappa), -1
        else:
            v_shape, leader = self._tailgating(see)
        v_obs, v_col = see.avoidance(prm, prm.dbscan_eps, self.alerts, lead, s.max_speed)
        v_des = s.v_ref * self.u_ref + v_shape + v_col + v_obs  # eq. 3.15

        vz = prm.climb_rate(s.altitude, float(see.pos3[2]), s.max_speed)
        cmd = bounded_command(v_des, see.v, vz, dt, prm.lag(s.response), s.max_speed, s.max_accel)
        diag = see.diagnostics(v_obs, v_col) | {
            "width": -1.0 if est is None else est.width,
            "leader_id": float(leader),
            "d_ref": self.d_ref,
            "shape_push": float(np.hypot(*v_shape)),
        }
        return planned_decision(t0, see.pos3, cmd, prm, mode, kappa, diag)
