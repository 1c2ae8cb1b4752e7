"""Scoring a flight from ground truth (thesis section 4.4 metrics).

Definitions, all in the shared ENU frame over the horizontal plane:
- mission window: from the first sample with any drone in offboard to the first sample
  with every drone past the goal line (or the end of the log);
- separation: centre-to-centre distance of a pair; a collision is a pair closer than 2r (in 3-D, as
  the simulator's contacts: a drone passing over one that came down is no collision);
- obstacle clearance: distance from a drone's body (centre minus r) to the nearest wall,
  negative inside one; a collision is a clearance below 0;
- order: Phi = mean over the window of |sum_i v_i/|v_i|| / n (drones moving > 5 cm/s);
- acceleration cost: Gamma = (1/n) sum_i sum_k |u_i(k)|^2, u from the velocity
  resampled at the control step tau;
- formation error: mean of |p_i - p*_i|, p*_i the reference of the mode and kappa the
  drone's own controller reported in its flight log at that time;
- steady formation error: the same mean over the steady samples only (the thesis'
  "steady-state" error of its swarm-size study): every drone's controller reports
  formation mode at kappa 1, at least STEADY_SETTLE_S into the mission (the form-up from
  the start positions) and STEADY_REFORM_S after any drone last flew single file (the
  file re-assembling into the shape). Fixed times, so a swarm that never forms up is
  not excused.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from companion.control.references import swarm_references
from companion.control.types import Mode
from companion.flight_records import read_flight_log
from companion.geometry import distance_to_edges, inside_any, polygon_edges
from companion.scenario import Scenario
from sim_bridge.scoring.truth import TruthTrack

MOVING_MPS = 0.05
ERROR_STEP_S = 0.1
STEADY_SETTLE_S = 10.0
STEADY_REFORM_S = 4.0  # a 5-drone file at 1 m gaps closes up at v_max - v_ref = 0.5 m/s in about 4 s


@dataclass(frozen=True)
class ControllerTrace:
    """What one drone's controller said over time: kappa and mode per tick, from its flight log."""

    t: np.ndarray
    kappa: np.ndarray
    tailgating: np.ndarray  # bool
    d_ref: float | None  # the controller's single-file gap, if it reported one
    solve_ms: np.ndarray | None = None  # the controller's solve time per tick, for the report
    filtered: np.ndarray | None = None  # bool per tick: the safety filter changed the command

    def at(self, t: float) -> tuple[float, bool] | None:
        k = int(np.searchsorted(self.t, t, side="right")) - 1
        if k < 0:
            return None
        return float(self.kappa[k]), bool(self.tailgating[k])


def read_controller_trace(path: Path) -> ControllerTrace | None:
    ts, ks, tg, sv, fl = [], [], [], [], []
    d_ref = None
    for rec in read_flight_log(path):
        if rec.get("kind") == "tick" and rec.get("phase") == "mission":
            ts.append(rec["t"])
            ks.append(rec.get("kappa") or 0.0)
            tg.append(rec.get("ctl_mode") == "tailgating")
            sv.append(rec.get("solve_ms") or 0.0)
            fl.append(rec.get("filter") is not None)
            d_ref = (rec.get("diag") or {}).get("d_ref", d_ref)
    if not ts:
        return None
    return ControllerTrace(np.array(ts), np.array(ks), np.array(tg), d_ref, np.array(sv), np.array(fl))


def progress(track: TruthTrack, u_ref: np.ndarray) -> np.ndarray:
    """(T, N) distance of each drone along the travel direction."""
    return track.position[..., :2] @ u_ref


def pair_distances(position: np.ndarray) -> np.ndarray:
    """(T, N, N) centre distances, inf on the diagonal: 3-D, as a collision is judged (two drones holding one
    above the other are not a pair 0.01 m apart)."""
    d = np.linalg.norm(position[:, :, None, :] - position[:, None, :, :], axis=-1)
    idx = np.arange(position.shape[1])
    d[:, idx, idx] = np.inf
    return d


