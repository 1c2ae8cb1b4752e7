"""The daemon's tick pacing (companion.daemon.runner.Pacer) on simulated clocks: the wall clock as before,
the vehicle's clock when told to follow it, and the wall clock again when the vehicle's stops."""

from __future__ import annotations

from collections.abc import Callable

import pytest

from companion.daemon.runner import VEHICLE_STALL_S, Pacer

PERIOD = 0.1


def tick_times(
    follow: bool, vehicle: Callable[[float], float | None], until: float, work_s: float = 0.01
) -> list[tuple[float, float | None]]:
    """(wall, vehicle time) at each tick start, driving a Pacer as Companion.run does, for `until` wall s."""
    now, pacer, out = 0.0, Pacer(PERIOD, follow, 0.0), []
    while now < until:
        out.append((now, vehicle(now)))
        began, now = now, now + work_s
        pacer.ticked(began, now, vehicle(now))
        while (delay := pacer.wait_s(now, vehicle(now))) > 0.0:
            now += delay
    return out


def steps(ticks: list[tuple[float, float | None]], k: int) -> list[float]:
    return [round(b[k] - a[k], 3) for a, b in zip(ticks, ticks[1:], strict=False)]  # type: ignore[operator]


def stamped(rtf: float, every: float = 0.02) -> Callable[[float], float]:
    """A vehicle clock running at `rtf` of the wall's, reported in position stamps `every` s of its time."""
    return lambda wall: (wall * rtf // every) * every


def test_the_wall_clock_paces_as_before_whatever_the_vehicle_does() -> None:
    ticks = tick_times(False, stamped(0.5), until=5.0)
    assert all(s == pytest.approx(PERIOD, abs=1e-3) for s in steps(ticks, 0))


def test_a_half_speed_vehicle_gets_a_tick_per_tenth_of_its_second() -> None:
    ticks = tick_times(True, stamped(0.5), until=20.0)
    vehicle, wall = steps(ticks, 1), steps(ticks, 0)
    assert sum(vehicle) / len(vehicle) == pytest.approx(PERIOD, abs=2e-3)  # no drift over 100 ticks
    assert all(abs(s - PERIOD) <= 0.0201 for s in vehicle)  # within one position stamp
    assert sum(wall) / len(wall) == pytest.approx(2 * PERIOD, abs=5e-3)


def test_no_vehicle_time_ticks_on_the_wall_clock() -> None:
    ticks = tick_times(True, lambda _: None, until=3.0)
    assert all(s == pytest.approx(PERIOD, abs=1e-3) for s in steps(ticks, 0))


def test_a_frozen_vehicle_clock_falls_back_to_the_wall_clock_and_resumes() -> None:
    """PX4 hangs at wall 2 s for 3 s: within VEHICLE_STALL_S the daemon ticks on the wall clock again (its
    heartbeat watchdog and failsafes keep running); when the clock moves again, it follows it."""

    def vehicle(wall: float) -> float:
        frozen = min(max(wall - 2.0, 0.0), 3.0)
        return stamped(1.0)(wall - frozen)

    ticks = tick_times(True, vehicle, until=8.0)
    during = [w for w, _ in ticks if 2.0 + VEHICLE_STALL_S + PERIOD < w < 5.0]
    gaps = [b - a for a, b in zip(during, during[1:], strict=False)]
    assert len(during) >= 20 and max(gaps) == pytest.approx(PERIOD, abs=1e-3)
    after = steps([(w, v) for w, v in ticks if w > 5.5], 1)
    assert len(after) > 10 and all(abs(s - PERIOD) <= 0.0201 for s in after)
