"""The identified response of PX4's velocity loop, and the shaping that turns it into a first-order lag:
what a drone does when told to go and told to stop, on the model fitted to PX4 v1.16 SIH's steps."""

from __future__ import annotations

import numpy as np

from companion.control.response import PX4_DEFAULT, ResponseShaper

DT, SUB = 0.1, 20  # the companion's tick, and the plant's substeps in it


def fly(commands: np.ndarray, shaped: bool, delay_ticks: int = 1) -> np.ndarray:
    """(T,) velocity along x each substep: the model plant (p, v, i) flying `commands` (one per tick)."""
    a, b = PX4_DEFAULT.discrete(DT / SUB)
    x, shaper, queue, out = np.zeros(3), ResponseShaper(PX4_DEFAULT), [0.0] * delay_ticks, []
    for k, c in enumerate(commands):
        sent = c
        if shaped:
            sent = float(shaper.shape(np.array([c, 0.0, 0.0]), np.array([x[1], 0.0, 0.0]), k * DT)[0])
            shaper.sent(np.array([sent, 0.0, 0.0]), k * DT)
        queue.append(sent)
        acting = queue.pop(0)
        for _ in range(SUB):
            x = a @ x + b * acting
            out.append(x[1])
    return np.array(out)


def t_reach(v: np.ndarray, level: float) -> float:
    return (np.argmax(v >= level) + 1) * DT / SUB


def test_the_model_is_pxs_slow_integrator_and_shaping_makes_it_a_first_order_lag():
    go = np.ones(100)  # 10 s at 1 m/s
    raw, shaped = fly(go, shaped=False), fly(go, shaped=True)
    assert 0.6 < t_reach(raw, 0.63) < 1.2 and t_reach(raw, 0.9) > 4.0  # PX4 SIH: t63 0.68-1.00 s, t90 5.5-6.5 s
    lag = PX4_DEFAULT.latency + DT  # the lag after the delay, plus the tick the command waits in the queue
    assert abs(t_reach(shaped, 0.63) - lag) < 0.15
    assert t_reach(shaped, 0.95) < 3.5 * lag and abs(shaped[-1] - 1.0) < 0.02


def test_told_to_stop_a_shaped_drone_stops_where_the_lag_says_not_where_the_integrator_unwinds():
    cruise_then_stop = np.concatenate([np.ones(100), np.zeros(100)])
    h = DT / SUB
    raw, shaped = fly(cruise_then_stop, shaped=False), fly(cruise_then_stop, shaped=True)
    after = slice(100 * SUB, None)
    raw_stop, shaped_stop = raw[after].sum() * h, shaped[after].sum() * h
    assert raw_stop > 1.5  # PX4 SIH: 1.18-1.27 m in the first 5 s and still creeping (2.5 m in all)
    assert shaped_stop < 1.2 * (PX4_DEFAULT.latency + DT) * shaped[100 * SUB - 1]
    assert abs(shaped[-1]) < 0.01
