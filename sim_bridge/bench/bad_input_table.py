"""`swarm-companion bench bad-input`: malformed configurations and scenarios, and the one line each gives.

Each row is one mistake typed into a shipped file (`configs/field/drone-0.toml`, the default
scenario), loaded as `swarm-companion check-config` and `swarm-sil run` load them; the line is
what they print on stderr before exiting 2. README's "Bad input" table is this command's
output (tests/test_bad_input_table.py keeps the two equal).
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

from companion.daemon.config import load_config
from companion.errors import UserError, run_cli
from companion.scenario import DEFAULT_SCENARIO, load_scenario

FIELD_DIR = Path(__file__).resolve().parents[2] / "configs" / "field"
CONFIG = FIELD_DIR / "drone-0.toml"


@dataclass(frozen=True)
class Mistake:
    what: str
    file: Path  # the shipped file the mistake is made in
    old: str  # its text that is replaced ...
    new: str  # ... by this; with old == "", the file is not written at all (a path that does not exist)


SC = DEFAULT_SCENARIO
MISTAKES = [
    Mistake("missing file", FIELD_DIR / "drone-9.toml", "", ""),
    Mistake("not TOML", CONFIG, "\n[autopilot]", "\n[autopilot"),
    Mistake("wrong type", CONFIG, "rate_hz = 10.0", 'rate_hz = "fast"'),
    Mistake("unknown key (typo)", CONFIG, "max_speed_mps = 3.0", "max_sped_mps = 3.0"),
    Mistake("missing key", CONFIG, "\nsize = 5", "\n"),
    Mistake("out of range", CONFIG, "lat_deg = 47.397742", "lat_deg = 123.0"),
    Mistake("not a finite number", CONFIG, "\nspeed = 1.0", "\nspeed = nan"),
    Mistake("coordinate too far", CONFIG, "goal_line = 22.0", "goal_line = 1e9"),
    Mistake("unknown controller", CONFIG, 'name = "prc"', 'name = "mpc"'),
    Mistake("unknown controller parameter", CONFIG, "rate_hz = 10.0", "rate_hz = 10.0\nparams = { horizon = 15 }"),
    Mistake("bad enum", CONFIG, 'on_low_battery = "land"', 'on_low_battery = "panic"'),
    Mistake("bad URL", CONFIG, 'url = "udpin:0.0.0.0:14540"', 'url = "udp://0.0.0.0:14540"'),
    Mistake("bad port in the URL", CONFIG, 'url = "udpin:0.0.0.0:14540"', 'url = "udpin:0.0.0.0:99999"'),
    Mistake("serial device without baud", CONFIG, 'url = "udpin:0.0.0.0:14540"', 'url = "/dev/ttyAMA0"'),
    Mistake("bad Zenoh locator", CONFIG, 'listen = ["tcp/0.0.0.0:7447"]', 'listen = ["0.0.0.0:7447"]'),
    Mistake("bad Zenoh port", CONFIG, 'listen = ["tcp/0.0.0.0:7447"]', 'listen = ["tcp/0.0.0.0:74470"]'),
    Mistake("client that listens", CONFIG, 'mode = "peer"', 'mode = "client"'),
    Mistake("slot listed twice", CONFIG, "spacing = 1.2", "spacing = 1.2\nslots = [0, 1, 1, 3, 4]"),
    Mistake("slots for 3 of 5 drones", CONFIG, "spacing = 1.2", "spacing = 1.2\nslots = [0, 1, 2]"),
    Mistake("drone without a slot", CONFIG, "drone_id = 0", "drone_id = 7"),
    Mistake("mission above the ceiling", CONFIG, "altitude = 5.0", "altitude = 50.0"),
    Mistake("speed limit below mission speed", CONFIG, "max_speed_mps = 3.0", "max_speed_mps = 0.5"),
    Mistake("geofence without the start", CONFIG, "geofence = [[-20.0, -12.0], [35.0, -12.0], [35.0, 18.0], [-20.0, 18.0]]", "geofence = [[5.0, 5.0], [10.0, 5.0], [10.0, 10.0]]"),
    Mistake("missing obstacle file", CONFIG, 'virtual_file = "obstacles/thesis-passage-1-enu.toml"', 'virtual_file = "obstacles/nowhere.toml"'),
    Mistake("scenario: missing key", SC, "goal_line = 22.0", ""),
    Mistake("scenario: zero direction", SC, "direction = [1.0, 0.0]", "direction = [0.0, 0.0]"),
    Mistake("scenario: non-finite start", SC, "start_center = [-7.0, 3.0]", "start_center = [nan, 3.0]"),
    Mistake("scenario: negative seed", SC, "seed = 1", "seed = -1"),
    Mistake("scenario: polygon of 2 vertices", SC, "polygon = [[-8, -2], [0, -2], [0, 1], [5, 2.5], [15, 2.5], [20, -2]]", "polygon = [[-8, -2], [0, -2]]"),
    Mistake("scenario: starts for 2 of 5 drones", SC, "seed = 1", "seed = 1\nstart_positions = [[-7.0, 3.0], [-7.0, 5.0]]"),
    Mistake("scenario: bad slot assignment", SC, "seed = 1", 'seed = 1\nslot_assignment = "random"'),
    Mistake("scenario: unknown positioning grade", SC, 'grade = "rtk"', 'grade = "gnss"'),
]  # fmt: skip


def error_line(m: Mistake, tmp: Path) -> str:
    """What the loader prints for this mistake (`error: ...`), with `tmp`, where the copy is, left out."""
    path = tmp / m.file.name
    if m.old:
        text = m.file.read_text()
        if m.old not in text:
            raise ValueError(f"{m.file.name} no longer contains {m.old!r}: update the table's row {m.what!r}")
        path.write_text(text.replace(m.old, m.new, 1))
        if m.file.parent == FIELD_DIR and not (tmp / "obstacles").exists():
            shutil.copytree(FIELD_DIR / "obstacles", tmp / "obstacles")  # the config names it relatively
    try:
        load_scenario(path) if m.file.parent == DEFAULT_SCENARIO.parent else load_config(path)
    except UserError as exc:
        return f"error: {exc}".replace(f"{tmp}/", "")
    return "(loads: the table's mistake is not one)"


def changed_line(m: Mistake) -> str:
    if not m.old:
        return f"(no file {m.file.name})"
    return " / ".join(ln.strip() for ln in m.new.splitlines() if ln.strip()) or f"(deleted: {m.old.strip()})"


def table() -> str:
    """The markdown table, one row per mistake."""
    rows = ["| mistake | in the file | the one line printed (exit code 2) |", "|---|---|---|"]
    with tempfile.TemporaryDirectory(prefix="bad-input-") as tmp:
        for m in MISTAKES:
            cells = (m.what, f"`{changed_line(m)}`", f"`{error_line(m, Path(tmp))}`")
            rows.append("| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |")
    return "\n".join(rows) + "\n"


def main(argv: list[str] | None = None) -> int:
    argparse.ArgumentParser(prog="swarm-companion bench bad-input", description=__doc__.split("\n\n")[0]).parse_args(
        argv
    )
    print(table(), end="")
    return 0


if __name__ == "__main__":
    run_cli(main)
