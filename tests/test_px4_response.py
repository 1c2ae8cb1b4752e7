"""swarm-sim answers a velocity step as PX4 v1.16.0 SIH does (issue 17): the reference legs flown over MAVLink.

The reference is `$PX4_SIH_DIR/reference` (default `<repo>/../shared/px4-sih/reference`):
summary.json's `median` (EKF-settings runs) and the recordings it was computed from. One
metric code (`sim_bridge.scoring.step_response`) scores both sides, and the first test
checks that it reproduces the summary from the recordings. A missing reference fails,
naming the path.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from companion.errors import UserError
from sim_bridge.bench.px4_response import PX4_TAKEOFF_S, fly, px4_median, reference_dir
from sim_bridge.scoring.step_response import compare, leg_figures, load_summary, reference_trace

FIGURES = ("t63_s", "t90_s", "peak_along", "end_speed_along", "stop_distance_m")
SAMPLE_S = 0.03  # the recordings' 50 Hz rows arrive with jitter: a crossing time can move by a row


def _reference() -> Path:
    try:
        px4_median()
    except UserError as exc:
        pytest.fail(str(exc))
    return reference_dir()


def test_metric_code_reproduces_the_reference_summary() -> None:
    ref = _reference()
    summary = load_summary(ref / "summary.json")
    for run in summary["runs"] + summary["runs_stock"]:
        ours = leg_figures(reference_trace(ref / run["file"]))
        for leg in run["legs"]:
            mine = ours[leg["leg"]]
            for key in FIGURES:
                want, got = leg.get(key), getattr(mine, key)
                where = f"{run['file']} {leg['leg']} {key}"
                assert (want is None) == (got is None), f"{where}: summary {want}, metric code {got}"
                if want is not None:
                    tol = SAMPLE_S if key.endswith("_s") else 0.001
                    assert abs(got - want) <= tol, f"{where}: summary {want}, metric code {got:.4f}"


def test_swarm_sim_step_response_matches_px4_sih(tmp_path: Path) -> None:
    median = load_summary(_reference() / "summary.json")["median"]
    flight = fly(tmp_path)
    checks = compare(flight.figures(), median)
    failed = [c.line() for c in checks if not c.ok]
    assert not failed, "swarm-sim vs PX4 SIH, per leg:\n" + "\n".join(failed)
    lo, hi = PX4_TAKEOFF_S
    assert lo * 0.8 <= flight.takeoff_s <= hi, f"takeoff to 5 m took {flight.takeoff_s:.1f} s, PX4 SIH {lo}-{hi} s"
