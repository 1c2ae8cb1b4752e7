"""Desired positions p*_i: who leads, where a drone should be in formation or in single file.

Shared by the ERC controller, the MPC (PRC) and flight scoring, so they take plain
numpy arrays (ENU; (.., 2) or (.., 3), only x, y are used) and can be called on
logged ground truth as well as on a drone's view of its neighbours.

- Leader: the nearest neighbour ahead along u_ref (smallest positive <p_j - p_i, u_ref>);
  nobody ahead means this drone leads and has no tracking reference in single file.
- Formation: p*_i = mean_j (p_j + kappa (delta_i - delta_j)), the slots delta rotated
  from [forward, left] into ENU.
- Tailgating: p*_i = p_leader - d_ref u_ref.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from companion.control.formation import offsets_enu
from companion.control.types import Mode


def _xy(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    return a.reshape(-1, a.shape[-1])[:, :2] if a.size else np.zeros((0, 2))


def leader_index(position: np.ndarray, neighbour_positions: np.ndarray, u_ref: np.ndarray) -> int | None:
    """Index (into neighbour_positions) of the nearest neighbour ahead along u_ref, or None if this drone leads."""
    nbr = _xy(neighbour_positions)
    if len(nbr) == 0:
        return None
    ahead = (nbr - np.asarray(position, dtype=float)[:2]) @ np.asarray(u_ref, dtype=float)[:2]
    ahead = np.where(ahead > 0.0, ahead, np.inf)
    k = int(np.argmin(ahead))
    return k if np.isfinite(ahead[k]) else None


def formation_reference(
    own_id: int,
    neighbour_positions: np.ndarray,
    neighbour_ids: Sequence[int] | np.ndarray,
    offsets: np.ndarray,
    u_ref: np.ndarray,
    kappa: float,
) -> np.ndarray | None:
    """p*_i (2,) = mean over neighbours of p_j + kappa (delta_i - delta_j); None without a usable neighbour.

    `offsets` are the (n, 2) travel-frame slots indexed by drone id; neighbours whose
    id has no slot are skipped.
    """
    nbr = _xy(neighbour_positions)
    ids = np.asarray(neighbour_ids, dtype=int).reshape(-1)
    slots = offsets_enu(np.asarray(offsets, dtype=float), np.asarray(u_ref, dtype=float))
    n = len(slots)
    ok = (ids >= 0) & (ids < n) & (ids != own_id)
    if not ok.any() or not 0 <= own_id < n:
        return None
    return (nbr[ok] + kappa * (slots[own_id] - slots[ids[ok]])).mean(axis=0)


def tailgating_reference(leader_position: np.ndarray, u_ref: np.ndarray, d_ref: float) -> np.ndarray:
    """p*_i (2,) = p_leader - d_ref u_ref: d_ref behind the leader, on its track."""
    return np.asarray(leader_position, dtype=float)[:2] - d_ref * np.asarray(u_ref, dtype=float)[:2]


def desired_position(
    mode: Mode,
    position: np.ndarray,
    own_id: int,
    neighbour_positions: np.ndarray,
    neighbour_ids: Sequence[int],
    offsets: np.ndarray,
    u_ref: np.ndarray,
    kappa: float,
    d_ref: float,
) -> np.ndarray | None:
    """The reference for the given mode; None when there is none (alone, or leading the file)."""
    if mode == "tailgating":
        k = leader_index(position, neighbour_positions, u_ref)
        return None if k is None else tailgating_reference(_xy(neighbour_positions)[k], u_ref, d_ref)
    return formation_reference(own_id, neighbour_positions, neighbour_ids, offsets, u_ref, kappa)


def swarm_references(
    positions: np.ndarray,
    offsets: np.ndarray,
    u_ref: np.ndarray,
    kappas: Sequence[float] | float = 1.0,
    modes: Sequence[Mode] | None = None,
    d_ref: float = 0.6,
) -> np.ndarray:
    """(n, 2) p*_i for every drone of a swarm seen from ground truth (drone i at row i); NaN where none.

    For scoring: formation error eps_i = ||p_i - p*_i||.
    """
    pos = _xy(positions)
    n = len(pos)
    kap = np.broadcast_to(np.asarray(kappas, dtype=float), (n,))
    out = np.full((n, 2), np.nan)
    for i in range(n):
        others = [j for j in range(n) if j != i]
        ref = desired_position(
            "formation" if modes is None else modes[i],
            pos[i],
            i,
            pos[others],
            others,
            offsets,
            u_ref,
            float(kap[i]),
            d_ref,
        )
        if ref is not None:
            out[i] = ref
    return out
