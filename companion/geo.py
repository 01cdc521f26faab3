"""Geodetic positions and the local NED frame, as PX4 converts between them.

Used by the companion (missions downloaded from the autopilot → its local frame) and by the
plant's emulated autopilot (``sitl_plant.autopilot.geo`` re-exports this module).

PX4 maps latitude/longitude to its local frame with an azimuthal equidistant projection on
a sphere of radius 6 371 000 m about a reference point (``lib/geo`` ``MapProjection``);
altitude is separate: ``alt_amsl = ref_alt − z``. We use the same projection so positions,
missions and DO_REPOSITION targets land where PX4 would put them, and a round trip is exact
to rounding. Against WGS84 (e.g. pymap3d's ellipsoidal ``geodetic2ned``) it differs by
≈ 0.3 % of the east and 0.02 % of the north offset at 47° N (0.3 m at 100 m) — the same
difference PX4 itself has.

Formulas (φ latitude, λ longitude, index 0 the reference, R the sphere radius)::

    project:    cos c = sin φ0 sin φ + cos φ0 cos φ cos(λ − λ0),   k = c / sin c  (1 at c = 0)
                north = R k (cos φ0 sin φ − sin φ0 cos φ cos(λ − λ0))
                east  = R k cos φ sin(λ − λ0)
    reproject:  c = √(n² + e²) / R
                φ = asin(cos c sin φ0 + (n/R) sin c cos φ0 / c)
                λ = λ0 + atan2((e/R) sin c, c cos φ0 cos c − (n/R) sin φ0 sin c)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

EARTH_RADIUS_M = 6_371_000.0  # PX4 CONSTANTS_RADIUS_OF_EARTH


@dataclass(frozen=True, slots=True)
class GeoPoint:
    """A geodetic position: latitude and longitude (deg, WGS84) and altitude above mean sea
    level (m). Non-finite values or a latitude outside ±90° raise ValueError."""

    lat_deg: float
    lon_deg: float
    alt_amsl_m: float

    def __post_init__(self) -> None:
        lat, lon, alt = float(self.lat_deg), float(self.lon_deg), float(self.alt_amsl_m)
        if not math.isfinite(lat + lon + alt):
            raise ValueError(f"GeoPoint: non-finite value in ({lat}, {lon}, {alt})")
        if abs(lat) > 90.0:
            raise ValueError(f"GeoPoint: latitude {lat}° not in [-90, 90]")
        # Longitude wrapped to [-180, 180) so equal places compare equal.
        lon = (lon + 180.0) % 360.0 - 180.0
        object.__setattr__(self, "lat_deg", lat)
        object.__setattr__(self, "lon_deg", lon)
        object.__setattr__(self, "alt_amsl_m", alt)

    @property
    def lat_e7(self) -> int:
        """Latitude × 1e7 (the MAVLink ``int32`` field), rounded."""
        return round(self.lat_deg * 1e7)

    @property
    def lon_e7(self) -> int:
        return round(self.lon_deg * 1e7)


#: PX4 SITL's default home (Zürich Irchel park); MAVSDK's examples fly around it.
PX4_SITL_HOME = GeoPoint(47.397742, 8.545594, 488.0)


@dataclass(frozen=True, slots=True)
class MapProjection:
    """PX4's azimuthal equidistant projection about ``ref`` (module docstring); ``ref`` is
    also the altitude reference (NED z = 0 at ``ref.alt_amsl_m``). Constants precomputed."""

    ref: GeoPoint
    _lat0: float = field(init=False, repr=False)
    _lon0: float = field(init=False, repr=False)
    _sin_lat0: float = field(init=False, repr=False)
    _cos_lat0: float = field(init=False, repr=False)

    def __post_init__(self) -> None:
        lat0 = math.radians(self.ref.lat_deg)
        object.__setattr__(self, "_lat0", lat0)
        object.__setattr__(self, "_lon0", math.radians(self.ref.lon_deg))
        object.__setattr__(self, "_sin_lat0", math.sin(lat0))
        object.__setattr__(self, "_cos_lat0", math.cos(lat0))

    def project(self, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        """(north, east) in m of a latitude/longitude (deg)."""
        lat = math.radians(lat_deg)
        s, c = math.sin(lat), math.cos(lat)
        dlon = math.radians(lon_deg) - self._lon0
        cos_dlon = math.cos(dlon)
        arg = min(max(self._sin_lat0 * s + self._cos_lat0 * c * cos_dlon, -1.0), 1.0)
        ang = math.acos(arg)
        k = ang / math.sin(ang) if abs(ang) > 1e-12 else 1.0
        north = k * (self._cos_lat0 * s - self._sin_lat0 * c * cos_dlon) * EARTH_RADIUS_M
        east = k * c * math.sin(dlon) * EARTH_RADIUS_M
        return north, east

    def reproject(self, north_m: float, east_m: float) -> tuple[float, float]:
        """(lat, lon) in deg of a (north, east) offset in m; inverse of :meth:`project`."""
        xr, yr = north_m / EARTH_RADIUS_M, east_m / EARTH_RADIUS_M
        ang = math.sqrt(xr * xr + yr * yr)
        if ang < 1e-15:
            return self.ref.lat_deg, self.ref.lon_deg
        s, c = math.sin(ang), math.cos(ang)
        lat = math.asin(max(-1.0, min(1.0, c * self._sin_lat0 + xr * s * self._cos_lat0 / ang)))
        lon = self._lon0 + math.atan2(yr * s, ang * self._cos_lat0 * c - xr * self._sin_lat0 * s)
        return math.degrees(lat), math.degrees(lon)

    def to_ned(self, point: GeoPoint) -> tuple[float, float, float]:
        """NED position (m) of ``point`` about the reference."""
        n, e = self.project(point.lat_deg, point.lon_deg)
        return n, e, self.ref.alt_amsl_m - point.alt_amsl_m

    def to_geo(self, pos_ned_m: np.ndarray | tuple[float, float, float]) -> GeoPoint:
        """GeoPoint of a NED position (m) about the reference."""
        n, e, d = (float(v) for v in pos_ned_m)
        lat, lon = self.reproject(n, e)
        return GeoPoint(lat, lon, self.ref.alt_amsl_m - d)


def ned_to_geodetic(pos_ned_m: np.ndarray | tuple[float, float, float],
                    origin: GeoPoint = PX4_SITL_HOME) -> GeoPoint:
    """GeoPoint of ``pos_ned_m`` (3,) about ``origin`` (builds the projection: for many
    conversions keep a :class:`MapProjection`)."""
    return MapProjection(origin).to_geo(pos_ned_m)


def geodetic_to_ned(point: GeoPoint, origin: GeoPoint = PX4_SITL_HOME) -> np.ndarray:
    """NED position (3,) in m of ``point`` about ``origin``."""
    return np.array(MapProjection(origin).to_ned(point))
