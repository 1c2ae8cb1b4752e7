"""`swarm-sil faults`: one default-scenario flight per fault kind, one Markdown row per fault.

A measurement, not a test: it prints what each fault did (collisions, minimum separation,
whether the drones still flying reached the goal, how a drone taken out came down, the time
to recover, the failsafes that fired) and writes `faults.md` and `faults.json` in its output
directory, each flight's own `metrics.json` under `<kind>/`.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

from companion.scenario import Scenario
from sim_bridge.sil.faults import parse_fault
from sim_bridge.sil.launcher import SilOptions, run_sil

# one fault per kind, timed for the default scenario: about 7 s after the start the swarm is in its
# mission; at 15 s it flies the wide part; the narrowing (x = 10..15) comes at about 30-40 s
DEFAULT_FAULTS = {
    "kill": "kill@15+3:drone=2",
    "partition": "partition@15+5:drone=4",
    "mavlink": "mavlink@15+4:drone=0",
    "gps": "gps@15+10:drone=1",
    "motor": "motor@15:drone=3,motor=1",
    "gust": "gust@12+8:speed=6,from_deg=0,turbulence=moderate",
    "liar": "liar@12+8:drone=2,offset=3",
    "bus": "bus@10+20:delay_ms=200,loss=0.3",
}
COLUMNS = ("fault", "outcome", "collisions", "min separation in the air [m]", "goal (drones flying)", "taken out: came down",
           "recovery [s]", "drift across [m]", "failsafes fired")  # fmt: skip


def _cell(v: object) -> str:
    return "—" if v is None or v == [] or v == {} else str(v).replace("|", "/")


def row(m: dict) -> list[str]:
    """One fault flight's metrics as the table's cells."""
    (fo,) = m["faults"]["per_fault"]
    down = "; ".join(
        f"drone {i}: " + (f"{d['impact_mps']} m/s, {'landed' if d['landed_safely'] else 'crashed'}" if d["down"]
                          else "still in the air")
        for i, d in (fo.get("came_down") or {}).items()
    )  # fmt: skip
    fired = fo.get("failsafes", []) + [f"vehicle {i + 1}: {e}" for i, ev in fo.get("autopilot_events", {}).items()
                                       for e in ev]  # fmt: skip
    sep = m["faults"]["min_separation_airborne_m"]
    return [
        fo["fault"],
        m.get("outcome", ""),
        _cell(m.get("collisions")),
        f"{sep:.2f}" if isinstance(sep, float) else _cell(sep),
        "yes" if m["faults"]["reached_goal_flying"] else "no",
        down or "—",
        _cell(fo.get("recovery_s")) if "recovery_s" in fo else "—",
        _cell(fo.get("cross_track_drift_m")),
        "; ".join(fired) or "none",
    ]


def table(rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in rows])


def run_matrix(
    scenario: Scenario,
    scenario_path: Path,
    out: Path,
    kinds: list[str],
    mavlink_base_port: int,
    zenoh_base_port: int,
    say: Callable[[str], None] = print,
) -> str:
    rows, flights = [], {}
    for kind in kinds:
        fault = parse_fault(DEFAULT_FAULTS[kind], scenario.swarm.drones)
        say(f"swarm-sil faults: {fault.spec} ...")
        m = run_sil(
            SilOptions(
                scenario=scenario,
                scenario_path=scenario_path,
                controller="prc",
                out=out / kind,
                mavlink_base_port=mavlink_base_port,
                zenoh_base_port=zenoh_base_port,
                faults=(fault,),
            )
        )
        flights[kind] = m
        rows.append(row(m))
        say("  " + " | ".join(rows[-1]))
    text = table(rows)
    (out / "faults.md").write_text(text + "\n")
    (out / "faults.json").write_text(json.dumps(flights, indent=2, default=str) + "\n")
    return text