def obstacle_clearance(position: np.ndarray, scenario: Scenario) -> np.ndarray:
    """(T, N) clearance of each drone's body to the nearest wall (negative when inside)."""
    polys = scenario.polygons()
    flat = position[..., :2].reshape(-1, 2)
    d = distance_to_edges(flat, polygon_edges(polys))
    d = np.where(inside_any(flat, polys), -d, d) - scenario.vehicle.radius
    return d.reshape(position.shape[:2])


def mission_window(track: TruthTrack, scenario: Scenario) -> tuple[int, int, bool]:
    """Sample indices [start, end] of the mission, and whether every drone passed the goal line."""
    offboard = np.any(track.mode == "offboard", axis=1)
    if not offboard.any():
        return 0, -1, False
    start = int(np.argmax(offboard))
    passed = np.all(progress(track, scenario.mission.u_ref) >= scenario.mission.goal_line, axis=1)
    passed[:start] = False
    if passed.any():
        return start, int(np.argmax(passed)), True
    return start, len(track.t) - 1, False


def collision_events(track: TruthTrack, scenario: Scenario) -> tuple[set[tuple[int, int]], set[int]]:
    """Distinct pairs that came closer than 2r, and drones that touched a wall."""
    r = scenario.vehicle.radius
    pairs = {(int(i), int(j)) for _, i, j in np.argwhere(pair_distances(track.position) < 2.0 * r) if i < j}
    walls = {int(i) for _, i in np.argwhere(obstacle_clearance(track.position, scenario) < 0.0)}
    return pairs, walls


def _resample(track: TruthTrack, a: int, b: int, tau: float) -> np.ndarray:
    """(K, N, 2) horizontal velocity at step tau over samples a..b."""
    t = track.t[a : b + 1]
    grid = np.arange(t[0], t[-1] + 1e-9, tau)
    v = track.velocity[a : b + 1, :, :2]
    out = np.empty((len(grid), v.shape[1], 2))
    for i in range(v.shape[1]):
        for ax in range(2):
            out[:, i, ax] = np.interp(grid, t, v[:, i, ax])
    return out


def _every(t: np.ndarray, a: int, b: int, step: float) -> list[int]:
    """Indices in a..b at least `step` seconds apart."""
    out, last = [], -np.inf
    for k in range(a, b + 1):
        if t[k] - last >= step - 1e-6:
            out.append(k)
            last = t[k]
    return out


def formation_error_series(
    track: TruthTrack, scenario: Scenario, traces: Sequence[ControllerTrace | None], a: int, b: int, d_ref: float
) -> list[tuple[int, np.ndarray]]:
    """Per mission sample k (at most every ERROR_STEP_S: the control rate, where the reference
    changes), |p_i - p*_i| of the drones whose controller's mode is known then."""
    offsets, u_ref = scenario.offsets(), scenario.mission.u_ref
    n = track.drones
    out = []
    for k in _every(track.t, a, b, ERROR_STEP_S):
        said = [tr.at(track.t[k]) if tr is not None else None for tr in traces]
        known = [s is not None for s in said]
        if not any(known):
            continue
        kappas = [s[0] if s is not None else 1.0 for s in said]
        modes: list[Mode] = ["tailgating" if s is not None and s[1] else "formation" for s in said]
        refs = swarm_references(track.position[k], offsets, u_ref, kappas, modes, d_ref)
        e = np.linalg.norm(track.position[k, :, :2] - refs, axis=1)
        out.append((k, np.array([float(e[i]) for i in range(n) if known[i] and np.isfinite(e[i])])))
    return out


