"""Contact detection: vehicle-vehicle (centres closer than 2r) and vehicle-wall (body within r).

Walls are the scenario's obstacle polygons as vertical prisms; vehicles are spheres of the
scenario's body radius. Each contact is reported once, when it starts; the simulator then
crashes the vehicles involved.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from companion.geometry import distance_to_edges, inside_any, polygon_edges


@dataclass(frozen=True)
class Contact:
    t: float
    kind: str  # "vehicle" or "obstacle"
    ids: tuple[int, ...]  # vehicle indices (0-based)
    distance: float  # centre-to-centre (vehicle) or centre-to-wall (obstacle), m

    def describe(self, me: int) -> str:
        """The crash as vehicle index `me` reports it (MAVLink system ids, 1-based)."""
        if self.kind == "vehicle":
            other = self.ids[1] if self.ids[0] == me else self.ids[0]
            return f"collision with vehicle {other + 1} ({self.distance:.2f} m between centres)"
        return f"collision with an obstacle ({self.distance:.2f} m from the wall)"


class ContactDetector:
    def __init__(self, polygons: list[np.ndarray], radius: float) -> None:
        self.polygons = polygons
        self.edges = polygon_edges(polygons)
        self.radius = radius
        self._touching: set[tuple[str, tuple[int, ...]]] = set()
        self._n, self._pairs = 0, np.triu_indices(0, k=1)

    def check(self, t: float, positions: np.ndarray) -> list[Contact]:
        """New contacts among (N, 3) positions at time t."""
        found: list[Contact] = []
        now: set[tuple[str, tuple[int, ...]]] = set()
        if len(positions) != self._n:
            self._n, self._pairs = len(positions), np.triu_indices(len(positions), k=1)
        if self._n > 1:
            a, b = self._pairs
            gap = positions[a] - positions[b]
            d2 = np.einsum("ij,ij->i", gap, gap)
            for k in np.flatnonzero(d2 < 4.0 * self.radius**2):
                pair = (int(a[k]), int(b[k]))
                now.add(("vehicle", pair))
                if ("vehicle", pair) not in self._touching:
                    found.append(Contact(t, "vehicle", pair, float(np.sqrt(d2[k]))))
        if self.polygons:
            xy = positions[:, :2]
            wall = distance_to_edges(xy, self.edges)
            hit = (wall < self.radius) | inside_any(xy, self.polygons)
            for i in np.nonzero(hit)[0]:
                now.add(("obstacle", (int(i),)))
                if ("obstacle", (int(i),)) not in self._touching:
                    found.append(Contact(t, "obstacle", (int(i),), float(wall[i])))
        self._touching = now
        return found
