"""`swarm-sil eval`: a tiny grid writes its tables, and they agree with the flights and with fly()."""

from __future__ import annotations

import math

import pytest

from companion.scenario import load_scenario
from sim_bridge import evaluate
from sim_bridge.harness import fly
from sim_bridge.sil import cli


def _close(got: str, want) -> bool:
    if want is None:
        return got == ""
    return float(got) == pytest.approx(float(want), rel=1e-12, abs=1e-12)


@pytest.fixture(scope="module")
def grid(tmp_path_factory):
    out = tmp_path_factory.mktemp("eval")
    argv = ["eval", "--scenarios", "open-field", "--controllers", "erc,prc", "--seeds", "1-2"]
    with pytest.raises(SystemExit) as exit_:
        cli.main([*argv, "--plant", "ideal", "--out", str(out), "--workers", "2"])
    assert exit_.value.code == 0
    return out


def test_a_grid_writes_the_flights_and_the_tables(grid):
    flights = evaluate.read_csv(grid / "flights.csv")
    cells = evaluate.read_csv(grid / "table.csv")
    assert [(r["controller"], r["seed"]) for r in flights] == [("erc", "1"), ("erc", "2"), ("prc", "1"), ("prc", "2")]
    assert {r["plant"] for r in flights} == {"ideal"} and {r["scenario"] for r in flights} == {"open-field"}
    assert [c["controller"] for c in cells] == ["erc", "prc"]
    md = (grid / "table.md").read_text().splitlines()
    assert md[0].startswith("| scenario | controller | plant | success | order |") and len(md) == 4
    assert "| open-field | erc | ideal | 2/2 |" in md[2] and "| open-field | prc | ideal | 2/2 |" in md[3]
    assert all(r["success"] == "True" and r["min_obstacle_clearance_m"] == "" for r in flights)  # no walls


def test_the_table_is_recomputed_from_the_flights(grid):
    flights = evaluate.read_csv(grid / "flights.csv")
    for cell in evaluate.read_csv(grid / "table.csv"):
        rs = [r for r in flights if r["controller"] == cell["controller"]]
        ok = [r for r in rs if r["success"] == "True"]
        assert int(cell["flights"]) == len(rs) and int(cell["successes"]) == len(ok)
        assert float(cell["success_rate"]) == len(ok) / len(rs)
        for key in evaluate.MEAN_KEYS:
            assert _close(cell[key], sum(float(r[key]) for r in rs) / len(rs)), key
        assert _close(cell["travel_time_s"], sum(float(r["travel_time_s"]) for r in ok) / len(ok))
        assert _close(cell["min_separation_m"], min(float(r["min_separation_m"]) for r in rs))
        assert cell["min_obstacle_clearance_m"] == ""
        assert _close(cell["solve_ms_p99"], max(float(r["solve_ms_p99"]) for r in rs))
        p50 = sorted(float(r["solve_ms_p50"]) for r in rs)
        assert _close(cell["solve_ms_p50"], (p50[0] + p50[1]) / 2.0)  # median of two
        assert 0.0 < float(cell["solve_ms_p50"]) <= float(cell["solve_ms_p99"])


def test_a_flight_flown_again_scores_the_same(grid):
    row = next(r for r in evaluate.read_csv(grid / "flights.csv") if r["controller"] == "erc" and r["seed"] == "2")
    scenario = load_scenario(cli.resolve_scenario("open-field"))
    m = fly(scenario, "erc", seed=2, tau=0.0).metrics()  # the ideal plant, deterministic for a seed
    for key in evaluate.METRIC_KEYS:
        want = m[key]
        if isinstance(want, bool) or isinstance(want, int):
            assert row[key] == str(want), key
        else:
            assert _close(row[key], want), key
    assert math.isfinite(float(row["travel_time_s"]))


@pytest.mark.parametrize(
    ("flags", "names"),
    [
        (["--scenarios", "nowhere"], "--scenarios"),
        (["--controllers", "erc,mpc9000"], "--controllers"),
        (["--seeds", "5-2"], "--seeds"),
        (["--seeds", "one"], "--seeds"),
        (["--plant", "rubber"], "--plant"),
        (["--workers", "0"], "--workers"),
    ],
)
def test_bad_flags_are_one_line_and_exit_2(flags, names, capsys, tmp_path):
    with pytest.raises(SystemExit) as exit_:
        cli.main(["eval", *flags, "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip().splitlines()
    assert exit_.value.code == 2 and len(err) == 1 and names in err[0]
    assert not (tmp_path / "out").exists()  # refused before anything flew


def test_the_jsbsim_plant_flies_the_simulators_vehicles():
    scenario = load_scenario(cli.resolve_scenario("open-field"))
    row = evaluate.run_job(evaluate.Job(scenario, "erc", "jsbsim", 1, time_limit=8.0))
    m = row.metrics
    assert row.plant == "jsbsim" and not m["reached_goal"] and m["travel_time_s"] is None  # 8 s: not there yet
    assert m["collisions"] == 0 and m["min_separation_m"] > 0.4
    assert 0.3 < m["mean_speed_mps"] < 1.6 and m["mean_order"] > 0.5  # airborne in offboard and forming up
    ideal = evaluate.run_job(evaluate.Job(scenario, "erc", "ideal", 1, time_limit=8.0))
    assert ideal.metrics["acceleration_cost"] != m["acceleration_cost"]  # another plant