def steady(track: TruthTrack, traces: Sequence[ControllerTrace | None], ks: list[int], a: int) -> np.ndarray:
    """(len(ks),) whether each sample k of a mission starting at sample a is steady formation flight
    (module docstring)."""
    t = track.t[np.asarray(ks, dtype=int)]
    calm = t - track.t[a] >= STEADY_SETTLE_S
    for tr in traces:
        if tr is None:
            return np.zeros(len(ks), dtype=bool)
        k = np.searchsorted(tr.t, t, side="right") - 1
        said = k >= 0
        k = np.maximum(k, 0)
        last_file = np.maximum.accumulate(np.where(tr.tailgating, tr.t, -np.inf))[k]  # last single-file tick so far
        calm &= said & ~tr.tailgating[k] & (np.abs(tr.kappa[k] - 1.0) <= 1e-9) & (t - last_file >= STEADY_REFORM_S)
    return calm


def order_series(track: TruthTrack, a: int, b: int) -> np.ndarray:
    """Phi per sample of a..b: |sum of the moving drones' unit headings| / their number; NaN when none moves."""
    v = track.velocity[a : b + 1, :, :2]
    speed = np.linalg.norm(v, axis=-1)
    moving = speed > MOVING_MPS
    heading = np.where(moving[..., None], v / np.maximum(speed, 1e-9)[..., None], 0.0)
    order = np.linalg.norm(heading.sum(axis=1), axis=-1) / np.maximum(moving.sum(axis=1), 1)
    return np.where(moving.any(axis=1), order, np.nan)


def reference_gap(traces: Sequence[ControllerTrace | None], scenario: Scenario) -> float:
    """The single-file gap the controllers reported, else the thesis' d_ref = 3r."""
    reported = [tr.d_ref for tr in traces if tr is not None and tr.d_ref is not None]
    return reported[0] if reported else 3.0 * scenario.vehicle.radius


def score(
    track: TruthTrack,
    scenario: Scenario,
    controller: str,
    traces: Sequence[ControllerTrace | None],
    tau: float = 0.1,
) -> dict:
    n = track.drones
    d_ref = reference_gap(traces, scenario)
    pairs, walls = collision_events(track, scenario) if len(track.t) else (set(), set())
    a, b, reached = mission_window(track, scenario) if len(track.t) else (0, -1, False)
    flown = b > a
    sep = float(pair_distances(track.position).min()) if len(track.t) and n > 1 else math.inf
    clearance = float(obstacle_clearance(track.position, scenario).min()) if len(track.t) else math.inf
    metrics: dict = {
        "success": bool(reached and not pairs and not walls),
        "collisions": len(pairs) + len(walls),
        "colliding_pairs": sorted([list(p) for p in pairs]),
        "wall_contacts": sorted(walls),
        "min_separation_m": sep,
        "min_obstacle_clearance_m": clearance,
        "mean_order": math.nan,
        "mean_speed_mps": math.nan,
        "mean_formation_error_m": math.nan,
        "steady_formation_error_m": math.nan,
        "acceleration_cost": math.nan,
        "travel_time_s": float(track.t[b] - track.t[a]) if reached else math.nan,
        "reached_goal": bool(reached),
        "drones": n,
        "controller": controller,
        "scenario": scenario.name,
        "positioning": scenario.positioning.grade,  # the estimate error flown (scored on the truth)
    }
    if flown:
        speed = np.linalg.norm(track.velocity[a : b + 1, :, :2], axis=-1)
        order = order_series(track, a, b)
        metrics["mean_order"] = float(np.nanmean(order)) if np.isfinite(order).any() else math.nan
        metrics["mean_speed_mps"] = float(speed.mean())
        vs = _resample(track, a, b, tau)
        u = np.diff(vs, axis=0) / tau
        metrics["acceleration_cost"] = float((u**2).sum() / n)
        series = formation_error_series(track, scenario, traces, a, b, d_ref)
        if series:
            metrics["mean_formation_error_m"] = float(np.concatenate([e for _, e in series]).mean())
        calm = [e for (_, e), ok in zip(series, steady(track, traces, [k for k, _ in series], a), strict=True) if ok]
        if calm:
            metrics["steady_formation_error_m"] = float(np.concatenate(calm).mean())
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in metrics.items()}
