"""Local NED <-> geodetic, for GLOBAL_POSITION_INT, HOME_POSITION and GPS_GLOBAL_ORIGIN.

An azimuthal-equidistant projection about the origin on a sphere of the WGS84 equatorial radius
(PX4's map_projection does the same); metres-accurate over the kilometres a formation spans.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

EARTH_RADIUS_M = 6_378_137.0


@dataclass(frozen=True)
class GeoOrigin:
    lat_deg: float = 47.397742  # PX4 SITL's default home (Zurich)
    lon_deg: float = 8.545594
    alt_amsl_m: float = 488.0

    def to_geodetic(self, north_m: float, east_m: float, down_m: float) -> tuple[float, float, float]:
        """(lat_deg, lon_deg, alt_amsl_m) of a point given in this origin's NED frame."""
        lat0, lon0 = math.radians(self.lat_deg), math.radians(self.lon_deg)
        x, y = north_m / EARTH_RADIUS_M, east_m / EARTH_RADIUS_M
        c = math.hypot(x, y)
        if c < 1e-15:
            return self.lat_deg, self.lon_deg, self.alt_amsl_m - down_m
        sin_c, cos_c = math.sin(c), math.cos(c)
        lat = math.asin(cos_c * math.sin(lat0) + x * sin_c * math.cos(lat0) / c)
        lon = lon0 + math.atan2(y * sin_c, c * math.cos(lat0) * cos_c - x * math.sin(lat0) * sin_c)
        return math.degrees(lat), math.degrees(lon), self.alt_amsl_m - down_m

    def to_ned(self, lat_deg: float, lon_deg: float, alt_amsl_m: float) -> tuple[float, float, float]:
        """Inverse of to_geodetic."""
        lat0, lon0 = math.radians(self.lat_deg), math.radians(self.lon_deg)
        lat, lon = math.radians(lat_deg), math.radians(lon_deg)
        cos_c = math.sin(lat0) * math.sin(lat) + math.cos(lat0) * math.cos(lat) * math.cos(lon - lon0)
        c = math.acos(max(-1.0, min(1.0, cos_c)))
        k = c / math.sin(c) if c > 1e-15 else 1.0
        north = k * (math.cos(lat0) * math.sin(lat) - math.sin(lat0) * math.cos(lat) * math.cos(lon - lon0))
        east = k * math.cos(lat) * math.sin(lon - lon0)
        return north * EARTH_RADIUS_M, east * EARTH_RADIUS_M, self.alt_amsl_m - alt_amsl_m
