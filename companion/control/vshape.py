"""V-shape: the self-reconfigurable V formation of thesis chapter 2, a behaviour-based baseline.

Each drone sums behaviours (thesis eq. 2.11) into a desired horizontal velocity,
    leader:   v_g + v_r + v_c + v_o,   v_g = v_ref u_ref                        (migration)
    follower: v_f + v_r + v_c + v_o,   v_f = -k_f (p_i - p_d_i) + v_l           (eq. 2.6)
    v_r = sum over j in the same wing of k_r |d_ij - |p_ij||^beta_r sgn(d_ij - |p_ij|) p_ij/|p_ij|  (eq. 2.10)
    v_c = short-range repulsion from every drone (eq. 2.9's role; see below)
    v_o = repulsion from the nearest point of each sensed obstacle               (eqs. 2.7-2.8)
then the change from the measured velocity is cut (u_max) and the speed at v_max, as in ERC.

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
    bounded_command,
    clip_norm,
    closest_approach,
    obstacle_contacts,
    own_state,
    read_neighbours,
    read_points,
    repulsion,
)
from companion.control.formation import offsets_enu
from companion.control.references import formation_reference
from companion.control.types import ControllerSetup, Decision, Observation, checked_geometry
from companion.settings import Strict

_SIDE_TOL = 1e-6  # m: lateral slot offsets closer than this to the leader's are on the centre line


class VshapeParams(Strict):
    """V-shape tuning. Alert radii default to multiples of the drone radius r when None."""

    k_form: float = Field(default=1.0, ge=0.0, description="formation gain k_f, 1/s")
    form_cap: float = Field(default=0.5, ge=0.0, description="formation correction bounded by form_cap * v_ref")
    k_rec: float = Field(default=0.5, ge=0.0, description="in-wing reconfiguration gain k_r")
    beta_rec: float = Field(default=1.0, gt=0.0, le=4.0, description="reconfiguration smoothness beta_r")
    rec_cap: float = Field(default=0.5, ge=0.0, description="reconfiguration push bound, m/s")
    w_obs: float = Field(default=0.4, ge=0.0, description="obstacle repulsion weight")
    c_obs: float = Field(default=0.5, ge=0.0, description="obstacle repulsion strength, m^3/s")
    w_col: float = Field(default=0.5, ge=0.0, description="drone repulsion weight")
    c_col: float = Field(default=2.0, ge=0.0, description="drone repulsion strength, m^3/s")
    alert_obstacle: float | None = Field(default=None, gt=0.0, description="obstacle alert radius, m (3r)")
    alert_neighbour: float | None = Field(default=None, gt=0.0, description="drone alert radius, m (4r)")
    contact_band: float = Field(
        default=0.1, ge=0.0, description="obstacle contact = mean of returns this close to the nearest, m"
    )
    dbscan_eps: float = Field(default=0.4, gt=0.0, description="returns closer than this are one obstacle, m")
    response_time: float = Field(default=0.3, ge=0.0, description="autopilot velocity time constant, s")
    lead_time: float = Field(default=0.4, ge=0.0, le=2.0, description="behaviours act on positions this far ahead, s")
    k_alt: float = Field(default=1.0, ge=0.0, description="altitude P gain, 1/s")
    max_climb: float = Field(default=1.0, gt=0.0, description="|vz| bound, m/s")
    horizon_steps: int = Field(default=15, ge=1, le=200, description="predicted trajectory length")
    horizon_dt: float = Field(default=0.1, gt=0.0, description="predicted trajectory step, s")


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
        p, r = self.params, setup.radius
        self.u_ref = u_ref
        self.offsets = offsets
        self.slots = offsets_enu(offsets, u_ref)
        self.leader = vshape_leader(offsets)
        self.sides = wing_sides(offsets, self.leader)
        self.alert_obstacle = p.alert_obstacle or 3.0 * r
        self.alert_neighbour = p.alert_neighbour or 4.0 * r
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
        s, prm = self.setup, self.params
        state = own_state(obs)
        if state is None:
            return self._fallback(t0, "bad-own-state")
        pos3, vel3 = state
        p, v = pos3[:2], vel3[:2]
        dt = s.dt if self._last_t is None or not 0.0 < obs.t - self._last_t < 1.0 else obs.t - self._last_t
        self._last_t = obs.t
        lead = prm.lead_time
        v_own = clip_norm(v, s.max_speed)
        p_lead = p + lead * v_own

        nbr, nbr_lead, nbr_vel, nbr_ids, dropped_nbrs = read_neighbours(obs, s.drone_id, lead)
        pts, dropped_pts = read_points(obs)
        known = (nbr_ids >= 0) & (nbr_ids < len(self.slots))

        # goal (leader) or formation (follower) behaviour
        migrate = s.v_ref * self.u_ref
        hears_leader = False
        if s.drone_id == self.leader:
            v_des = migrate
        else:
            at = np.flatnonzero(nbr_ids == self.leader)
            if len(at):
                hears_leader = True
                k = int(at[0])
                p_d = nbr_lead[k] + self.slots[s.drone_id] - self.slots[self.leader]
                v_des = clip_norm(nbr_vel[k], s.max_speed)
            else:
                p_d = formation_reference(s.drone_id, nbr_lead[known], nbr_ids[known], self.offsets, self.u_ref, 1.0)
                v_des = migrate
            if p_d is not None:
                v_des = v_des + clip_norm(prm.k_form * (p_d - p_lead), prm.form_cap * s.v_ref)

        # in-wing reconfiguration, collision avoidance (every drone), obstacle avoidance
        v_rec = self._reconfiguration(p_lead, nbr_lead, nbr_ids)
        v_col = prm.w_col * repulsion(closest_approach(p - nbr, v_own - nbr_vel, lead), self.alert_neighbour, prm.c_col)
        rel_pts = p - pts
        dist_pts = np.hypot(rel_pts[:, 0], rel_pts[:, 1])
        near = dist_pts < self.alert_obstacle + lead * s.max_speed
        away = closest_approach(rel_pts[near], np.broadcast_to(v_own, (int(near.sum()), 2)), lead)
        contacts = obstacle_contacts(pts[near], away, prm.dbscan_eps, prm.contact_band)
        v_obs = prm.w_obs * repulsion(contacts, self.alert_obstacle, prm.c_obs)
        v_des = v_des + v_rec + v_col + v_obs

        bound = min(prm.max_climb, s.max_speed)
        vz = float(np.clip(prm.k_alt * (s.altitude - float(pos3[2])), -bound, bound))
        cmd = bounded_command(v_des, v, vz, dt, prm.response_time, s.max_speed, s.max_accel)

        steps = prm.horizon_dt * np.arange(1, prm.horizon_steps + 1)
        traj = pos3[None, :] + steps[:, None] * cmd[None, :]
        diag = {
            "neighbours": float(len(nbr)),
            "leader_id": float(self.leader),
            "hears_leader": float(hears_leader),
            "obstacle_points": float(len(pts)),
            "dropped_points": float(dropped_pts),
            "dropped_neighbours": float(dropped_nbrs),
            "min_obstacle_distance": float(dist_pts.min()) if len(pts) else -1.0,
            "min_neighbour_distance": float(np.hypot(*(p - nbr).T).min()) if len(nbr) else -1.0,
            "obstacle_push": float(np.hypot(*v_obs)),
            "neighbour_push": float(np.hypot(*v_col)),
            "reconfiguration_push": float(np.hypot(*v_rec)),
        }
        return Decision(
            velocity=cmd,
            trajectory=traj,
            trajectory_dt=prm.horizon_dt,
            mode="formation",
            kappa=1.0,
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
            mode="formation",
            kappa=1.0,
            status=why,
            solve_time_s=time.perf_counter() - t0,
            diagnostics={},
        )
