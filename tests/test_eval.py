"""`swarm-sil eval`: a tiny grid writes its tables, logs and report, and the numbers agree with the logs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from companion.scenario import load_scenario, resolve_scenario
from sim_bridge.eval import grid as evaluate
from sim_bridge.eval.logged import load_flight
from sim_bridge.scoring.metrics import score
from sim_bridge.sil import cli

# a short corridor (11 m to the goal from the start area, walls on both sides): the grid stays cheap
CORRIDOR = """
name = "corridor"
[mission]
direction = [1.0, 0.0]
speed = 1.0
altitude = 5.0
goal_line = 4.0
timeout_s = 60.0
[formation]
shape = "pentagon"
spacing = 1.2
[swarm]
drones = 5
start_center = [-7.0, 3.0]
start_spread = 1.5
[[obstacles]]
polygon = [[-10, -2], [10, -2], [10, -1], [-10, -1]]
[[obstacles]]
polygon = [[-10, 7], [10, 7], [10, 8], [-10, 8]]
"""
PNG = b"\x89PNG\r\n\x1a\n"


def _eval(tmp: Path, *flags: str) -> Path:
    (tmp / "corridor.toml").write_text(CORRIDOR)
    out = tmp / "out"
    with pytest.raises(SystemExit) as exit_:
        cli.main(["eval", "--scenarios", str(tmp / "corridor.toml"), "--plant", "ideal", "--out", str(out), *flags])
    assert exit_.value.code == 0
    return out


@pytest.fixture(scope="module")
def grid(tmp_path_factory):
    return _eval(tmp_path_factory.mktemp("eval"), "--controllers", "erc,prc", "--seeds", "1-2", "--workers", "2")


def _images(report: Path) -> list[str]:
    page = (report / "index.html").read_text()
    names = sorted(p.name for p in report.glob("*.png"))
    for name in names:
        assert (report / name).read_bytes()[:8] == PNG and f'src="{name}"' in page, name
    return names


def test_a_grid_writes_the_flights_the_tables_and_the_report(grid):
    flights = evaluate.read_csv(grid / "flights.csv")
    cells = evaluate.read_csv(grid / "table.csv")
    assert [(r["controller"], r["seed"]) for r in flights] == [("erc", "1"), ("erc", "2"), ("prc", "1"), ("prc", "2")]
    assert {(r["plant"], r["scenario"], r["drones"], r["ended"]) for r in flights} == {
        ("ideal", "corridor", "5", "goal")
    }
    assert all(r["success"] == "True" and float(r["min_obstacle_clearance_m"]) > 0.0 for r in flights)
    assert [c["controller"] for c in cells] == ["erc", "prc"]
    md = (grid / "table.md").read_text().splitlines()
    assert md[0].startswith("| scenario | controller | plant | drones | success | order |") and len(md) == 4
    assert "| corridor | erc | ideal | 5 | 2/2 |" in md[2] and "| corridor | prc | ideal | 5 | 2/2 |" in md[3]
    # the report: Fig. 4.5, the trajectories and the solve times, shown by index.html with the table
    assert _images(grid / "report") == ["performance-corridor.png", "solve_times.png", "trajectories-corridor.png"]
    page = (grid / "report" / "index.html").read_text()
    assert "<th>formation err [m]</th>" in page and "<td>prc</td>" in page and page.count("<td>2/2</td>") == 2


def test_the_numbers_agree_with_the_logged_trajectories(grid):
    for row in evaluate.read_csv(grid / "flights.csv"):
        path = grid / row["log"]
        assert path.name == f"corridor-{row['controller']}-ideal-s{row['seed']}.npz"
        f = load_flight(path)
        assert f.scenario.swarm.seed == int(row["seed"]) and f.ended == row["ended"]
        m = score(f.track, f.scenario, row["controller"], f.traces, tau=f.dt)  # the scoring, from the log alone
        for key in evaluate.METRIC_KEYS:
            assert row[key] == evaluate._csv_value(m[key]), key  # to the last bit
        ms = f.solve_ms()
        assert float(row["solve_ms_p50"]) == np.percentile(ms, 50) and float(row["solve_ms_p99"]) == np.percentile(
            ms, 99
        )
        # and the log is the truth: by brute force from its raw arrays
        raw = np.load(path)
        p, t = raw["position"], raw["t"]
        assert p.dtype == np.float64 and p.shape[1:] == (5, 3)
        pairs = [np.linalg.norm(p[:, i] - p[:, j], axis=1).min() for i in range(5) for j in range(i + 1, 5)]  # 3-D
        assert float(row["min_separation_m"]) == min(pairs)
        arrived = int(np.argmax(np.all(p[:, :, 0] >= 4.0, axis=1)))
        assert float(row["travel_time_s"]) == t[arrived] - t[0]


def test_the_table_is_recomputed_from_the_flights(grid):
    flights = evaluate.read_csv(grid / "flights.csv")
    for cell in evaluate.read_csv(grid / "table.csv"):
        rs = [r for r in flights if r["controller"] == cell["controller"]]
        ok = [r for r in rs if r["success"] == "True"]
        assert int(cell["flights"]) == len(rs) and int(cell["successes"]) == len(ok) and cell["drones"] == "5"
        assert float(cell["success_rate"]) == len(ok) / len(rs)
        for key in evaluate.MEAN_KEYS:  # over the flights where the metric is defined; none: the cell is empty too
            defined = [float(r[key]) for r in rs if r[key] != ""]
            if not defined:
                assert cell[key] == "", key
                continue
            assert float(cell[key]) == pytest.approx(sum(defined) / len(defined), rel=1e-12), key
        assert float(cell["travel_time_s"]) == pytest.approx(sum(float(r["travel_time_s"]) for r in ok) / len(ok))
        for key in ("min_separation_m", "min_obstacle_clearance_m"):
            assert float(cell[key]) == min(float(r[key]) for r in rs), key
        assert float(cell["solve_ms_p99"]) == max(float(r["solve_ms_p99"]) for r in rs)
        p50 = sorted(float(r["solve_ms_p50"]) for r in rs)
        assert float(cell["solve_ms_p50"]) == pytest.approx((p50[0] + p50[1]) / 2.0)  # median of two
        assert 0.0 < float(cell["solve_ms_p50"]) <= float(cell["solve_ms_p99"])


def test_a_swarm_size_sweep_flies_each_size_and_plots_the_effect(tmp_path):
    out = _eval(
        tmp_path, "--controllers", "erc", "--seeds", "3", "--drones", "3,4", "--time-limit", "6", "--workers", "1"
    )
    flights = evaluate.read_csv(out / "flights.csv")
    assert [(r["drones"], r["ended"], r["log"]) for r in flights] == [
        ("3", "time limit", "flights/corridor-erc-ideal-s3-n3.npz"),
        ("4", "time limit", "flights/corridor-erc-ideal-s3-n4.npz"),
    ]
    assert [load_flight(out / r["log"]).track.position.shape[1] for r in flights] == [3, 4]
    assert [c["drones"] for c in evaluate.read_csv(out / "table.csv")] == ["3", "4"]
    assert "swarm_size.png" in _images(out / "report") and "performance-corridor-n4.png" in _images(out / "report")


@pytest.mark.parametrize(
    ("flags", "names"),
    [
        (["--scenarios", "nowhere"], "--scenarios"),
        (["--controllers", "erc,mpc9000"], "--controllers"),
        (["--seeds", "5-2"], "--seeds"),
        (["--seeds", "one"], "--seeds"),
        (["--plant", "rubber"], "--plant"),
        (["--workers", "0"], "--workers"),
        (["--drones", "0"], "--drones"),
        (["--drones", "65"], "--drones"),
        (["--drones", "x"], "--drones"),
        (["--drones", "5-2"], "--drones"),
        (["--scenarios", "{starts}", "--drones", "7"], "--drones"),  # five explicit starts cannot hold seven
    ],
)
def test_bad_flags_are_one_line_and_exit_2(flags, names, capsys, tmp_path):
    starts = tmp_path / "starts.toml"
    start_positions = [[-7.0, float(y)] for y in range(5)]
    starts.write_text(CORRIDOR.replace("start_spread = 1.5", f"start_positions = {start_positions}"))
    with pytest.raises(SystemExit) as exit_:
        cli.main(["eval", *(f.format(starts=starts) for f in flags), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip().splitlines()
    assert exit_.value.code == 2 and len(err) == 1 and names in err[0], err
    assert not (tmp_path / "out").exists()  # refused before anything flew


def test_the_jsbsim_plant_flies_the_simulators_vehicles():
    scenario = load_scenario(resolve_scenario("open-field"))
    row = evaluate.run_job(evaluate.Job(scenario, "erc", "jsbsim", 1, time_limit=8.0))
    m = row.metrics
    assert row.plant == "jsbsim" and not m["reached_goal"] and m["travel_time_s"] is None  # 8 s: not there yet
    assert row.ended == "time limit" and row.log == ""
    assert m["collisions"] == 0 and m["min_separation_m"] > 0.4
    assert 0.3 < m["mean_speed_mps"] < 1.6 and m["mean_order"] > 0.5  # airborne in offboard and forming up
    ideal = evaluate.run_job(evaluate.Job(scenario, "erc", "ideal", 1, time_limit=8.0))
    assert ideal.metrics["acceleration_cost"] != m["acceleration_cost"]  # another plant
