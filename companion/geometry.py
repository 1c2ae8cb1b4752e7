"""Plane geometry on obstacle polygons: ray casting and nearest distances (pure numpy).

Used by the simulated lidar, by flight scoring and by virtual obstacles, so there is
one implementation of "how far is that wall".
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def polygon_edges(polygons: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """All closed-polygon edges as (E, 2) start points and (E, 2) end points."""
    if not polygons:
        return np.zeros((0, 2)), np.zeros((0, 2))
    a = np.vstack(polygons)
    b = np.vstack([np.roll(p, -1, axis=0) for p in polygons])
    return a, b


def ray_distances(
    origin: np.ndarray, angles: np.ndarray, edges: tuple[np.ndarray, np.ndarray], max_range: float
) -> np.ndarray:
    """Distance along each ray (ENU angle from +x, counter-clockwise) to the first edge; inf if none within max_range."""
    a, b = edges
    out = np.full(len(angles), np.inf)
    if len(a) == 0:
        return out
    d = np.column_stack([np.cos(angles), np.sin(angles)])  # (R, 2)
    e = b - a  # (E, 2)
    w = a - origin[:2]  # (E, 2)
    # solve origin + t d = a + s e  ->  t = cross(w, e)/cross(d, e), s = cross(w, d)/cross(d, e)
    den = d[:, None, 0] * e[None, :, 1] - d[:, None, 1] * e[None, :, 0]  # (R, E)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (w[None, :, 0] * e[None, :, 1] - w[None, :, 1] * e[None, :, 0]) / den
        s = (w[None, :, 0] * d[:, None, 1] - w[None, :, 1] * d[:, None, 0]) / den
    hit = (np.abs(den) > 1e-12) & (t >= 0.0) & (s >= 0.0) & (s <= 1.0)
    t = np.where(hit, t, np.inf).min(axis=1)
    out = np.where(t <= max_range, t, np.inf)
    return out


def closest_on_edges(points: np.ndarray, edges: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """(P, E, 2): for each of (P, 2) points, its closest point on each edge."""
    a, b = edges
    e = b - a
    ee = np.maximum((e * e).sum(axis=1), 1e-12)
    rel = points[:, None, :] - a[None, :, :]  # (P, E, 2)
    s = np.clip((rel * e[None]).sum(axis=2) / ee[None], 0.0, 1.0)
    return a[None] + s[..., None] * e[None]


def distance_to_edges(points: np.ndarray, edges: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """Distance from each (P, 2) point to the nearest edge; inf when there are no obstacles."""
    if len(edges[0]) == 0:
        return np.full(len(points), np.inf)
    return np.linalg.norm(points[:, None, :] - closest_on_edges(points, edges), axis=2).min(axis=1)


def inside_any(points: np.ndarray, polygons: list[np.ndarray]) -> np.ndarray:
    """Even-odd test: is each point inside some obstacle polygon."""
    res = np.zeros(len(points), dtype=bool)
    for poly in polygons:
        x, y = points[:, 0:1], points[:, 1:2]
        xa, ya = poly[:, 0], poly[:, 1]
        xb, yb = np.roll(xa, -1), np.roll(ya, -1)
        crosses = (ya > y) != (yb > y)
        with np.errstate(divide="ignore", invalid="ignore"):
            xint = xa + (y - ya) * (xb - xa) / (yb - ya)
        res |= (np.sum(crosses & (x < xint), axis=1) % 2) == 1
    return res


def polygon_problem(poly: Sequence[Sequence[float]] | np.ndarray, area: bool = True) -> str | None:
    """What is wrong with a closed polygon: too few vertices, non-finite numbers, (metres) no area."""
    if len(poly) < 3:
        return "a polygon needs at least 3 [x, y] vertices"
    a = np.array(poly, dtype=float)
    if not np.all(np.isfinite(a)):
        return "vertices must be finite numbers"
    if not area:
        return None
    x, y = a[:, 0], a[:, 1]
    if abs(0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))) < 1e-6:
        return "the polygon has no area (are the vertices all on one line?)"
    return None
