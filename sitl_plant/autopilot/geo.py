"""Geodetic positions and the local NED frame, as PX4 converts between them.

The math lives in :mod:`companion.geo` (the companion converts missions to its local frame
and must not import the plant); re-exported here so existing imports keep working.
"""

from __future__ import annotations

from companion.geo import (
    EARTH_RADIUS_M,
    PX4_SITL_HOME,
    GeoPoint,
    MapProjection,
    geodetic_to_ned,
    ned_to_geodetic,
)

__all__ = ["EARTH_RADIUS_M", "PX4_SITL_HOME", "GeoPoint", "MapProjection", "geodetic_to_ned",
           "ned_to_geodetic"]
