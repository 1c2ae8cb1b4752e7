"""How far an autopilot's position estimate runs beyond its own velocity estimate.

An estimator's position and velocity need not agree: PX4's EKF2 pulls its position to each GNSS
fix while its velocity state lags, so for a second or so the reported position can move at a rate
the reported velocity does not show (PX4 SIH with the EKF2 settings: by 0.1 m/s in still legs of
the reference recordings, 0.45 m/s in a passage). Whatever keeps the reported position off a wall
must count on the rate it really changes at. `DriftTracker` measures that difference over the last
WINDOW_S: the position's displacement over the window minus the reported velocity's integral
over it, per second, bounded.
"""

from __future__ import annotations

from collections import deque

import numpy as np

WINDOW_S = 0.5  # long enough to average out a 10 Hz position's steps, short next to EKF2's fix corrections
MIN_SPAN_S = 0.25  # less history than this: no figure (zero)
MAX_DRIFT_MPS = 1.0  # beyond this the estimate is broken, and the position failsafes deal with it


class DriftTracker:
    """Feed each tick's reported (t, position, velocity); `drift` is the (2,) horizontal rate difference."""

    def __init__(self) -> None:
        self._samples: deque[tuple[float, np.ndarray, np.ndarray]] = deque()

    def update(self, t: float, position: np.ndarray, velocity: np.ndarray) -> np.ndarray:
        p = np.asarray(position, dtype=float)[:2]
        v = np.asarray(velocity, dtype=float)[:2]
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(v))):
            return np.zeros(2)
        if self._samples and t <= self._samples[-1][0]:
            self._samples.clear()  # the clock went back (a new link, a reboot): start over
        self._samples.append((t, p, v))
        while len(self._samples) > 2 and self._samples[1][0] <= t - WINDOW_S:
            self._samples.popleft()
        t0, p0, _ = self._samples[0]
        span = t - t0
        if span < MIN_SPAN_S:
            return np.zeros(2)
        run = list(self._samples)
        moved_by_velocity = sum(0.5 * (a[2] + b[2]) * (b[0] - a[0]) for a, b in zip(run[:-1], run[1:], strict=True))
        drift = ((p - p0) - moved_by_velocity) / span
        n = float(np.hypot(*drift))
        return drift if n <= MAX_DRIFT_MPS else drift * (MAX_DRIFT_MPS / n)
