"""Frame conversions, used only at the MAVLink edge.

Inside the product everything is ENU metres relative to the swarm origin (x east,
y north, z up). MAVLink speaks NED and geodetic. The tangent-plane approximation
below (WGS-84 radii of curvature at the origin) is good to millimetres over the
few hundred metres a swarm flies.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

_WGS84_A = 6378137.0
_WGS84_E2 = 6.69437999014e-3


@dataclass(frozen=True)
class GeoOrigin:
    """The swarm origin: every drone's shared-frame position is ENU relative to this point."""

    lat_deg: float
    lon_deg: float
    alt_m: float  # metres above mean sea level

    @cached_property
    def _radii(self) -> tuple[float, float]:
        s = math.sin(math.radians(self.lat_deg))
        w = math.sqrt(1.0 - _WGS84_E2 * s * s)
        r_north = _WGS84_A * (1.0 - _WGS84_E2) / w**3  # meridian radius
        r_east = _WGS84_A / w * math.cos(math.radians(self.lat_deg))  # parallel radius
        return r_north, r_east

    def to_enu(self, lat_deg: float, lon_deg: float, alt_m: float) -> np.ndarray:
        r_north, r_east = self._radii
        return np.array(
            [
                math.radians(lon_deg - self.lon_deg) * r_east,
                math.radians(lat_deg - self.lat_deg) * r_north,
                alt_m - self.alt_m,
            ]
        )

    def to_geodetic(self, enu: np.ndarray) -> tuple[float, float, float]:
        r_north, r_east = self._radii
        return (
            self.lat_deg + math.degrees(float(enu[1]) / r_north),
            self.lon_deg + math.degrees(float(enu[0]) / r_east),
            self.alt_m + float(enu[2]),
        )


def enu_to_ned(v: np.ndarray) -> np.ndarray:
    """(x east, y north, z up) -> (north, east, down); the same map works both ways."""
    return np.array([v[1], v[0], -v[2]], dtype=float)


ned_to_enu = enu_to_ned


def heading_ned(yaw_enu: float) -> float:
    """An ENU yaw (counter-clockwise from east) as MAVLink's heading (clockwise from north), in -pi..pi."""
    return math.remainder(math.pi / 2.0 - yaw_enu, 2.0 * math.pi)
