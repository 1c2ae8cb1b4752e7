"""V-shape: the self-reconfigurable V formation of thesis chapter 2, a behaviour-based baseline.

Each drone sums behaviours (thesis eq. 2.11) into a desired horizontal velocity,
    leader:   v_g + v_r + v_c + v_o,   v_g = v_ref u_ref                        (migration)
    follower: v_f + v_r + v_c + v_o,   v_f = -k_f (p_i - p_d_i) + v_l           (eq. 2.6)
    v_r = sum over j in the same wing of k_r |d_ij - |p_ij||^beta_r sgn(d_ij - |p_ij|) p_ij/|p_ij|  (eq. 2.10)
    v_c = short-range repulsion from every drone (eq. 2.9's role; see below)
    v_o = repulsion from the nearest point of each sensed obstacle               (eqs. 2.7-2.8)
then the change from the measured velocity is cut (u_max over the autopilot's lag) and the speed at
v_max, as in ERC.

The V comes from the swarm's slots, so any shape flies (with shape "v" it is the
thesis' V): p_d_i = p_l + (delta_i - delta_l) in ENU, d_ij = |delta_i - delta_j|.
The leader is the frontmost slot (ties: nearest the centre line, then the lower id),
the thesis' l = ceil(n/2) of its own numbering; every drone computes it from the slots,
so there is nothing to negotiate. A wing is the set of drones on one side of the
leader (sign of the lateral slot offset from the leader's; the drones right behind it
form a third, centre, wing); the leader belongs to every wing.

Where we differ from the thesis (single integrator at 50 Hz, a goal point), and why:
- Our missions have a direction, not a goal point: the leader migrates at v_ref u_ref
  instead of -k_g (p_l - p_g).
- A follower that does not hear the leader tracks the mean of the slots it hears,
  p_d = mean_j (p_j + delta_i - delta_j), with v_ref u_ref as feed-forward (it hears
  nobody: v_ref u_ref alone). Losing one message must not stop a drone.
- Behaviours act on where things will be in lead_time (the ERC reasoning: a lagging
  autopilot at 10 Hz with link latency), the formation correction is bounded by
  form_cap * v_ref and the reconfiguration push by rec_cap, so a far-off start or a
  squeezed wing cannot ask for more than the vehicle gives.
- Obstacle and drone repulsion use the shared ERC profile c (1/d - 1/r_a)/d^2 with
  the closest approach within lead_time (`behaviours.py`) instead of the thesis'
  exponentials: the exponential of eq. 2.9 reaches to the sensing radius and biases a
  formed V (left and right drones of a row 1.07 m apart push each other), and neither
  form holds a 10 Hz lagged loop off a wall with the thesis' stiffness. The profile is
  zero beyond its alert radius (4r, under any slot distance), so a formed V is not
  disturbed.
- The drone repulsion acts on every pair, not only across wings: the thesis leaves
  in-wing separation to the spring of eq. 2.10, which pushes at most k_r d_ij and let
  drones of one wing touch while forming up from a random start (open field, seeds 1
  and 2, minimum separation 0.36 and 0.27 m < 2r; with it 0.66 and 0.68 m).
- No goal-distance stop and no wing-angle parameter alpha: the slots carry both.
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
from companion.control.formation import offsets_enu
from companion.control.references import formation_reference
from companion.control.types import ControllerSetup, Decision, Observation, checked_geometry

_SIDE_TOL = 1e-6  # m: lateral slot offsets closer than this to the leader's are on the centre line


class VshapeParams(BehaviourTuning):
    """V-shape tuning: the shared behaviour tuning (repulsion, lead, caps, altitude) plus the formation and wing gains."""

    k_form: float = Field(default=1.0, ge=0.0, description="formation gain k_f, 1/s")
    k_rec: float = Field(default=0.5, ge=0.0, description="in-wing reconfiguration gain k_r")
    beta_rec: float = Field(default=1.0, gt=0.0, le=4.0, description="reconfiguration smoothness beta_r")
    rec_cap: float = Field(default=0.5, ge=0.0, description="reconfiguration push bound, m/s")
    dbscan_eps: float = Field(default=0.4, gt=0.0, description="returns closer than this are one obstacle, m")


def vshape_leader(offsets: np.ndarray) -> int:
    """The leader's id: the frontmost slot, ties to the one nearest the centre line, then the lower id."""
    fwd, left = offsets[:, 0], offsets[:, 1]
    front = np.flatnonzero(fwd >= fwd.max() - _SIDE_TOL)
    return int(front[np.argmin(np.abs(left[front] - left.mean()))])


