"""Potential-field pieces the behaviour-based controllers (ERC, V-shape) share.

Reading an Observation defensively (garbage neighbours and points dropped and
counted), the repulsion profile with its lag compensation, one contact per
obstacle, the command bounds (acceleration cut from the measured velocity, then
the speed), the constant-velocity Decision they publish, and their tuning. The
altitude hold (`AltitudeHold`) is PRC's too. Pure numpy, no state.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from pydantic import Field

from companion.control.prediction import read_paths
from companion.control.response import VelocityResponse
from companion.control.types import Decision, Mode, Observation
from companion.settings import Strict

MIN_DIST = 0.05  # m: repulsion is evaluated no closer than this, so it stays finite


def clip_norm(v: np.ndarray, limit: float) -> np.ndarray:
    n = float(np.hypot(*v))
    return v * (limit / n) if n > limit else v


def closest_approach(rel: np.ndarray, rel_vel: np.ndarray, horizon: float) -> np.ndarray:
    """(k, 2) away-vectors at the closest approach within `horizon` s, moving at rel_vel (constant).

    rel = p_i - q (from the item to the drone), rel_vel = d(rel)/dt. Approaching an
    item pushes as if already at the closest point ahead: the damping a lagging
    autopilot needs. Moving past or away pushes as now. A path through the item keeps
    the current direction, so the push never turns around.
    """
    if len(rel) == 0:
        return rel
    vv = (rel_vel * rel_vel).sum(axis=1)
    tau = np.clip(-(rel * rel_vel).sum(axis=1) / np.maximum(vv, 1e-12), 0.0, horizon)
    out = rel + tau[:, None] * rel_vel
    through = np.hypot(out[:, 0], out[:, 1]) < 1e-6
    out[through] = rel[through] / np.maximum(np.hypot(rel[through, 0], rel[through, 1]), 1e-9)[:, None] * 1e-6
    return out


def repulsion(rel: np.ndarray, alert: float, strength: float) -> np.ndarray:
    """Sum of c (1/d - 1/r_a)/d^2 along rel/d over the (k, 2) away-vectors rel closer than r_a."""
    if len(rel) == 0 or strength == 0.0:
        return np.zeros(2)
    d = np.hypot(rel[:, 0], rel[:, 1])
    near = d < alert
    if not near.any():
        return np.zeros(2)
    rel, d = rel[near], d[near]
    unit = rel / np.maximum(d, 1e-9)[:, None]
    dc = np.maximum(d, MIN_DIST)
    mag = strength * (1.0 / dc - 1.0 / alert) / dc**2
    return (mag[:, None] * unit).sum(axis=0)


def single_linkage(points: np.ndarray, eps: float) -> np.ndarray:
    """(k,) group of each of the (k, 2) points: the lowest index among those linked to it by hops of <= eps.

    The groups of DBSCAN with min_samples 1, in the same order, at a tenth of its cost (sklearn
    spends most of a call validating its input): labels propagate as the minimum over each
    point's neighbours, with pointer jumping, until they settle.
    """
    near = np.hypot(points[:, None, 0] - points[None, :, 0], points[:, None, 1] - points[None, :, 1]) <= eps
    labels = np.arange(len(points))
    while True:
        hop = np.where(near, labels, len(points)).min(axis=1)
        hop = hop[hop]
        if np.array_equal(hop, labels):
            return labels
        labels = hop


def obstacle_contacts(points: np.ndarray, away: np.ndarray, eps: float, band: float) -> np.ndarray:
    """One away-vector per obstacle: `away` (k, 2) are the per-point away-vectors of `points` (k, 2).

    Points are grouped single-linkage at eps (so a lone return still counts). The contact
    is the mean of the group's vectors within `band` of its shortest: on a wall that is the
    perpendicular foot. The bare nearest return hops between beams under range noise,
    swinging the push by tens of degrees.
    """
    if len(points) <= 1:
        return away
    labels = single_linkage(points, eps)
    d = np.hypot(away[:, 0], away[:, 1])
    out = []
    for lab in np.unique(labels):
        members = labels == lab
        dm = d[members]
        out.append(away[members][dm <= dm.min() + band].mean(axis=0))
    return np.array(out)


def read_neighbours(
    obs: Observation, own_id: int, lead: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
    """Neighbours' (m, 2) positions at obs.t and at obs.t + lead, (m, 2) velocities, (m,) ids; how many were
    dropped (`prediction.read_paths`, or a velocity that is not three finite numbers)."""
    others = [nb for nb in obs.neighbours if nb.drone_id != own_id]
    at, keep, dropped = read_paths(others, np.array([obs.t, obs.t + lead]))
    vel = np.full((len(others), 3), np.nan)
    for i in np.flatnonzero(keep):
        try:
            vel[i] = np.asarray(others[i].velocity, dtype=float).reshape(3)
        except (ValueError, TypeError):
            pass
    bad = keep & ~np.isfinite(vel).all(axis=1)
    dropped += int(bad.sum())
    keep &= ~bad
    if not keep.any():
        empty = np.zeros((0, 2))
        return empty, empty, empty, np.zeros(0, dtype=int), dropped
    ids = np.array([others[i].drone_id for i in np.flatnonzero(keep)], dtype=int)
    return at[keep, 0, :2], at[keep, 1, :2], vel[keep, :2], ids, dropped


def read_points(obs: Observation) -> tuple[np.ndarray, int]:
    """The finite (k, 2) obstacle points and how many were dropped (-1: the array itself was unusable)."""
    try:
        pts = np.asarray(obs.obstacle_points, dtype=float).reshape(-1, 2)
    except (ValueError, TypeError):
        return np.zeros((0, 2)), -1
    ok = np.all(np.isfinite(pts), axis=1)
    return pts[ok], int(len(pts) - ok.sum())


def bounded_command(
    v_des: np.ndarray, v: np.ndarray, vz: float, dt: float, response_time: float, max_speed: float, max_accel: float
) -> np.ndarray:
    """(3,) command: the horizontal change from the measured velocity v cut to max_accel * max(dt, response_time),
    then the speed to what max_speed leaves beside the (already bounded) climb rate vz."""
    step = np.nan_to_num(v_des - v, nan=0.0, posinf=0.0, neginf=0.0)
    step = clip_norm(step, max_accel * max(dt, response_time))
    v_h = clip_norm(v + step, math.sqrt(max(max_speed**2 - vz**2, 0.0)))
    return np.array([v_h[0], v_h[1], vz])


def own_state(obs: Observation) -> tuple[np.ndarray, np.ndarray] | None:
    """(3,) position and velocity, or None when either is short or not finite."""
    pos3 = np.asarray(obs.position, dtype=float).reshape(-1)[:3]
    vel3 = np.asarray(obs.velocity, dtype=float).reshape(-1)[:3]
    if len(pos3) < 3 or len(vel3) < 3 or not (np.all(np.isfinite(pos3)) and np.all(np.isfinite(vel3))):
        return None
    return pos3, vel3


def tick_dt(last_t: float | None, t: float, nominal: float) -> float:
    """Seconds since the last tick; the nominal period on the first tick or after a gap of 1 s or more."""
    return nominal if last_t is None or not 0.0 < t - last_t < 1.0 else t - last_t


class AltitudeHold(Strict):
    """Every controller here steers in the plane (DESIGN.md section 5): vz is a bounded P term on the altitude."""

    k_alt: float = Field(default=1.0, ge=0.0, description="altitude P gain, 1/s")
    max_climb: float = Field(default=1.0, gt=0.0, description="|vz| bound, m/s")

    def climb_rate(self, altitude: float, z: float, max_speed: float) -> float:
        """vz towards the mission altitude, within max_climb and the vehicle's max_speed."""
        bound = min(self.max_climb, max_speed)
        return float(np.clip(self.k_alt * (altitude - z), -bound, bound))


