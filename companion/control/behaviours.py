"""Potential-field pieces the behaviour-based controllers (ERC, V-shape) share.

Reading an Observation defensively (garbage neighbours and points dropped and
counted), the repulsion profile with its lag compensation, one contact per
obstacle, and the command bounds (acceleration cut from the measured velocity,
then the speed). Pure numpy, no state.
"""

from __future__ import annotations

import math

import numpy as np

from companion.control.types import Observation
from companion.control.width import cluster_labels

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


def obstacle_contacts(points: np.ndarray, away: np.ndarray, eps: float, band: float) -> np.ndarray:
    """One away-vector per obstacle: `away` (k, 2) are the per-point away-vectors of `points` (k, 2).

    Points are grouped single-linkage at eps (DBSCAN, min_samples 1, so a lone return
    still counts). The contact is the mean of the group's vectors within `band` of its
    shortest: on a wall that is the perpendicular foot. The bare nearest return hops
    between beams under range noise, swinging the push by tens of degrees.
    """
    if len(points) <= 1:
        return away
    labels = cluster_labels(points, eps, 1)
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
    """Neighbours' (m, 2) positions at obs.t and at obs.t + lead, (m, 2) velocities, (m,) ids; how many were dropped."""
    now, ahead, vel, ids, dropped = [], [], [], [], 0
    for nb in obs.neighbours:
        if nb.drone_id == own_id:
            continue
        try:
            with np.errstate(all="ignore"):  # inf * 0 in a garbage state: dropped just below
                q = np.asarray(nb.position_at(obs.t), dtype=float).reshape(3)
                q_lead = np.asarray(nb.position_at(obs.t + lead), dtype=float).reshape(3)
            w = np.asarray(nb.velocity, dtype=float).reshape(3)
        except (ValueError, TypeError, IndexError):
            dropped += 1
            continue
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(q_lead)) and np.all(np.isfinite(w))):
            dropped += 1
            continue
        now.append(q[:2])
        ahead.append(q_lead[:2])
        vel.append(w[:2])
        ids.append(nb.drone_id)
    if not now:
        empty = np.zeros((0, 2))
        return empty, empty, empty, np.zeros(0, dtype=int), dropped
    return np.array(now), np.array(ahead), np.array(vel), np.array(ids, dtype=int), dropped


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
