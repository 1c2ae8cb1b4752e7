"""Where the neighbours will be: `NeighbourState.positions_at` for a whole neighbour set in one numpy pass.

A controller asks every neighbour for its position at a few times each tick (ERC: now and
at the lead; PRC: the horizon). Asked one neighbour at a time, that is a dozen small numpy
calls per neighbour, and at 20 drones it was 85 % of ERC's decide. `predict` answers for
all of them at once with the same arithmetic as `positions_at` (numpy's interp: the
segment's slope times the offset into it, plus its start), so the numbers are bit for bit
the same; `tests/test_prediction.py` checks that.

Only well-formed states take this path (`plain`: float times and float64 arrays of the right
shapes; then `predict` keeps those with finite numbers and a strictly increasing time grid); the
callers keep their one-at-a-time reading, with its error handling, for anything else (a garbage
neighbour is dropped there, as before).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from companion.control.types import NeighbourState

_F8 = np.dtype(np.float64)


def plain(nb: NeighbourState) -> bool:
    """True when nb has the types `predict` reads: float times, float64 (3,) position and velocity, (K, 3) trajectory.

    Cheap (no numpy calls); `predict` checks the numbers themselves."""
    try:
        pos, vel, traj, t, dt = nb.position, nb.velocity, nb.trajectory, nb.t, nb.trajectory_dt
    except AttributeError:  # not a NeighbourState: the caller's own reading says what it is
        return False
    return (
        type(t) is float
        and type(dt) is float
        and type(pos) is np.ndarray
        and type(vel) is np.ndarray
        and type(traj) is np.ndarray
        and pos.dtype == _F8
        and vel.dtype == _F8
        and traj.dtype == _F8
        and pos.shape == (3,)
        and vel.shape == (3,)
        and traj.ndim == 2
        and traj.shape[1] == 3
    )


def predict(states: Sequence[NeighbourState], times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(n, T, 3) positions of the `plain` states at `times` (T,), row i = states[i].positions_at(times),
    and (n,) which rows were predicted: those with finite numbers and (with a trajectory) a strictly
    increasing time grid. The caller reads the others alone."""
    ts = np.asarray(times, dtype=float).reshape(-1)
    n = len(states)
    out = np.empty((n, len(ts), 3))
    done = np.zeros(n, dtype=bool)
    if n == 0:
        return out, done
    t0 = np.array([s.t for s in states])
    dt = np.array([s.trajectory_dt for s in states])
    pos = np.array([s.position for s in states])
    vel = np.array([s.velocity for s in states])
    ok = np.isfinite(t0) & np.isfinite(dt) & np.isfinite(pos).all(axis=1) & np.isfinite(vel).all(axis=1)
    lengths = np.array([len(s.trajectory) for s in states])
    lengths[dt <= 0.0] = 0  # positions_at ignores a trajectory without a positive step
    for k in np.unique(lengths[ok]):
        rows = np.flatnonzero(ok & (lengths == k))
        if k == 0:  # constant velocity: pos + (t - t0) vel
            with np.errstate(all="ignore"):
                out[rows] = pos[rows, None, :] + (ts[None, :] - t0[rows, None])[:, :, None] * vel[rows, None, :]
            done[rows] = True
            continue
        traj = np.array([states[i].trajectory for i in rows.tolist()])  # (m, k, 3)
        with np.errstate(all="ignore"):
            grid = t0[rows, None] + dt[rows, None] * np.arange(0, k + 1)[None, :]  # (m, k+1)
        good = np.isfinite(traj).all(axis=(1, 2)) & (grid[:, 1:] > grid[:, :-1]).all(axis=1)
        rows, traj, grid = rows[good], traj[good], grid[good]
        if len(rows):
            out[rows] = _along_paths(ts, t0[rows], grid, pos[rows], traj, vel[rows])
            done[rows] = True
    return out, done


def read_paths(
    states: Sequence[NeighbourState], times: np.ndarray, limit: float = np.inf
) -> tuple[np.ndarray, np.ndarray, int]:
    """(n, T, 3) each state's `positions_at(times)`, (n,) which are usable, and how many were dropped.

    The `plain` states are predicted together; any other is asked alone (a garbage state may
    raise or give NaN). Usable: finite and at most `limit` in every coordinate."""
    ts = np.asarray(times, dtype=float).reshape(-1)
    paths = np.empty((len(states), len(ts), 3))
    keep = np.array([plain(nb) for nb in states], dtype=bool)
    rows = np.flatnonzero(keep)
    if len(rows):
        paths[rows], keep[rows] = predict([states[i] for i in rows.tolist()], ts)
    dropped = 0
    for i in np.flatnonzero(~keep).tolist():
        try:
            with np.errstate(all="ignore"):  # inf * 0 in a garbage state: dropped just below
                paths[i] = np.asarray(states[i].positions_at(ts), dtype=float).reshape(len(ts), 3)
        except (ValueError, TypeError, IndexError, AttributeError):
            dropped += 1
            continue
        keep[i] = True
    with np.errstate(invalid="ignore"):
        usable = np.isfinite(paths).all(axis=(1, 2)) & (np.abs(paths).max(axis=(1, 2), initial=0.0) <= limit)
    dropped += int((keep & ~usable).sum())
    return paths, keep & usable, dropped


def _along_paths(
    ts: np.ndarray, t0: np.ndarray, grid: np.ndarray, pos: np.ndarray, traj: np.ndarray, vel: np.ndarray
) -> np.ndarray:
    """(m, T, 3) for m states with a k-point trajectory on grid (m, k+1): np.interp, then constant velocity."""
    m, k = traj.shape[0], traj.shape[1]
    path = np.empty((m, k + 1, 3))
    path[:, 0] = pos
    path[:, 1:] = traj
    # np.interp: j with grid[j] <= x < grid[j+1]; x before the grid -> path[0], at or past its end -> path[k],
    # on a grid point -> that point, else slope * (x - grid[j]) + path[j]
    count = (grid[:, :, None] <= ts[None, None, :]).sum(axis=1)  # (m, T)
    j = np.clip(count - 1, 0, k - 1)
    r = np.arange(m)[:, None]
    x0, x1 = grid[r, j], grid[r, j + 1]  # (m, T)
    y0, y1 = path[r, j], path[r, j + 1]  # (m, T, 3)
    with np.errstate(all="ignore"):
        out = (y1 - y0) / (x1 - x0)[:, :, None] * (ts[None, :, None] - x0[:, :, None]) + y0
        # past the last predicted point: from it at the current velocity (positions_at's own test, as written there)
        late = (ts[None, :] - t0[:, None]) > (grid[:, k] - t0)[:, None]
        ext = path[:, None, k] + (ts[None, :] - grid[:, k, None])[:, :, None] * vel[:, None, :]
    out = np.where((x0 == ts[None, :])[:, :, None], y0, out)
    out = np.where((count == 0)[:, :, None], path[:, None, 0], out)
    out = np.where((count == k + 1)[:, :, None], path[:, None, k], out)
    return np.where(late[:, :, None], ext, out)
