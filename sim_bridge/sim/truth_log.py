"""Ground-truth CSV of every vehicle at 20 Hz, for scoring flights against what really happened.

Time is wall-clock `time.time()` seconds, the clock the companion stamps its own logs
with, so the two can be joined. Positions and velocities are shared ENU. The file is
flushed at least once a second and on close, so a killed run loses at most a second.
"""

from __future__ import annotations

import csv
from collections.abc import Sequence
from pathlib import Path

from companion.errors import UserError
from sim_bridge.sim.vehicle import Vehicle

COLUMNS = ("t", "id", "x", "y", "z", "vx", "vy", "vz", "mode", "armed")
PERIOD_S = 0.05
FLUSH_S = 1.0


class TruthLog:
    """Append-only CSV; `id` is the vehicle index i (0-based, as drone-i of the SIL; MAVLink system id i + 1)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = self.path.open("w", newline="", encoding="utf-8")
        except OSError as exc:
            raise UserError(
                f"--truth-log {self.path}: cannot write it ({exc.strerror}); choose a writable path"
            ) from None
        self._csv = csv.writer(self._file)
        self._csv.writerow(COLUMNS)
        self._next = 0.0
        self._flushed = 0.0

    def maybe_record(self, t: float, vehicles: Sequence[Vehicle]) -> None:
        """Write one row per vehicle if a 20 Hz period has passed since the last rows."""
        if t < self._next:
            return
        self._next = self._next + PERIOD_S if self._next + PERIOD_S > t else t + PERIOD_S
        for i, v in enumerate(vehicles):
            p, vel = v.pos, v.vel
            self._csv.writerow(
                (
                    f"{t:.3f}",
                    i,
                    f"{p[0]:.3f}",
                    f"{p[1]:.3f}",
                    f"{p[2]:.3f}",
                    f"{vel[0]:.3f}",
                    f"{vel[1]:.3f}",
                    f"{vel[2]:.3f}",
                    v.mode,  # the commander's behaviour, PX4's names whatever the personality
                    int(v.armed),
                )
            )
        if t - self._flushed >= FLUSH_S:
            self._file.flush()
            self._flushed = t

    def close(self) -> None:
        if not self._file.closed:
            self._file.flush()
            self._file.close()
