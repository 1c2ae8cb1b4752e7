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


# The figures swarm-sim matches within issue 17's tolerances today (8 of 23; `swarm-companion bench px4-response`
# prints all of them). The others are still open: PX4's t90 and peaks come from single noisy traces of a slow
# creep, its stops run about 0.1 s longer (a latency in its chain swarm-sim does not have), and its 2 m/s step
# is slower than its 1 m/s one, which no linear loop does. These must not drift back.
MATCHED = (
    ("north_1", "t63_s"),
    ("north_1", "overshoot"),
    ("east_2", "overshoot"),
    ("stop_1", "stop_distance_m"),
    ("south_0.5", "t63_s"),
    ("stop_3", "stop_distance_m"),
    ("reverse_1", "t63_s"),
    ("up_0.5", "t63_s"),
)


def test_swarm_sim_holds_the_px4_sih_step_figures_it_matches(tmp_path: Path) -> None:
    median = load_summary(_reference() / "summary.json")["median"]
    flight = fly(tmp_path)
    checks = {(c.leg, c.figure): c for c in compare(flight.figures(), median)}
    failed = [checks[k].line() for k in MATCHED if not checks[k].ok]
    assert not failed, "swarm-sim vs PX4 SIH, per leg:\n" + "\n".join(failed)
    lo, hi = PX4_TAKEOFF_S
    assert lo * 0.8 <= flight.takeoff_s <= hi, f"takeoff to 5 m took {flight.takeoff_s:.1f} s, PX4 SIH {lo}-{hi} s"