def wing_sides(offsets: np.ndarray, leader: int) -> np.ndarray:
    """(n,) -1 right wing, +1 left wing, 0 on the leader's line (the leader itself included)."""
    dl = offsets[:, 1] - offsets[leader, 1]
    return np.where(dl > _SIDE_TOL, 1, np.where(dl < -_SIDE_TOL, -1, 0))


class VshapeController:
    """One drone's V-shape controller. State across ticks: the last tick's time (for dt)."""

    name = "vshape"

    def __init__(self, setup: ControllerSetup, params: VshapeParams | None = None) -> None:
        offsets, u_ref = checked_geometry(setup)
        self.setup = setup
        self.params = params or VshapeParams()
        self.u_ref = u_ref
        self.offsets = offsets
        self.slots = offsets_enu(offsets, u_ref)
        self.leader = vshape_leader(offsets)
        self.sides = wing_sides(offsets, self.leader)
        self.alerts = self.params.alert_radii(setup.radius, setup.sensing_range)
        self._last_t: float | None = None

    def same_wing(self, j: int) -> bool:
        """Whether drone j shares a wing with this drone (the leader shares every wing)."""
        i = self.setup.drone_id
        return i == self.leader or j == self.leader or self.sides[i] == self.sides[j]

    def _reconfiguration(self, p_lead: np.ndarray, nbr_lead: np.ndarray, nbr_ids: np.ndarray) -> np.ndarray:
        """Eq. 2.10 over the same-wing neighbours within sensing range: a spring on the slot distance, bounded by rec_cap."""
        prm, i = self.params, self.setup.drone_id
        out = np.zeros(2)
        for q, j in zip(nbr_lead, nbr_ids, strict=True):
            if not (0 <= j < len(self.slots)) or j == i or not self.same_wing(int(j)):
                continue
            rel = p_lead - q
            dist = float(np.hypot(*rel))
            if not 1e-6 < dist <= self.setup.sensing_range:  # the thesis' behaviours act within r_s
                continue
            err = float(np.hypot(*(self.slots[i] - self.slots[j]))) - dist  # > 0: too close, push apart
            out += prm.k_rec * abs(err) ** prm.beta_rec * np.sign(err) * rel / dist
        return clip_norm(out, prm.rec_cap)

    def decide(self, obs: Observation) -> Decision:
        t0 = time.perf_counter()
        s, prm, lead = self.setup, self.params, self.params.lead_time
        see = read_surroundings(obs, s.drone_id, lead, s.max_speed)
        if see is None:
            return hold_decision(t0, "bad-own-state", prm.horizon_dt, "formation", 1.0)
        dt = tick_dt(self._last_t, obs.t, s.dt)
        self._last_t = obs.t
        known = (see.nbr_ids >= 0) & (see.nbr_ids < len(self.slots))

        # goal (leader) or formation (follower) behaviour
        migrate = s.v_ref * self.u_ref
        hears_leader = False
        if s.drone_id == self.leader:
            v_des = migrate
        else:
            at = np.flatnonzero(see.nbr_ids == self.leader)
            if len(at):
                hears_leader = True
                k = int(at[0])
                p_d = see.nbr_lead[k] + self.slots[s.drone_id] - self.slots[self.leader]
                v_des = clip_norm(see.nbr_vel[k], s.max_speed)
            else:
                p_d = formation_reference(
                    s.drone_id, see.nbr_lead[known], see.nbr_ids[known], self.offsets, self.u_ref, 1.0
                )
                v_des = migrate
            if p_d is not None:
                v_des = v_des + clip_norm(prm.k_form * (p_d - see.p_lead), prm.form_cap * s.v_ref)

        # in-wing reconfiguration, collision avoidance (every drone), obstacle avoidance
        v_rec = self._reconfiguration(see.p_lead, see.nbr_lead, see.nbr_ids)
        v_obs, v_col = see.avoidance(prm, prm.dbscan_eps, self.alerts, lead, s.max_speed)
        v_des = v_des + v_rec + v_col + v_obs

        vz = prm.climb_rate(s.altitude, float(see.pos3[2]), s.max_speed)
        cmd = bounded_command(v_des, see.v, vz, dt, prm.lag(s.response), s.max_speed, s.max_accel)
        diag = see.diagnostics(v_obs, v_col) | {
            "leader_id": float(self.leader),
            "hears_leader": float(hears_leader),
            "reconfiguration_push": float(np.hypot(*v_rec)),
        }
        return planned_decision(t0, see.pos3, cmd, prm, "formation", 1.0, diag)
