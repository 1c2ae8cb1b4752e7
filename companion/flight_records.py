"""Reading a flight log back (the daemon's JSON lines, `companion.daemon.flight_log`).

Apart from the daemon so the launcher's scoring and the tests read it without importing
the daemon's I/O.
"""

from __future__ import annotations

import json
from pathlib import Path


def read_flight_log(path: Path) -> list[dict]:
    """The log's records, [] if it does not exist yet. Only whole lines: the daemon may be
    writing the last one while this reads, or a kill may have cut it."""
    if not path.exists():
        return []
    records = []
    for line in path.read_text(encoding="utf-8").splitlines(keepends=True):
        if not line.endswith("\n"):
            break  # being written
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            continue  # cut by a kill, then appended to by a restarted daemon
    return records
