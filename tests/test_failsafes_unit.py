"""The companion's failsafe rules on an explicit clock: which fires, in which order, after how long."""

from __future__ import annotations

import numpy as np

from companion.flight.failsafes import BRAKE, Failsafes, SafetyLimits

FENCE = np.array([[-10.0, -10.0], [10.0, -10.0], [10.0, 10.0], [-10.0, 10.0]])
LIMITS = SafetyLimits(FENCE, 1.0, 20.0, 20.0, "rtl", "hold", 2.0)
HOME = np.array([0.0, 0.0, 5.0])


def test_nothing_wrong_nothing_fires():
    assert Failsafes(LIMITS, 3).check(0.0, HOME, 80.0, 2, True) is None


def test_battery_first_then_fence_then_altitude():
    f = Failsafes(LIMITS, 3)
    outside = np.array([12.0, 0.0, 25.0])
    assert f.check(0.0, outside, 10.0, 2, True).kind == "rtl"  # the most severe wins
    assert f.check(0.0, outside, 80.0, 2, True).why.startswith("geofence left")
    assert f.check(0.0, np.array([0.0, 0.0, 25.0]), None, 2, True).why.startswith("altitude 25.0 m outside")


def test_failing_controller_brakes_then_holds_and_recovery_resets():
    f = Failsafes(LIMITS, 1)
    assert f.check(0.0, HOME, None, 0, False).kind == BRAKE
    assert f.check(1.9, HOME, None, 0, False).kind == BRAKE
    assert f.check(2.1, HOME, None, 0, True) is None  # recovered in time
    assert f.check(3.0, HOME, None, 0, False).kind == BRAKE
    assert f.check(5.1, HOME, None, 0, False).kind == "hold"


def test_neighbours_lost_only_after_having_had_some_and_per_config():
    f = Failsafes(LIMITS, 3)
    assert f.check(0.0, HOME, None, 0, True) is None  # none yet: still forming the swarm
    f.check(1.0, HOME, None, 2, True)
    assert f.check(2.0, HOME, None, 0, True).why == "every neighbour lost"
    alone = Failsafes(SafetyLimits(None, 1.0, 20.0, 20.0, "land", "continue", 2.0), 3)
    alone.check(1.0, HOME, None, 2, True)
    assert alone.check(2.0, HOME, None, 0, True) is None  # configured to continue alone
