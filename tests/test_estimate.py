"""The estimate-error grades against PX4 v1.16.0 SIH's own estimate error (../shared/px4-sih/reference).

The reference figures are computed from the recordings here (estimate minus truth, horizontal,
the constant offset between PX4's local origin and the first truth fix removed) and must first
reproduce summary.json's; each grade's generated error must then fall within the spread of its
reference runs (widened by 15 % for the percentiles, x1.6 for the autocorrelation time).
"""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path

import numpy as np
import pytest

from companion.scenario import PositioningSpec
from sim_bridge.sim.estimate import GRADES, EstimateError

ROOT = Path(__file__).resolve().parent.parent
PX4_SIH = Path(os.environ.get("PX4_SIH_DIR", ROOT.parent / "shared" / "px4-sih"))
REFERENCE = PX4_SIH / "reference"
RUNS = {"gps": "velocity-steps-ekf-{}.csv", "gps-stock": "velocity-steps-stock-{}.csv"}
DT = 0.02  # 50 Hz, as LOCAL_POSITION_NED in the recordings
PCT_TOL = 0.15
ACT_TOL = 1.6


def _act(x: np.ndarray, dt: float) -> float:
    """Autocorrelation time: the first lag where the autocorrelation falls below 1/e, s."""
    x = x - x.mean()
    n = len(x)
    f = np.fft.rfft(x, 2 * n)
    ac = np.fft.irfft(f * np.conj(f))[:n]
    return float(np.argmax(ac / ac[0] < np.exp(-1.0)) * dt)


def _figures(pos_err: np.ndarray, vel_err: np.ndarray, dt: float) -> dict[str, float]:
    """pos_err, vel_err: (N, 2) horizontal errors."""
    p = np.linalg.norm(pos_err, axis=1)
    v = np.linalg.norm(vel_err, axis=1)
    return {
        "position_err_m_p50": float(np.percentile(p, 50)),
        "position_err_m_p95": float(np.percentile(p, 95)),
        "velocity_err_mps_p50": float(np.percentile(v, 50)),
        "position_act_s": float(np.mean([_act(pos_err[:, k], dt) for k in range(2)])),
    }


def _reference(grade: str) -> list[dict[str, float]]:
    summary_key = {"gps": "runs", "gps-stock": "runs_stock"}[grade]
    assert REFERENCE.is_dir(), f"{REFERENCE}: the PX4 SIH reference recordings are missing (set PX4_SIH_DIR)"
    summary = {
        r["file"]: r["estimate_vs_truth"] for r in json.loads((REFERENCE / "summary.json").read_text())[summary_key]
    }
    out = []
    for k in (1, 2, 3):
        name = RUNS[grade].format(k)
        with (REFERENCE / name).open(newline="") as f:
            rows = list(csv.DictReader(f))
        col = {key: np.array([float(r[key]) for r in rows]) for key in rows[0] if key != "leg"}
        pos = np.column_stack([col["n"] - col["truth_n"], col["e"] - col["truth_e"]])
        pos -= pos.mean(axis=0)  # PX4's local origin is not the first truth fix
        vel = np.column_stack([col["vn"] - col["truth_vn"], col["ve"] - col["truth_ve"]])
        fig = _figures(pos, vel, float(np.median(np.diff(col["tb_s"]))))
        for key, value in summary[name].items():
            if key != "velocity_err_mps_p95":
                assert fig[key] == pytest.approx(value, abs=0.002), f"{name} {key}: summary.json not reproduced"
        out.append(fig)
    return out


def _generate(grade: str, seed: int, seconds: float = 600.0) -> tuple[np.ndarray, np.ndarray]:
    e = EstimateError(GRADES[grade], (seed, 0))
    pos, vel = [], []
    for _ in range(int(seconds / DT)):
        e.step(DT)
        pos.append(e.position)
        vel.append(e.velocity)
    return np.array(pos), np.array(vel)


@pytest.mark.parametrize("grade", ["gps", "gps-stock"])
def test_grade_matches_px4_sih_estimate_error(grade):
    ref = _reference(grade)
    for seed in (1, 2):
        pos, vel = _generate(grade, seed)
        got = _figures(pos[:, :2], vel[:, :2], DT)
        for key, value in got.items():
            lo, hi = min(r[key] for r in ref), max(r[key] for r in ref)
            tol = ACT_TOL if key.endswith("act_s") else 1.0 + PCT_TOL
            assert lo / tol <= value <= hi * tol, f"{grade} seed {seed} {key} {value:.3f}: PX4 SIH {lo:.3f}-{hi:.3f}"
        # correlated like an estimator's error, not white noise at the sample rate
        assert got["position_act_s"] > 25 * DT


def test_rtk_is_centimetres_and_ideal_is_none():
    pos, vel = _generate("rtk", 1, 120.0)
    h = np.linalg.norm(pos[:, :2], axis=1)
    assert 0.005 < np.percentile(h, 50) < 0.02 and np.percentile(h, 95) < 0.04
    assert np.percentile(np.linalg.norm(vel[:, :2], axis=1), 95) < 0.06
    pos, vel = _generate("ideal", 1, 5.0)
    assert not pos.any() and not vel.any()


def test_deterministic_per_seed_and_different_between_vehicles():
    a, _ = _generate("gps", 7, 20.0)
    b, _ = _generate("gps", 7, 20.0)
    c, _ = _generate("gps", 8, 20.0)
    assert np.array_equal(a, b) and not np.allclose(a, c)


def test_scenario_grades_are_the_models():
    assert set(PositioningSpec.model_fields["grade"].annotation.__args__) == set(GRADES)
