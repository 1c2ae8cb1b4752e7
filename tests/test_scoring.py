"""Flight scoring from ground truth: the numbers a user reads in metrics.json mean what they say."""

from __future__ import annotations

import numpy as np

from companion.scenario import SCENARIO_DIR, load_scenario
from sim_bridge.scoring.metrics import ControllerTrace, score
from sim_bridge.scoring.truth import TruthTrack


def _track(position: np.ndarray, dt: float = 0.05) -> TruthTrack:
    T, n, _ = position.shape
    velocity = np.gradient(position, dt, axis=0)
    return TruthTrack(
        t=1000.0 + dt * np.arange(T),
        position=position,
        velocity=velocity,
        mode=np.full((T, n), "offboard", dtype=object),
        armed=np.ones((T, n), dtype=bool),
    )


def test_parallel_flight_in_formation_scores_perfect() -> None:
    sc = load_scenario(SCENARIO_DIR / "open-field.toml").with_drones(3)
    slots = sc.offsets()  # [forward, left] == ENU for u_ref = +x
    t = np.arange(0, 30.0, 0.05)
    x = -7.0 + 1.0 * t  # 1 m/s along +x, past the goal line x = 18 at t = 25
    pos = np.zeros((len(t), 3, 3))
    for i in range(3):
        pos[:, i, 0] = x + slots[i, 0]
        pos[:, i, 1] = 3.0 + slots[i, 1]
        pos[:, i, 2] = 5.0
    traces = [ControllerTrace(np.array([0.0]), np.array([1.0]), np.array([False]), None)] * 3
    m = score(_track(pos), sc, "test", traces)
    assert m["success"] and m["collisions"] == 0
    assert abs(m["mean_order"] - 1.0) < 1e-6
    assert abs(m["mean_speed_mps"] - 1.0) < 1e-3
    assert m["mean_formation_error_m"] < 1e-6
    assert m["acceleration_cost"] < 1e-6
    expected_sep = np.linalg.norm(slots[0] - slots[1])
    assert abs(m["min_separation_m"] - expected_sep) < 1e-6
    # the last drone to cross is the rear one, at x = 18 - min(forward offset)
    assert abs(m["travel_time_s"] - (25.0 - slots[:, 0].min())) < 0.06


def test_close_pair_and_wall_contact_are_collisions() -> None:
    sc = load_scenario(SCENARIO_DIR / "thesis-passage-1.toml").with_drones(2)
    t = np.arange(0, 10.0, 0.05)
    pos = np.zeros((len(t), 2, 3))
    pos[:, 0, 0] = -5.0 + t  # along y = 3 (the passage centre)
    pos[:, 0, 1] = 3.0
    pos[:, 1, 0] = -5.0 + t + 0.3  # 0.3 m ahead: closer than 2r = 0.4
    pos[:, 1, 1] = 3.0 - 0.4 * t  # drifts south into the lower wall (y = -2 .. 1 at x in 0..5)
    m = score(_track(pos), sc, "test", [None, None])
    assert not m["success"] and not m["reached_goal"]
    assert m["colliding_pairs"] == [[0, 1]] and m["wall_contacts"] == [1]
    assert m["collisions"] == 2
    assert m["min_separation_m"] < 0.4 and m["min_obstacle_clearance_m"] < 0.0
    assert m["mean_formation_error_m"] is None, "no controller trace, no formation error"


def test_steady_formation_error_skips_the_form_up_and_the_file_but_not_a_formation_never_formed() -> None:
    sc = load_scenario(SCENARIO_DIR / "open-field.toml").with_drones(3)
    slots = sc.offsets()
    t = np.arange(0, 30.0, 0.05)
    pos = np.zeros((len(t), 3, 3))
    for i in range(3):
        pos[:, i, 0] = -7.0 + t + slots[i, 0]
        pos[:, i, 1] = 3.0 + slots[i, 1]
    tick = np.arange(0, 30.0, 0.1)
    filing = (tick >= 15.0) & (tick < 17.0)  # every controller says single file for 2 s
    traces = [ControllerTrace(1000.0 + tick, np.where(filing, 0.0, 1.0), filing, 1.0)] * 3  # _track's clock
    track = _track(pos)
    track.position[t < 10.0, 0, 1] += 0.9  # still forming up
    track.position[(t >= 17.0) & (t < 20.5), 1, 0] -= 0.6  # re-forming after the file
    m = score(track, sc, "test", traces)
    assert m["mean_formation_error_m"] > 0.05
    assert m["steady_formation_error_m"] < 1e-9, "form-up, file and re-forming are not steady flight"

    track.position[:, 2, 1] += 0.9  # drone 2 never reaches its slot
    m = score(track, sc, "test", traces)
    assert m["steady_formation_error_m"] > 0.25, "a formation never formed is not excused"


def test_two_drones_holding_one_above_the_other_are_as_far_apart_as_they_really_are() -> None:
    """Separation is judged in 3-D, as collisions are: 0.6 m apart vertically over the same spot is 0.6 m, not a
    pair 0 m apart (the evaluation once printed 0.008 m for two drones holding 0.6 m apart past the goal)."""
    sc = load_scenario(SCENARIO_DIR / "open-field.toml").with_drones(2)
    t = np.arange(0, 10.0, 0.05)
    pos = np.zeros((len(t), 2, 3))
    pos[:, :, 0] = (-5.0 + t)[:, None]
    pos[:, :, 1] = 3.0
    pos[:, 0, 2], pos[:, 1, 2] = 5.0, 4.4
    m = score(_track(pos), sc, "test", [None, None])
    assert m["collisions"] == 0 and m["colliding_pairs"] == []
    assert abs(m["min_separation_m"] - 0.6) < 1e-9
