"""Reading the simulator's ground-truth CSV (t, id, x, y, z, vx, vy, vz, mode, armed).

Rows written in one simulator tick share their timestamp; `TruthTrack` stacks them
into arrays indexed [sample, drone]. `TruthTail` reads a log that is still growing.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

FIELDS = ["t", "id", "x", "y", "z", "vx", "vy", "vz", "mode", "armed"]


@dataclass
class TruthTrack:
    t: np.ndarray  # (T,)
    position: np.ndarray  # (T, N, 3) shared ENU
    velocity: np.ndarray  # (T, N, 3)
    mode: np.ndarray  # (T, N) PX4 mode names
    armed: np.ndarray  # (T, N) bool

    @property
    def drones(self) -> int:
        return self.position.shape[1]


def stack_rows(rows: list[dict], n: int) -> TruthTrack:
    """Group rows into complete samples (all n drones present), oldest first."""
    by_t: dict[float, dict[int, dict]] = {}
    for r in rows:
        by_t.setdefault(round(float(r["t"]), 3), {})[int(r["id"])] = r
    times = sorted(t for t, s in by_t.items() if len(s) == n)
    T = len(times)
    pos, vel = np.zeros((T, n, 3)), np.zeros((T, n, 3))
    mode = np.empty((T, n), dtype=object)
    armed = np.zeros((T, n), dtype=bool)
    for k, t in enumerate(times):
        for i, r in by_t[t].items():
            pos[k, i] = (float(r["x"]), float(r["y"]), float(r["z"]))
            vel[k, i] = (float(r["vx"]), float(r["vy"]), float(r["vz"]))
            mode[k, i] = r["mode"]
            armed[k, i] = r["armed"] in ("1", "True", "true")
    return TruthTrack(np.array(times), pos, vel, mode, armed)


def read_truth(path: Path, n: int) -> TruthTrack:
    with path.open(newline="") as f:
        return stack_rows(list(csv.DictReader(f)), n)


class TruthTail:
    """Incrementally parses complete lines appended to a truth log."""

    def __init__(self, path: Path):
        self.path = path
        self._offset = 0
        self._header: list[str] | None = None
        self._partial = ""

    def new_rows(self) -> list[dict]:
        if not self.path.exists():
            return []
        with self.path.open(encoding="utf-8") as f:
            f.seek(self._offset)
            chunk = f.read()
            self._offset = f.tell()
        text = self._partial + chunk
        lines = text.split("\n")
        self._partial = lines.pop()  # an unfinished last line waits for the next read
        rows = []
        for line in lines:
            if not line:
                continue
            cells = line.split(",")
            if self._header is None:
                self._header = cells
                continue
            if len(cells) == len(self._header):
                rows.append(dict(zip(self._header, cells, strict=True)))
        return rows