class BehaviourTuning(AltitudeHold):
    """What ERC and V-shape tune alike: repulsion, the lead and autopilot lag, the formation cap, the published plan."""

    form_cap: float = Field(default=0.5, ge=0.0, description="formation correction bounded by form_cap * v_ref")
    w_obs: float = Field(default=0.4, ge=0.0, description="obstacle repulsion weight k_o")
    c_obs: float = Field(default=0.5, ge=0.0, description="obstacle repulsion strength, m^3/s")
    w_col: float = Field(default=0.5, ge=0.0, description="drone repulsion weight k_i")
    c_col: float = Field(default=2.0, ge=0.0, description="drone repulsion strength, m^3/s")
    alert_obstacle: float | None = Field(default=None, gt=0.0, description="obstacle alert radius, m (3r)")
    alert_neighbour: float | None = Field(default=None, gt=0.0, description="drone alert radius, m (4r)")
    contact_band: float = Field(
        default=0.1, ge=0.0, description="obstacle contact = mean of returns this close to the nearest, m"
    )
    response_time: float | None = Field(
        default=None, ge=0.0, description="autopilot velocity time constant, s (None: the setup's response lag)"
    )
    lead_time: float = Field(default=0.4, ge=0.0, le=2.0, description="behaviours act on positions this far ahead, s")
    horizon_steps: int = Field(default=15, ge=1, le=200, description="predicted trajectory length")
    horizon_dt: float = Field(default=0.1, gt=0.0, description="predicted trajectory step, s")

    def lag(self, response: VelocityResponse) -> float:
        """The velocity time constant the acceleration cut counts on, s: as set, else the identified response's."""
        return response.lag if self.response_time is None else self.response_time

    def alert_radii(self, radius: float, sensing_range: float) -> tuple[float, float]:
        """(obstacle, drone) alert radii r_a, m; ValueError past the sensing radius (r_a <= r_s, both chapters)."""
        alerts = self.alert_obstacle or 3.0 * radius, self.alert_neighbour or 4.0 * radius
        if max(alerts) > sensing_range:
            raise ValueError(f"alert radii {alerts} m exceed the sensing range {sensing_range} m")
        return alerts


