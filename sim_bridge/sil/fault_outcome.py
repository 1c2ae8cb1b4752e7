"""What each injected fault did to the flight, from the ground truth, the flight logs and the simulator's log.

Per fault: the drones it hit; the failsafes that fired from its start on (any drone's phase changes
into failsafe / overridden / link_lost with their reasons, and its targets' autopilot events:
offboard loss, position loss, crashes, landings); whether the drones still flying reached the
goal; how far the formation slid across the travel direction while the fault lasted; for a
drone a fault takes out (GPS loss, a motor off) how it came down; and the time to
recover: from the fault's end (a killed companion: its restart) until every drone it affects is
back in offboard within RECOVERED_M of its formation reference (the reference of the mode and κ
its controller reported, among the drones still flying).
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from companion.control.references import desired_position
from companion.flight_records import read_flight_log
from companion.scenario import Scenario
from sim_bridge.scoring.metrics import ControllerTrace, pair_distances, progress, reference_gap
from sim_bridge.scoring.truth import TruthTrack
from sim_bridge.sil.faults import LEAVES_SWARM, Fault
from sim_bridge.sil.inject import FaultInjector

RECOVERED_M = 1.0
AIRBORNE_M = 1.0  # the minimum separation counts pairs both at least this high (not one flying over a wreck)
SAFE_TOUCHDOWN_MPS = 2.0  # PX4 lands at MPC_LAND_SPEED (0.7 m/s); a falling quad hits far harder
COMPANION_FAILSAFES = frozenset({"failsafe", "waiting", "overridden", "link_lost"})
# the simulator's autopilot events worth a row: failsafes, injected failures, crashes and landings
_SIM_EVENT = re.compile(r"^swarm-sim: vehicle (\d+): (.*(?:lost|failure injected|crashed|landed|disarm|battery).*)$")
# faults after which every drone's formation is judged (they disturb the neighbours too), else the target's
_SWARM_WIDE = frozenset({"liar", "gust", "bus"})


def formation_errors(
    track: TruthTrack, scenario: Scenario, traces: Sequence[ControllerTrace | None], k: int, flying: list[int]
) -> dict[int, float]:
    """|p_i - p*_i| at sample k of each flying drone, against the others still flying."""
    pos = track.position[k, :, :2]
    offsets, u_ref, d_ref = scenario.offsets(), scenario.mission.u_ref, reference_gap(traces, scenario)
    out = {}
    for i in flying:
        tr = traces[i]
        said = tr.at(float(track.t[k])) if tr is not None else None
        kappa, tail = said if said is not None else (1.0, False)
        others = [j for j in flying if j != i]
        ref = desired_position(
            "tailgating" if tail else "formation", pos[i], i, pos[others], others, offsets, u_ref, kappa, d_ref
        )
        out[i] = float(np.linalg.norm(pos[i] - ref)) if ref is not None else 0.0  # no reference: a leader
    return out


def _touchdown(track: TruthTrack, i: int, after: float) -> dict:
    """How drone i came down after `after` (wall clock): on the ground at the end, and how hard it hit."""
    k0 = int(np.searchsorted(track.t, after))
    z, vz = track.position[k0:, i, 2], track.velocity[k0:, i, 2]
    if not len(z):
        return {"down": False}
    ground = np.flatnonzero(z < 0.15)
    if not len(ground):
        return {"down": False, "altitude_m": round(float(z[-1]), 2)}
    impact = float(-vz[: ground[0] + 1].min())
    return {
        "down": True,
        "impact_mps": round(impact, 2),
        "landed_safely": bool(impact <= SAFE_TOUCHDOWN_MPS and not track.armed[-1, i]),
        "time_to_ground_s": round(float(track.t[k0 + ground[0]] - after), 1),
    }


def _companion_failsafes(logs: Path, n: int) -> list[tuple[float, str]]:
    """(time, what) of every drone's failsafe phase changes, from the flight logs read once."""
    out = []
    for i in range(n):
        for r in read_flight_log(logs / f"drone-{i}-flight.jsonl"):
            if r.get("kind") == "phase" and r.get("phase") in COMPANION_FAILSAFES:
                out.append((r.get("t", 0.0), f"drone {i} {r['phase']}: {r.get('why', '')}".strip()))
    return out


