"""Neighbour prediction for a whole neighbour set: the same numbers, bit for bit, as one neighbour at a time."""

from __future__ import annotations

import numpy as np

from companion.control.behaviours import read_neighbours
from companion.control.prediction import plain, predict
from companion.control.types import NeighbourState, Observation


def _random_states(rng: np.random.Generator, n: int) -> list[NeighbourState]:
    states = []
    for i in range(n):
        t = float(rng.choice([0.0, 1.7e9 + rng.uniform(0, 100), rng.uniform(0, 100)]))
        k = int(rng.choice([0, 1, 2, 15, 15]))
        dt = float(rng.choice([0.1, 0.3, 0.0, rng.uniform(0.01, 1.0)]))
        traj = rng.normal(size=(k, 3)) * 10.0
        states.append(
            NeighbourState(i + 1, t, rng.normal(size=3) * 10.0, rng.normal(size=3), "formation", 1.0, traj, dt)
        )
    return states


def test_predict_is_positions_at_bit_for_bit():
    rng = np.random.default_rng(7)
    for _ in range(400):
        states = _random_states(rng, int(rng.integers(1, 8)))
        s0 = states[0]
        if rng.random() < 0.3:  # exactly on the grid's points, where np.interp takes the point itself
            times = s0.t + s0.trajectory_dt * np.arange(17)
        else:  # before the message, inside the trajectory, past its end
            times = s0.t + rng.choice([-0.2, 0.0, 0.1, 0.4, 2.0, 5.0], size=16) + 0.3 * np.arange(16) * rng.integers(2)
        assert all(plain(s) for s in states)
        got, done = predict(states, times)
        assert done.all()
        for i, s in enumerate(states):
            assert np.array_equal(got[i], s.positions_at(times))
            assert np.array_equal(got[i, 0], s.position_at(float(times[0])))


def test_unusable_states_are_left_to_the_caller_and_dropped_there():
    good = NeighbourState(1, 0.0, np.zeros(3), np.ones(3), trajectory=np.ones((15, 3)), trajectory_dt=0.1)
    nan_traj = NeighbourState(2, 0.0, np.zeros(3), np.ones(3), trajectory=np.full((15, 3), np.nan), trajectory_dt=0.1)
    inf_vel = NeighbourState(3, 0.0, np.zeros(3), np.array([np.inf, 0, 0]))
    tiny_step = NeighbourState(4, 1.7e9, np.zeros(3), np.ones(3), trajectory=np.ones((15, 3)), trajectory_dt=1e-300)
    short = NeighbourState(5, 0.0, np.zeros(2), np.ones(3))  # a 2-vector position: not plain
    ints = NeighbourState(6, 0.0, np.array([1, 2, 3]), np.zeros(3, dtype=int))  # integers: not plain, still readable
    states = [good, nan_traj, inf_vel, tiny_step, short, ints]
    assert [plain(s) for s in states] == [True, True, True, True, False, False]
    _, done = predict(states[:4], np.array([0.0, 0.4]))
    assert done.tolist() == [True, False, False, False]

    now, lead, vel, ids, dropped = read_neighbours(Observation(0.0, np.zeros(3), np.zeros(3), tuple(states)), 0, 0.4)
    # the NaN trajectory, the infinite velocity and the 2-vector position are dropped; the tiny step is read
    # alone (its grid does not increase at t = 1.7e9) and is finite; the integers are read alone
    assert ids.tolist() == [1, 4, 6] and dropped == 3
    assert np.array_equal(lead[0], good.position_at(0.4)[:2])
    assert np.array_equal(now[2], [1.0, 2.0])
