"""Passage width ahead of a drone, from its sensed obstacle points (thesis ch. 3-4).

The points ahead of the drone (<m - p, u_ref> > 0) and within the sensing range are
grouped into obstacles with DBSCAN; each obstacle is put on the left or the right of
the travel line through the drone; the passage width is the lateral gap between the
nearest left point M_l and the nearest right point M_r: w_e = |(M_r - M_l) x u_ref|.

Clustering choices (see `WidthParams`):
- eps = 0.4 m. A 360-degree scan of 72 beams spaces returns by range * 5 deg, so
  0.26 m on a wall facing the drone at the 3 m sensing range: a wall stays one cluster.
  Obstacles closer together than a drone's diameter (2r = 0.4 m for the thesis
  drone) merge, which is harmless since no drone fits between them; the two walls of
  the thesis' 1 m passage stay apart.
- min_samples = 2: a lone return (dust, a spurious echo) is DBSCAN noise and does not
  narrow the estimated passage; real surfaces give runs of returns. Repulsion in the
  controllers still sees every point, so a thin pole is avoided anyway.
- a cluster's side is the sign of its mean lateral coordinate, so a wall that curves
  across the travel line (a funnel) stays on one side instead of splitting in two.

With min_samples 1 or 2 (the default) DBSCAN has no border points: a point with one
neighbour within eps is already a core point, so the clusters are the groups linked by
hops of <= eps, and with 2 a point without a neighbour is noise. `cluster_labels` computes
exactly that in numpy (`behaviours.single_linkage`, labels numbered in sklearn's order);
only a larger min_samples goes to sklearn, imported then. Importing sklearn took 1.2 of a
companion's 2.1 s of imports, on 2 cores shared by 20 booting companions.
On that path DBSCAN on <= 72 points takes about 1 ms. We hand it the distance matrix
(metric="precomputed"): its own brute-force search goes through threaded BLAS/OpenMP,
which on a busy 2-core companion computer spiked to 30-40 ms per call; the
precomputed path stays at 1-2 ms. sklearn's input validation is skipped on our
already-checked array.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from companion.control.behaviours import single_linkage


@dataclass(frozen=True)
class WidthParams:
    eps: float = 0.4  # DBSCAN neighbourhood radius, m
    min_samples: int = 2  # points (itself included) a core point needs within eps


@dataclass(frozen=True)
class PassageWidth:
    """Estimated width w_e and the two points that define it (ENU, (2,))."""

    width: float
    left: np.ndarray
    right: np.ndarray


def cluster_labels(points: np.ndarray, eps: float, min_samples: int) -> np.ndarray:
    """DBSCAN labels (-1 = noise) of finite (k, 2) points, single-threaded and allocation-light."""
    if len(points) == 0:
        return np.zeros(0, dtype=int)
    if min_samples <= 2:  # no border points: linked groups, and (at 2) a point without a neighbour is noise
        groups = single_linkage(points, eps)  # each point's group as its lowest index
        first, labels = np.unique(groups, return_inverse=True)  # sklearn numbers clusters by their lowest index
        if min_samples == 2:
            alone = np.bincount(groups, minlength=len(points))[groups] == 1
            if alone.any():
                kept = np.unique(groups[~alone])
                labels = np.where(alone, -1, np.searchsorted(kept, groups))
        return labels.astype(np.intp)
    import sklearn  # only here: it is slow to import (see the module docstring)
    from sklearn.cluster import DBSCAN

    dist = np.hypot(points[:, None, 0] - points[None, :, 0], points[:, None, 1] - points[None, :, 1])
    with sklearn.config_context(assume_finite=True, skip_parameter_validation=True):
        return DBSCAN(eps=eps, min_samples=min_samples, metric="precomputed").fit(dist).labels_


def lateral(vectors: np.ndarray, u_ref: np.ndarray) -> np.ndarray:
    """Signed lateral coordinate cross(u_ref, v): positive to the left of travel."""
    return u_ref[0] * vectors[..., 1] - u_ref[1] * vectors[..., 0]


def estimate_width(
    position: np.ndarray,
    points: np.ndarray,
    u_ref: np.ndarray,
    sensing_range: float,
    params: WidthParams | None = None,
) -> PassageWidth | None:
    """w_e from the points ahead of `position` along `u_ref`; None when the left or right side is empty.

    `position` may be (2,) or (3,) (only x, y are used); non-finite points are ignored.
    """
    return narrowest_width(position, points, u_ref, sensing_range, (0.0,), params)


def narrowest_width(
    position: np.ndarray,
    points: np.ndarray,
    u_ref: np.ndarray,
    sensing_range: float,
    stations: Iterable[float],
    params: WidthParams | None = None,
    straddle: bool = False,
) -> PassageWidth | None:
    """The smallest w_e seen from the points `stations` metres ahead of `position` along `u_ref` (each station's
    nearest left and right points ahead of it), clustered once from `position`: a point's side does not change
    along the travel line. None when no station has points on both sides. `straddle`: only stations whose two
    points lie on either side of the travel line, so that the drone's way runs between them (one wall's returns
    split in two clusters where the beams thin out are no gap: passage 2's first wall, seen from its upper
    corner, read 0.00 m wide)."""
    prm = params or WidthParams()
    p = np.asarray(position, dtype=float)[:2]
    u = np.asarray(u_ref, dtype=float)[:2]
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    if len(pts) == 0 or not np.all(np.isfinite(p)):
        return None
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    rel = pts - p
    keep = (rel @ u > 0.0) & (np.hypot(rel[:, 0], rel[:, 1]) <= sensing_range)
    if np.count_nonzero(keep) < 2:
        return None
    pts, rel = pts[keep], rel[keep]

    labels = cluster_labels(rel, prm.eps, prm.min_samples)

    lat = lateral(rel, u)
    side = np.zeros(len(pts))  # +1 left, -1 right, 0 noise
    for lab in np.unique(labels):
        if lab < 0:
            continue
        members = labels == lab
        side[members] = 1.0 if lat[members].mean() >= 0.0 else -1.0

    along = rel @ u
    best: PassageWidth | None = None
    for d in stations:
        left, right = (side > 0) & (along > d), (side < 0) & (along > d)
        if not left.any() or not right.any():
            continue
        dist = np.hypot(rel[:, 0] - d * u[0], rel[:, 1] - d * u[1])
        i_l = np.flatnonzero(left)[np.argmin(dist[left])]
        i_r = np.flatnonzero(right)[np.argmin(dist[right])]
        if straddle and not lat[i_l] > 0.0 > lat[i_r]:
            continue
        m_l, m_r = pts[i_l], pts[i_r]
        width = float(abs(lateral(m_r - m_l, u)))
        if best is None or width < best.width:
            best = PassageWidth(width=width, left=m_l, right=m_r)
    return best
