"""Every fault class in a short real SIL flight (simulator + 5 companion processes, real sockets).

Two flights, several faults each on different drones (and at different times), so each
outcome is told apart:
- flight 1: drone 2's companion killed and restarted (it must rejoin), drone 1's GPS lost
  (PX4 lands it), drone 0's MAVLink link cut (its autopilot leaves offboard; it must rejoin);
- flight 2: drone 3 loses a motor (a quad on three rotors falls), drone 4 is cut off the bus
  (its companion's failsafe holds it; it must rejoin), drone 2 publishes false positions, a gust
  with turbulence hits everyone, and the whole bus is delayed and lossy.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from companion.flight_records import read_flight_log
from companion.scenario import SCENARIO_DIR

FLIGHT_1, FLIGHT_2 = 11000, 12000  # this file owns UDP/TCP 11447..11600 and 12447..12600 (below the ephemeral range)
# the bundled open field (25 m of mission); the faults come some 30 s after the operator's start, when PX4's
# takeoffs (9-16 s) and assembling are over, and leave a killed or cut-off drone the time to rejoin before the goal
SCENARIO = (SCENARIO_DIR / "open-field.toml").read_text()


def fly(out: Path, base: int, faults: list[str]) -> tuple[dict, str]:
    flags = [x for f in faults for x in ("--fault", f)]
    out.mkdir(parents=True, exist_ok=True)
    scenario = out / "short-field.toml"
    scenario.write_text(SCENARIO)
    proc = subprocess.run(
        [sys.executable, "-m", "sim_bridge.sil.cli", "run", str(scenario), "--out", str(out / "run"), *flags,
         "--mavlink-base-port", str(base + 540), "--zenoh-base-port", str(base + 447)],
        capture_output=True, text=True, timeout=280,
    )  # fmt: skip
    metrics = json.loads((out / "run" / "metrics.json").read_text())
    return metrics, f"{json.dumps(metrics.get('faults'), indent=1)}\n{proc.stdout}\n{proc.stderr}"


def per_fault(metrics: dict, kind: str) -> dict:
    return next(r for r in metrics["faults"]["per_fault"] if r["kind"] == kind)


def phases_after(logs: Path, drone: int, t: float) -> list[str]:
    return [
        r["phase"] for r in read_flight_log(logs / f"drone-{drone}-flight.jsonl") if r["kind"] == "phase" and r["t"] > t
    ]


def in_order(wanted: list[str], seen: list[str]) -> bool:
    """`wanted` is a subsequence of `seen`."""
    it = iter(seen)
    return all(w in it for w in wanted)


def events(metrics: dict, what: str, drone: int) -> list[dict]:
    return [e for e in metrics["faults"]["events"] if e["what"] == what and e["drone"] == drone]


@pytest.mark.timeout(300)
def test_killed_companion_and_cut_link_rejoin_and_gps_loss_lands(tmp_path: Path) -> None:
    m, why = fly(tmp_path, FLIGHT_1, ["kill@30+3:drone=2", "gps@30+10:drone=1", "mavlink@32+4:drone=0"])
    assert m["collisions"] == 0, why
    # the drones still flying reached the goal; the one without GPS is not expected there
    assert m["faults"]["flying"] == [0, 2, 3, 4] and m["faults"]["reached_goal_flying"] is True, why
    logs = tmp_path / "run" / "logs"
    start = m["start"]["started_at"]
    # killed: the autopilot's own failsafe took the vehicle; the restarted companion waited, got the
    # operator's start, flew the mission again and was back in its slot
    kill = per_fault(m, "kill")
    assert "offboard setpoints lost -> posctl" in kill["autopilot_events"]["2"], why
    (restart,) = events(m, "companion restarted", 2)
    assert ["wait_healthy", "wait_start", "priming", "entering_offboard", "assembling", "mission"] == phases_after(
        logs, 2, restart["t"]
    )[:6], why
    assert any(e["accepted"] for e in events(m, "operator start", 2)), why
    assert kill["recovery_s"] is not None, why
    # link cut: the companion noticed, the autopilot left offboard, and after the link came back
    # the drone flew again only on the operator's start, then rejoined
    link = per_fault(m, "mavlink")
    assert "drone 0 link_lost: autopilot heartbeat lost: not commanding" in link["failsafes"], why
    assert "offboard setpoints lost -> posctl" in link["autopilot_events"]["0"], why
    assert in_order(
        ["link_lost", "wait_start", "priming", "entering_offboard", "assembling", "mission"],
        phases_after(logs, 0, start),
    )
    assert link["recovery_s"] is not None, why
    # GPS lost: PX4's failsafe lands the vehicle (a soft touchdown), the companion is hands off
    gps = per_fault(m, "gps")
    assert "position lost -> land" in gps["autopilot_events"]["1"], why
    assert any(f.startswith("drone 1 overridden: vehicle left offboard for land") for f in gps["failsafes"]), why
    assert gps["came_down"]["1"]["down"] and gps["came_down"]["1"]["landed_safely"], why


@pytest.mark.timeout(300)
def test_motor_loss_partition_liar_gust_and_bus_faults(tmp_path: Path) -> None:
    m, why = fly(
        tmp_path,
        FLIGHT_2,
        [
            "motor@32:drone=3,motor=1",
            "partition@32+4:drone=4",
            "liar@34+6:drone=2,offset=2",
            "gust@28+6:speed=5,from_deg=0,turbulence=moderate",
            "bus@28+24:delay_ms=150,loss=0.2",
        ],
    )
    assert m["collisions"] == 0, why
    assert m["faults"]["flying"] == [0, 1, 2, 4] and m["faults"]["reached_goal_flying"] is True, why
    logs = tmp_path / "run" / "logs"
    # a motor off: the quad falls; it hits the ground far harder than a landing (as a PX4 quad would)
    motor = per_fault(m, "motor")
    assert "failure injected: motor1 off" in motor["autopilot_events"]["3"], why
    down = motor["came_down"]["3"]
    assert down["down"] and not down["landed_safely"] and down["impact_mps"] > 2.0, why
    # partition: cut off, drone 4's own failsafe held it; after the partition the operator's start
    # brought it back into the formation
    part = per_fault(m, "partition")
    assert "drone 4 failsafe: every neighbour lost: hold" in part["failsafes"], why
    assert any(e["accepted"] for e in events(m, "operator start", 4)), why
    assert part["recovery_s"] is not None, why
    # the gust (from the north) reached every vehicle, pushed the formation south and was taken back;
    # the liar and the lossy bus were carried out
    assert per_fault(m, "gust")["cross_track_drift_m"] < -0.2, why
    assert len([e for e in m["faults"]["events"] if e["fault"].startswith("gust") and e["accepted"]]) == 10, why
    shutdown = {i: [r for r in read_flight_log(logs / f"drone-{i}-flight.jsonl") if r["kind"] == "shutdown"][-1]
                for i in range(5)}  # fmt: skip
    assert shutdown[2]["bus"]["fault_lied"] > 40, why
    assert all(shutdown[i]["bus"]["fault_lost"] > 0 and shutdown[i]["bus"]["fault_delayed"] > 0 for i in (0, 1, 2)), why