def _sim_events(logs: Path) -> dict[int, list[str]]:
    out: dict[int, list[str]] = {}
    path = logs / "sim.log"
    for line in path.read_text(errors="replace").splitlines() if path.exists() else []:
        if m := _SIM_EVENT.match(line):
            out.setdefault(int(m[1]) - 1, []).append(m[2])
    return out


def fault_outcome(
    faults: tuple[Fault, ...],
    injector: FaultInjector,
    track: TruthTrack,
    scenario: Scenario,
    traces: Sequence[ControllerTrace | None],
    logs: Path,
) -> dict:
    n = scenario.swarm.drones
    t0 = injector.started_at
    out_of_flight = {d for f in faults if f.kind in LEAVES_SWARM for d in f.targets(n)}
    flying = [i for i in range(n) if i not in out_of_flight]
    reached = bool(
        len(track.t)
        and flying
        and (progress(track, scenario.mission.u_ref)[:, flying].max(axis=0) >= scenario.mission.goal_line).all()
    )
    sim_events = _sim_events(logs)
    failsafes = _companion_failsafes(logs, n)
    rows = []
    for f in faults:
        targets = f.targets(n)
        row: dict = {"fault": f.spec, "kind": f.kind, "drones": targets, "at_s": f.at_s, "duration_s": f.duration_s}
        if t0 is None or not len(track.t):
            rows.append({**row, "note": "the swarm never started"})
            continue
        begin = t0 + f.at_s
        row["failsafes"] = [what for t, what in failsafes if t >= begin]  # any drone's
        row["autopilot_events"] = {i: sim_events.get(i, []) for i in targets if sim_events.get(i)}
        row["cross_track_drift_m"] = _drift(
            track, scenario, flying, begin, t0 + f.end_s if math.isfinite(f.end_s) else None
        )
        if f.kind in LEAVES_SWARM:
            row["came_down"] = {i: _touchdown(track, i, begin) for i in targets}
        else:
            row["recovery_s"] = _recovery(f, injector, track, scenario, traces, flying)
        rows.append(row)
    return {
        "reached_goal_flying": reached,
        "flying": flying,
        "min_separation_airborne_m": _airborne_separation(track),
        "events": injector.events,
        "per_fault": rows,
    }


def _drift(track: TruthTrack, scenario: Scenario, flying: list[int], begin: float, end: float | None) -> float | None:
    """How far the flying drones' centre got across the travel direction during the fault, signed, the
    largest excursion from where it was at the fault's begin (a gust pushes the formation aside and the
    controller takes it back; a liar's neighbours follow its false position and the formation slides).
    The peak, not the end: a drone lost in the meantime re-centres the formation at the end."""
    if not flying:
        return None
    ka = min(int(np.searchsorted(track.t, begin)), len(track.t) - 1)
    kb = len(track.t) - 1 if end is None else min(int(np.searchsorted(track.t, end)), len(track.t) - 1)
    ux, uy = scenario.mission.u_ref
    across = track.position[ka : kb + 1][:, flying, :2].mean(axis=1) @ np.array([-uy, ux])
    moved = across - across[0]
    return round(float(moved[int(np.argmax(np.abs(moved)))]), 2)


def _airborne_separation(track: TruthTrack) -> float | None:
    if not len(track.t) or track.drones < 2:
        return None
    d = pair_distances(track.position)
    up = track.position[:, :, 2] >= AIRBORNE_M
    d = np.where(up[:, :, None] & up[:, None, :], d, np.inf)
    return round(float(d.min()), 3) if np.isfinite(d).any() else None


def _recovery(
    f: Fault,
    injector: FaultInjector,
    track: TruthTrack,
    scenario: Scenario,
    traces: Sequence[ControllerTrace | None],
    flying: list[int],
) -> float | None:
    """Seconds from the fault's end until the drones it affects are back in offboard and in formation."""
    assert injector.started_at is not None
    end = injector.started_at + (f.end_s if math.isfinite(f.end_s) else f.at_s)
    judged = [i for i in (flying if f.kind in _SWARM_WIDE else f.targets(scenario.swarm.drones)) if i in flying]
    for k in range(int(np.searchsorted(track.t, end)), len(track.t), 2):  # every 0.1 s of the 20 Hz log
        if not all(track.mode[k, i] == "offboard" for i in judged):
            continue
        errors = formation_errors(track, scenario, traces, k, flying)
        if all(errors[i] < RECOVERED_M for i in judged):
            return round(float(track.t[k] - end), 1)
    return None
