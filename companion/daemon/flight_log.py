"""The flight log: one JSON line per control tick and one per lifecycle event.

Line-buffered and flushed as it goes, so a crash or a kill loses at most the line
being written; `companion.flight_records` reads it back.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np


def _plain(value: Any) -> Any:
    """JSON-ready: floats to 4 decimals (non-finite: null), arrays to lists. Python scalars first and
    math.isfinite: a tick's line has dozens of floats, and np.isfinite on a scalar costs a ufunc call."""
    if isinstance(value, float):  # np.float64 too (a float subclass)
        return round(float(value), 4) if math.isfinite(value) else None
    if isinstance(value, np.ndarray):
        return [round(x, 4) for x in value.ravel().astype(float).tolist()]
    if isinstance(value, np.floating):
        return round(float(value), 4) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    return value


class FlightLog:
    def __init__(self, directory: Path, drone_id: int):
        directory.mkdir(parents=True, exist_ok=True)
        self.path = directory / f"drone-{drone_id}-flight.jsonl"
        self._file = self.path.open("a", encoding="utf-8", buffering=1)

    def write(self, kind: str, **fields: Any) -> None:
        record = {"t": round(time.time(), 3), "kind": kind, **{k: _plain(v) for k, v in fields.items()}}
        self._file.write(json.dumps(record) + "\n")

    def close(self) -> None:
        if not self._file.closed:
            self._file.flush()
            self._file.close()
