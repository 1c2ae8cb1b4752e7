"""A flight's Fig. 4.5 curves (speed, order, formation error over mission time), without matplotlib.

From the scoring's own series functions, so a curve and its metric are one computation.
Kept apart from the plotting so the eval's pool workers compute them next to the scoring
(in parallel) without importing matplotlib; the run report and the eval report draw them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from companion.scenario import Scenario
from sim_bridge.scoring.metrics import (
    ControllerTrace,
    formation_error_series,
    mission_window,
    order_series,
    reference_gap,
)
from sim_bridge.scoring.truth import TruthTrack


def window(track: TruthTrack, scenario: Scenario) -> tuple[int, int, float]:
    """The scoring's mission window [a, b] and its start time; the whole log when nothing was flown."""
    a, b, _ = mission_window(track, scenario) if len(track.t) else (0, -1, False)
    if b <= a:  # nothing flown: the pictures still say so
        a, b = 0, len(track.t) - 1
    return a, b, float(track.t[a]) if len(track.t) else 0.0


@dataclass(frozen=True)
class Series:
    """One flight's curves over its mission window, times from the window's start."""

    t: np.ndarray  # (K,) samples
    speed: np.ndarray  # (K, N) horizontal speed of each drone, m/s
    order: np.ndarray  # (K,) Phi, the scoring's order_series (NaN where no drone moves)
    t_error: np.ndarray  # (M,) the scoring's formation-error samples
    error: np.ndarray  # (M,) mean |p_i - p*_i| over the drones known then, m

    FIELDS = ("t", "speed", "order", "t_error", "error")


def flight_series(track: TruthTrack, scenario: Scenario, traces: Sequence[ControllerTrace | None]) -> Series:
    a, b, t0 = window(track, scenario)
    if b <= a:
        empty = np.zeros(0)
        return Series(empty, np.zeros((0, track.drones)), empty, empty, empty)
    series = formation_error_series(track, scenario, traces, a, b, reference_gap(traces, scenario))
    return Series(
        t=track.t[a : b + 1] - t0,
        speed=np.linalg.norm(track.velocity[a : b + 1, :, :2], axis=-1),
        order=order_series(track, a, b),
        t_error=np.array([track.t[k] - t0 for k, e in series if len(e)]),
        error=np.array([float(e.mean()) for _, e in series if len(e)]),
    )
