"""PFC (predictive formation control without reconfiguration): the PRC with reconfiguration off.

Registry and parameters, the same compiled solver as PRC, no reconfiguration where PRC
does reconfigure, and a closed-loop open-field flight in the in-process harness.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from companion.control.prc import PrcController
from companion.control.registry import CONTROLLERS, make_controller
from companion.control.types import NeighbourState, Observation, controller_setup
from companion.mission import FormationSpec, MissionSpec, VehicleSpec
from companion.scenario import load_scenario
from sim_bridge.eval.harness import fly

MISSION = MissionSpec(direction=(1.0, 0.0), speed=1.0, altitude=5.0, goal_line=22.0)
SETUP = controller_setup(0, 5, MISSION, FormationSpec(shape="pentagon", spacing=1.2), VehicleSpec(), 0.1)
OPEN = load_scenario(Path(__file__).resolve().parent.parent / "configs" / "scenarios" / "open-field.toml")


def _obs(t: float, points: np.ndarray, position=(0.0, 3.0, 5.0)) -> Observation:
    nbrs = tuple(
        NeighbourState(i, t, np.array([x + t, 3.0, 5.0]), np.array([1.0, 0.0, 0.0]), trajectory=np.zeros((0, 3)))
        for i, x in ((1, 1.0), (2, -1.0))
    )
    return Observation(t, np.array([position[0] + t, *position[1:]]), np.array([1.0, 0.0, 0.0]), nbrs, points)


def _walls(y_low: float, y_high: float) -> np.ndarray:
    x = np.linspace(-1.0, 6.0, 71)
    return np.vstack([np.column_stack([x, np.full_like(x, y_low)]), np.column_stack([x, np.full_like(x, y_high)])])


def test_registry_makes_pfc_from_the_prc_class_and_rejects_reconfiguration_params():
    assert "pfc" in CONTROLLERS
    c = make_controller("pfc", SETUP, {"w_track": 3.0})
    assert isinstance(c, PrcController) and c.name == "pfc"
    assert c.params.w_track == 3.0 and c.params.reconfigure is False
    assert make_controller("prc", SETUP).name == "prc" and make_controller("prc", SETUP).params.reconfigure
    for key, value in (("lam", 10.0), ("d_ref", 1.0), ("dbscan_eps", 0.3), ("block_range", 2.0), ("reconfigure", 1)):
        with pytest.raises(ValueError, match=key):
            make_controller("pfc", SETUP, {key: value})
    with pytest.raises(ValueError, match="w_track"):
        make_controller("pfc", SETUP, {"w_track": -1.0})


def test_pfc_shares_the_prc_compiled_solver():
    pfc, prc = make_controller("pfc", SETUP), make_controller("prc", SETUP)
    assert pfc.problem is prc.problem and pfc.solver.fn is prc.solver.fn  # one NLP, one library load


def test_in_a_narrow_corridor_pfc_keeps_the_full_formation_where_prc_goes_single_file():
    walls = _walls(2.5, 3.5)  # 1 m wide, well under lam * r
    face = np.column_stack([np.full(31, 1.5), np.linspace(3.3, 6.3, 31)])  # a facing wall: PRC's "blocked"
    pfc, prc = make_controller("pfc", SETUP), make_controller("prc", SETUP)
    for k in range(8):
        t = 0.1 * k
        d = pfc.decide(_obs(t, walls))
        assert d.mode == "formation" and d.kappa == 1.0 and d.status == "ok"
        assert d.diagnostics["width"] == pytest.approx(1.0, abs=0.05)  # estimated and reported, driving nothing
        assert np.all(np.isfinite(d.velocity)) and np.linalg.norm(d.velocity) <= SETUP.max_speed + 1e-9
        e = prc.decide(_obs(t, walls))
        assert e.mode == "tailgating" and e.kappa == 0.0
    d = make_controller("pfc", SETUP).decide(_obs(0.0, face, position=(0.0, 4.2, 5.0)))
    assert d.mode == "formation" and d.kappa == 1.0 and d.diagnostics["blocked"] == 0.0
    e = make_controller("prc", SETUP).decide(_obs(0.0, face, position=(0.0, 4.2, 5.0)))
    assert e.diagnostics["blocked"] == 1.0 and e.mode == "tailgating"


def test_open_field_closed_loop_flies_in_formation():
    f = fly(OPEN, "pfc", seed=1)
    m = f.metrics()
    assert m["controller"] == "pfc"
    assert f.done and m["reached_goal"] and m["success"] and m["collisions"] == 0
    assert np.all(f.modes == "formation") and np.all(f.kappas == 1.0)
    assert int(f.open_field_mask().sum()) >= 10
    assert f.open_field_formation_error() < 0.15
    assert f.min_separation() > 2 * OPEN.vehicle.radius
