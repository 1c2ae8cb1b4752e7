"""Simulated 360-degree 2-D lidar, reported the way PX4 collision prevention reads OBSTACLE_DISTANCE.

Convention (chosen to match PX4's CollisionPrevention with MAV_FRAME_LOCAL_NED):
  * 72 sectors, increment 5 deg, angle_offset 0, frame MAV_FRAME_LOCAL_NED: the bearing
    of distances[i] is i * 5 deg measured from north, clockwise (i = 0 north, 18 east,
    36 south, 54 west), independent of the vehicle's heading;
  * distances[i] is the range along the ray at exactly that bearing (PX4 treats
    distances[i] as the range at angle_offset + i * increment), so geometry checks are
    exact to the centimetre;
  * uint16 centimetres; min_distance 10 cm (nearer hits are reported as 10 cm, on the
    safe side), max_distance = the scenario's vehicle.sensing_range; a sector with
    nothing in range carries max_distance + 1 ("no obstacle", per the MAVLink spec).
Walls are vertical prisms standing on the ground, so the altitude does not matter.
"""

from __future__ import annotations

import numpy as np

from companion.geometry import polygon_edges, ray_distances

SECTORS = 72
INCREMENT_DEG = 5.0
MIN_DISTANCE_M = 0.10

# Bearing (from north, clockwise) of each sector -> ENU angle (from east, counter-clockwise).
BEARINGS_DEG = np.arange(SECTORS) * INCREMENT_DEG
_ENU_ANGLES = np.radians(90.0 - BEARINGS_DEG)


class Lidar:
    """Ray-casts the scenario's obstacle polygons; one instance is shared by all vehicles."""

    def __init__(self, polygons: list[np.ndarray], sensing_range: float) -> None:
        self.edges = polygon_edges(polygons)
        self.max_range = float(sensing_range)
        self.min_cm = int(round(MIN_DISTANCE_M * 100))
        self.max_cm = int(round(self.max_range * 100))

    def ranges(self, pos_enu: np.ndarray) -> np.ndarray:
        """Range per sector in metres, inf where nothing is within sensing range."""
        return ray_distances(np.asarray(pos_enu, dtype=float)[:2], _ENU_ANGLES, self.edges, self.max_range)

    def distances_cm(self, pos_enu: np.ndarray) -> list[int]:
        """The OBSTACLE_DISTANCE.distances array for a vehicle at pos_enu."""
        r = self.ranges(pos_enu)
        cm = np.where(np.isfinite(r), np.clip(np.round(r * 100.0), self.min_cm, self.max_cm), self.max_cm + 1)
        return [int(v) for v in cm]