@dataclass(frozen=True)
class Surroundings:
    """One tick's reading of an Observation: own state, where it will be in `lead` s, neighbours, obstacle points."""

    pos3: np.ndarray  # (3,)
    p: np.ndarray  # (2,)
    v: np.ndarray  # (2,) measured
    v_own: np.ndarray  # (2,) measured, cut at max_speed
    p_lead: np.ndarray  # (2,) p + lead v_own
    nbr: np.ndarray  # (m, 2) neighbours now
    nbr_lead: np.ndarray  # (m, 2) ... in `lead` s (their shared predictions)
    nbr_vel: np.ndarray  # (m, 2)
    nbr_ids: np.ndarray  # (m,)
    dropped_nbrs: int
    pts: np.ndarray  # (k, 2) finite obstacle points
    dropped_pts: int

    def avoidance(
        self, prm: BehaviourTuning, eps: float, alerts: tuple[float, float], lead: float, max_speed: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """(v_obs, v_col): repulsion from one contact per obstacle and from every neighbour, at closest approach."""
        alert_obs, alert_nbr = alerts
        rel = self.p - self.pts
        near = np.hypot(rel[:, 0], rel[:, 1]) < alert_obs + lead * max_speed
        away = closest_approach(rel[near], np.broadcast_to(self.v_own, (int(near.sum()), 2)), lead)
        contacts = obstacle_contacts(self.pts[near], away, eps, prm.contact_band)
        v_obs = prm.w_obs * repulsion(contacts, alert_obs, prm.c_obs)
        rel_nbr = closest_approach(self.p - self.nbr, self.v_own - self.nbr_vel, lead)
        return v_obs, prm.w_col * repulsion(rel_nbr, alert_nbr, prm.c_col)

    def diagnostics(self, v_obs: np.ndarray, v_col: np.ndarray) -> dict[str, float]:
        """What both controllers log each tick: inputs used and dropped, nearest distances, pushes."""
        d_pts = np.hypot(*(self.p - self.pts).T) if len(self.pts) else ()
        d_nbr = np.hypot(*(self.p - self.nbr).T) if len(self.nbr) else ()
        return {
            "neighbours": float(len(self.nbr)),
            "obstacle_points": float(len(self.pts)),
            "dropped_points": float(self.dropped_pts),
            "dropped_neighbours": float(self.dropped_nbrs),
            "min_obstacle_distance": float(np.min(d_pts)) if len(d_pts) else -1.0,
            "min_neighbour_distance": float(np.min(d_nbr)) if len(d_nbr) else -1.0,
            "obstacle_push": float(np.hypot(*v_obs)),
            "neighbour_push": float(np.hypot(*v_col)),
        }


def read_surroundings(obs: Observation, own_id: int, lead: float, max_speed: float) -> Surroundings | None:
    """The tick's Surroundings; None when the own state is unusable."""
    state = own_state(obs)
    if state is None:
        return None
    pos3, vel3 = state
    p, v = pos3[:2], vel3[:2]
    v_own = clip_norm(v, max_speed)
    nbr, nbr_lead, nbr_vel, nbr_ids, dropped_nbrs = read_neighbours(obs, own_id, lead)
    pts, dropped_pts = read_points(obs)
    return Surroundings(
        pos3, p, v, v_own, p + lead * v_own, nbr, nbr_lead, nbr_vel, nbr_ids, dropped_nbrs, pts, dropped_pts
    )


def planned_decision(
    t0: float, pos3: np.ndarray, cmd: np.ndarray, prm: BehaviourTuning, mode: Mode, kappa: float, diagnostics: dict
) -> Decision:
    """The command, and as the shared prediction the command held for the horizon (no model to predict with)."""
    steps = prm.horizon_dt * np.arange(1, prm.horizon_steps + 1)
    return Decision(
        velocity=cmd,
        trajectory=pos3[None, :] + steps[:, None] * cmd[None, :],
        trajectory_dt=prm.horizon_dt,
        mode=mode,
        kappa=kappa,
        status="ok",
        solve_time_s=time.perf_counter() - t0,
        diagnostics=diagnostics,
    )


def hold_decision(t0: float, why: str, horizon_dt: float, mode: Mode, kappa: float) -> Decision:
    """Own state unusable: ask to hold still (zero velocity), predict nothing, and say why."""
    return Decision(
        velocity=np.zeros(3),
        trajectory=np.zeros((0, 3)),
        trajectory_dt=horizon_dt,
        mode=mode,
        kappa=kappa,
        status=why,
        solve_time_s=time.perf_counter() - t0,
        diagnostics={},
    )
