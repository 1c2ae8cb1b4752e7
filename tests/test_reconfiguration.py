"""kappa and mode from the passage width: the thesis law, filtered against noise."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from companion.control.formation import formation_offsets
from companion.control.prc import PrcController
from companion.control.reconfiguration import ReconfigParams, Reconfiguration, kappa_law
from companion.control.types import controller_setup
from companion.mission import FormationSpec, MissionSpec, VehicleSpec

R = 0.2
WF = 2.0 * 1.2 * np.sin(np.deg2rad(72.0))  # the 1.2 m pentagon's lateral extent, 2.28 m
DT = 0.1


def test_kappa_law_at_key_widths():
    assert kappa_law(None, WF, R) == 1.0
    assert kappa_law(WF + 2 * R, WF, R) == pytest.approx(1.0)
    assert kappa_law(10.0, WF, R) == 1.0
    assert kappa_law(2 * R + 0.5 * WF, WF, R) == pytest.approx(0.5)
    assert kappa_law(2.5, WF, R) == pytest.approx((2.5 - 0.4) / WF)
    assert kappa_law(0.1, WF, R) == 0.0
    assert kappa_law(1.0, 0.0, R) == 1.0  # a single file shape fits anything that is not a choke


def test_modes_follow_the_width():
    rc = Reconfiguration(R, WF)
    assert rc.update(3.0, DT) == ("formation", 1.0)
    mode, kappa = rc.update(2.5, DT)
    assert mode == "formation" and kappa == pytest.approx((2.5 - 0.4) / WF)
    assert rc.update(2.4, DT) == ("tailgating", 0.0)  # lambda r = 2.4 m: single file
    assert rc.update(1.0, DT) == ("tailgating", 0.0)
    assert rc.update(None, DT)[0] == "tailgating"  # one wide reading does not re-form
    for _ in range(6):
        mode, kappa = rc.update(None, DT)
    assert mode == "formation" and kappa == 1.0


def test_a_large_ring_goes_single_file_where_shrinking_would_crush_it():
    spec = FormationSpec(shape="pentagon", spacing=1.2)
    setup = controller_setup(0, 15, MissionSpec(direction=(1.0, 0.0), speed=1.0, altitude=5.0, goal_line=9.0),
                             spec, VehicleSpec(radius=R), DT)  # fmt: skip
    ring = PrcController(setup).reconf  # 15 slots 1.41 m apart, 6.7 m wide; PRC keeps drones 0.8 m apart
    assert kappa_law(4.0, ring.formation_width, R) * 1.41 < 0.8  # the thesis law would shrink it to 0.76 m gaps
    assert ring.update(4.0, DT) == ("tailgating", 0.0)
    pentagon = PrcController(replace(setup, drone_id=0, offsets=formation_offsets(spec, 5))).reconf
    assert pentagon.enter_width == pytest.approx(12.0 * R)  # five drones: the thesis' lambda r, as before
    assert pentagon.update(2.5, DT)[0] == "formation"


def test_width_oscillating_around_the_threshold_does_not_chatter():
    rc = Reconfiguration(R, WF)
    rng = np.random.default_rng(0)
    modes = []
    for k in range(200):
        w = 2.4 + (0.15 if k % 2 else -0.15) + rng.normal(0.0, 0.05)
        modes.append(rc.update(w, DT)[0])
    switches = sum(a != b for a, b in zip(modes, modes[1:], strict=False))
    assert switches <= 1
    assert modes[-1] == "tailgating"


def test_leaving_tailgating_needs_a_held_wide_passage():
    prm = ReconfigParams()
    rc = Reconfiguration(R, WF, prm)
    rc.update(2.0, DT)
    exit_w = prm.lam * R + prm.exit_band
    # wide readings interrupted every 3rd tick by a narrow one: stays in single file
    for k in range(50):
        assert rc.update(exit_w + 0.5 if k % 3 else exit_w - 0.1, DT)[0] == "tailgating"
    assert rc.update(exit_w - 0.1, DT)[0] == "tailgating"
    ticks = 0
    while rc.update(exit_w + 0.5, DT)[0] == "tailgating":
        ticks += 1
        assert ticks < 100
    assert (ticks + 1) * DT >= prm.exit_hold_s - 1e-9


def test_kappa_drops_at_once_and_regrows_at_the_rate_limit():
    prm = ReconfigParams(kappa_rise_rate=0.5)
    rc = Reconfiguration(R, WF, prm)
    _, k_low = rc.update(2.5, DT)
    assert k_low == pytest.approx((2.5 - 0.4) / WF)
    kappas = [rc.update(5.0, DT)[1] for _ in range(10)]
    steps = np.diff([k_low, *kappas])
    assert np.all(steps <= prm.kappa_rise_rate * DT + 1e-12)
    assert kappas[-1] == 1.0


def test_noisy_width_in_the_shrink_band_keeps_kappa_smooth():
    rc = Reconfiguration(R, WF)
    rng = np.random.default_rng(1)
    kappas = [rc.update(2.6 + rng.normal(0.0, 0.05), DT)[1] for _ in range(200)]
    rises = np.diff(kappas)
    assert np.all(rises <= 0.5 * DT + 1e-12)
    # the lower envelope of the law: conservative, never above what the mean width allows
    assert np.mean(kappas[20:]) <= kappa_law(2.6, WF, R)


def test_params_are_checked():
    with pytest.raises(ValueError):
        ReconfigParams(lam=2.0)
    with pytest.raises(ValueError):
        ReconfigParams(kappa_rise_rate=0.0)
