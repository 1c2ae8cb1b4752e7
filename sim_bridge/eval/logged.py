"""One eval flight's log: what the scoring read, kept so the table can be recomputed and plotted.

`swarm-sil eval` writes OUT/flights/<scenario>-<controller>-<plant>-s<seed>[-n<drones>].npz
per flight (`numpy.load` opens it; no pickles): the ground truth (t, position, velocity,
mode, armed, as `TruthTrack`), each drone's controller trace (kappa, tailgating, solve ms
per tick, its d_ref), the control step the acceleration cost resamples at, the flown
scenario (JSON, with its seed and swarm size) and why the flight ended. Everything the
scoring reads is stored at full precision (float64, compressed), so
`LoggedFlight.metrics()` is the flights.csv row to the last bit. Besides, for the report
only, the flight's `eval_series.Series` in float32 (`series_*`), computed in the worker.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from companion.scenario import Scenario
from sim_bridge.scoring.metrics import ControllerTrace, score
from sim_bridge.scoring.series import Series
from sim_bridge.scoring.truth import TruthTrack


@dataclass(frozen=True)
class LoggedFlight:
    """A flight as the scoring sees it, plus what the eval row says about it."""

    scenario: Scenario  # as flown: its seed and swarm size
    controller: str
    plant: str
    track: TruthTrack
    traces: list[ControllerTrace]
    dt: float  # control step, s (the acceleration cost's resampling step)
    ended: str  # "goal", "stalled" or "time limit"

    @property
    def seed(self) -> int:
        return self.scenario.swarm.seed

    def metrics(self) -> dict:
        """The SIL's scoring of this flight, as the eval row was computed."""
        return score(self.track, self.scenario, self.controller, list(self.traces), tau=self.dt)

    def interventions(self) -> int:
        """Ticks, over all drones, on which the safety filter changed the command."""
        return int(sum(int(tr.filtered.sum()) for tr in self.traces if tr.filtered is not None))

    def solve_ms(self) -> np.ndarray:
        """Every controller's solve time of every tick, ms."""
        parts = [tr.solve_ms for tr in self.traces if tr.solve_ms is not None]
        return np.concatenate(parts) if parts else np.zeros(0)


def file_safe(name: str) -> str:
    """A scenario's name as part of a file name (a user's scenario may name itself anything)."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name)


def flight_name(scenario: str, controller: str, plant: str, seed: int, drones: int | None) -> str:
    """The log's file name; `drones` only in a swarm-size sweep."""
    n = f"-n{drones}" if drones is not None else ""
    return f"{file_safe(scenario)}-{controller}-{plant}-s{seed}{n}.npz"


def save_flight(path: Path, f: LoggedFlight, series: Series) -> None:
    """Write `f` and its curves to `path` (an .npz); the traces must share one tick clock, as the eval plants' do."""
    t = f.traces[0].t
    if any(not np.array_equal(tr.t, t) for tr in f.traces):
        raise ValueError("the controller traces do not share one tick clock")
    meta = {"controller": f.controller, "plant": f.plant, "dt": f.dt, "ended": f.ended}
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(
        path,
        meta=np.array(json.dumps(meta)),
        scenario=np.array(f.scenario.model_dump_json()),
        t=f.track.t,
        position=f.track.position,
        velocity=f.track.velocity,
        mode=f.track.mode.astype(str),
        armed=f.track.armed,
        tick_t=t,
        kappa=np.column_stack([tr.kappa for tr in f.traces]),
        tailgating=np.column_stack([tr.tailgating for tr in f.traces]),
        solve_ms=np.column_stack([_solve(tr) for tr in f.traces]),
        d_ref=np.array([np.nan if tr.d_ref is None else tr.d_ref for tr in f.traces]),
        filtered=np.column_stack([_filtered(tr) for tr in f.traces]),
        **{f"series_{k}": getattr(series, k).astype(np.float32) for k in Series.FIELDS},
    )


def load_series(path: Path) -> Series:
    """The flight's curves as the worker computed them (float32: for plotting)."""
    with np.load(path, allow_pickle=False) as z:
        return Series(**{k: z[f"series_{k}"] for k in Series.FIELDS})


def _solve(tr: ControllerTrace) -> np.ndarray:
    return tr.solve_ms if tr.solve_ms is not None else np.full(len(tr.t), np.nan)


def _filtered(tr: ControllerTrace) -> np.ndarray:
    return tr.filtered if tr.filtered is not None else np.zeros(len(tr.t), dtype=bool)


def load_flight(path: Path) -> LoggedFlight:
    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(str(z["meta"]))
        track = TruthTrack(
            t=z["t"], position=z["position"], velocity=z["velocity"], mode=z["mode"].astype(object), armed=z["armed"]
        )
        t, kappa, tail, solve, d_ref = z["tick_t"], z["kappa"], z["tailgating"], z["solve_ms"], z["d_ref"]
        filtered = z["filtered"]
        traces = [
            ControllerTrace(
                t,
                kappa[:, i],
                tail[:, i],
                None if np.isnan(d_ref[i]) else float(d_ref[i]),
                None if np.isnan(solve[:, i]).all() else solve[:, i],
                filtered[:, i],
            )
            for i in range(kappa.shape[1])
        ]
        scenario = Scenario.model_validate_json(str(z["scenario"]))
    return LoggedFlight(scenario, meta["controller"], meta["plant"], track, traces, float(meta["dt"]), meta["ended"])
