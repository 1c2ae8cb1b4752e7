"""Issue 3 acceptance: PRC flies the thesis passages in closed loop (in-process harness).

(a) 5 drones, swarm.seed 1..10 on each passage in PASSAGES: no collision in any run
    (a pair closer than 2r, or a drone within r of a wall, as the scoring defines it),
    every drone past the goal line, mean formation error < 0.15 m over the open-field
    segments (`Flight.open_field_formation_error`: every drone in formation with kappa 1
    and no width estimate, skipping the first 10 s of form-up from the random start and
    the first 4 s of re-forming after the swarm left single file), over at least 1 s.
(b) passage 1: kappa 1 in the open, shrinking through the narrowing, single file in the
    1 m part (x 10..15; all 5 tailgating at once, lateral spread under 2r, ordered along
    u_ref with gaps over 2r), the full formation again after it.

CONTROLLER names the registry entry under test; set SWARM_ACCEPTANCE_CONTROLLER=erc to
check the baseline against the same bar.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from companion.flight.settings import SafetySection
from companion.scenario import load_scenario
from sim_bridge.eval.harness import Flight, fly_many

CONTROLLER = os.environ.get("SWARM_ACCEPTANCE_CONTROLLER", "prc")
SCENARIOS = Path(__file__).resolve().parent.parent / "configs" / "scenarios"
PASSAGES = ("thesis-passage-1", "thesis-passage-2")
SEEDS = list(range(1, 11))
MAX_OPEN_FIELD_ERROR = 0.15  # m
NARROW = (10.0, 15.0)  # x of the 1 m part of passage 1
TIME_LIMIT_S = 60.0  # simulated; the passages take ~33 s at 1 m/s, so a stuck swarm costs at most ~2 runs

_cache: dict[str, list[Flight] | str] = {}


def flights(passage: str) -> list[Flight]:
    """The 10 seeded flights of a passage, flown once per test session in a pool of 2 processes.

    A failure to fly (e.g. CONTROLLER not registered) is remembered, so each test fails at once.
    """
    if passage not in _cache:
        try:
            sc = load_scenario(SCENARIOS / f"{passage}.toml")
            assert sc.swarm.drones == 5
            # the controller alone (safety.filter = false, as for a flight test of a controller): what it
            # achieves by itself; `swarm-sil eval` measures it with the filter on, as it flies
            _cache[passage] = fly_many(
                sc, CONTROLLER, SEEDS, workers=2, time_limit=TIME_LIMIT_S, safety=SafetySection(filter=False)
            )
        except Exception as exc:
            _cache[passage] = f"{passage} with {CONTROLLER!r} did not fly: {type(exc).__name__}: {exc}"
    got = _cache[passage]
    if isinstance(got, str):
        pytest.fail(got)
    return got


def _why(f: Flight) -> str:
    m = f.metrics()
    keys = ("collisions", "colliding_pairs", "wall_contacts", "min_separation_m", "min_obstacle_clearance_m")
    return f"{f.scenario.name} seed {f.scenario.swarm.seed}: " + ", ".join(f"{k}={m[k]}" for k in keys)


# -- (a) safety, completion, formation in the open, 20/20 ------------------------------------


@pytest.mark.parametrize("passage", PASSAGES)
def test_no_collision_in_any_run(passage):
    bad = [_why(f) for f in flights(passage) if f.metrics()["collisions"]]
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("passage", PASSAGES)
def test_every_drone_passes_the_goal_line(passage):
    late = [f.scenario.swarm.seed for f in flights(passage) if not (f.done and f.metrics()["reached_goal"])]
    assert not late, f"{passage}: seeds {late} did not get every drone past the goal line"
    assert all(f.metrics()["success"] for f in flights(passage))


@pytest.mark.parametrize("passage", PASSAGES)
def test_formation_error_in_the_open_is_small(passage):
    ticks = {f.scenario.swarm.seed: int(f.open_field_mask().sum()) for f in flights(passage)}
    assert min(ticks.values()) >= 10, f"{passage}: under 1 s of open field after form-up: {ticks}"
    errs = {f.scenario.swarm.seed: f.open_field_formation_error() for f in flights(passage)}
    high = {s: round(e, 3) for s, e in errs.items() if e >= MAX_OPEN_FIELD_ERROR}
    assert not high, f"{passage}: open-field formation error >= {MAX_OPEN_FIELD_ERROR} m: {high}"


# -- (b) the reconfiguration sequence on passage 1 -------------------------------------------


def _tailgating(f: Flight) -> np.ndarray:
    return f.modes == "tailgating"


@pytest.mark.parametrize("seed", SEEDS)
def test_passage_1_full_formation_in_the_open(seed):
    f = flights(PASSAGES[0])[seed - 1]
    x = f.positions[..., 0]
    before = np.all(x < -3.5, axis=1)  # nothing within the 3 m sensing range yet
    assert before.any()
    assert np.all(f.kappas[before] == 1.0) and not _tailgating(f)[before].any()


@pytest.mark.parametrize("seed", SEEDS)
def test_passage_1_shrinks_in_the_narrowing_before_single_file(seed):
    f = flights(PASSAGES[0])[seed - 1]
    x = f.positions[..., 0]
    shrunk = (f.modes == "formation") & (f.kappas > 0.0) & (f.kappas < 1.0) & (x > -3.0) & (x < NARROW[0])
    assert shrunk.any(), "kappa never took a value between 0 and 1 in the narrowing"
    first_shrink = int(np.argmax(shrunk.any(axis=1)))
    all_file = np.all(_tailgating(f), axis=1)
    assert all_file.any() and first_shrink < int(np.argmax(all_file))
    # kappa does not grow back while the passage keeps narrowing (x < 3: still formation-wide)
    for i in range(f.kappas.shape[1]):
        k = f.kappas[(x[:, i] > -3.0) & (x[:, i] < NARROW[0]) & ~_tailgating(f)[:, i], i]
        assert np.all(np.diff(k) <= 0.05), f"drone {i}: kappa rose by {np.diff(k).max():.2f} in the narrowing"


@pytest.mark.parametrize("seed", SEEDS)
def test_passage_1_single_file_in_the_narrowest_part(seed):
    f = flights(PASSAGES[0])[seed - 1]
    sc, r = f.scenario, f.scenario.vehicle.radius
    x = f.positions[..., 0]
    inside = (x >= NARROW[0]) & (x <= NARROW[1])
    assert inside.any(axis=0).all(), "some drone never flew the narrow part"
    assert np.all(_tailgating(f)[inside]) and np.all(f.kappas[inside] == 0.0)
    # at some instant all five fly one behind the other along u_ref
    u = sc.mission.u_ref
    along = f.positions[..., :2] @ u
    lateral = f.positions[..., :2] @ np.array([-u[1], u[0]])
    gaps = np.diff(np.sort(along, axis=1), axis=1)
    file_ = np.all(_tailgating(f), axis=1) & (np.ptp(lateral, axis=1) < 2 * r) & np.all(gaps > 2 * r, axis=1)
    assert file_.any(), "never all five in single file"


@pytest.mark.parametrize("seed", SEEDS)
def test_passage_1_full_formation_again_after_it(seed):
    f = flights(PASSAGES[0])[seed - 1]
    x = f.positions[..., 0]
    out = np.all(x > NARROW[1], axis=1)
    restored = out & np.all((f.modes == "formation") & (f.kappas == 1.0), axis=1)
    assert restored.any(), "the swarm never went back to the full formation after the narrow part"
    # and stays so to the goal
    k = int(np.argmax(restored))
    assert np.all(f.kappas[k:] == 1.0) and not _tailgating(f)[k:].any()


# -- (c) as it flies: the safety filter on, passage 2 ----------------------------------------

FILTERED_LIMIT_S = 46.0  # the passage takes 31-43 s with the filter; a follower stuck beside the choke cost 15 s


def test_with_the_filter_on_no_follower_is_left_in_the_pocket_beside_passage_2s_choke():
    """Five drones, seeds 1..10, the filter on: every drone past the goal line within FILTERED_LIMIT_S, none in a
    wall. A follower whose leader had gone into the 1 m choke used to sit in the pocket beside its mouth, its
    leader's path beyond the wall's corner and no solver start leading round it (seeds 3 and 8: 48 and 51 s)."""
    if "filtered" not in _cache:
        sc = load_scenario(SCENARIOS / "thesis-passage-2.toml")
        _cache["filtered"] = fly_many(
            sc, CONTROLLER, SEEDS, workers=2, time_limit=TIME_LIMIT_S, safety=SafetySection(filter=True)
        )
    got = _cache["filtered"]
    assert not isinstance(got, str)
    slow = {f.scenario.swarm.seed: f.metrics()["travel_time_s"] for f in got if not f.done}
    slow |= {
        f.scenario.swarm.seed: t for f in got if (t := f.metrics()["travel_time_s"]) is None or t > FILTERED_LIMIT_S
    }
    assert not slow, f"passage 2 with the filter: seeds not through within {FILTERED_LIMIT_S} s: {slow}"
    bad = [_why(f) for f in got if f.metrics()["collisions"]]
    assert not bad, "\n".join(bad)
