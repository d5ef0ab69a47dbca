"""Frames and positions as MAVLink carries them: MAV_FRAME numbers, the position-target type mask, and the
flat-earth conversion between NED metres about home and latitude / longitude / altitude.

Home is ArduPilot SITL's default location (CMAC, Canberra), so our vehicle, its logs and a real ArduCopter SITL
started with its defaults put the same NED point at the same latitude and longitude.
"""

from __future__ import annotations

import math

HOME_LAT_DEG = -35.363261  # ArduPilot SITL's default home (CMAC), Tools/autotest/locations.txt
HOME_LON_DEG = 149.165230
HOME_ALT_M = 584.0         # m MSL
HOME = (HOME_LAT_DEG, HOME_LON_DEG, HOME_ALT_M)
EARTH_RADIUS_M = 6378137.0  # WGS-84 equatorial radius, for the flat-earth offsets

# MAV_FRAME (common.xml)
FRAME_GLOBAL, FRAME_LOCAL_NED, FRAME_MISSION, FRAME_GLOBAL_RELATIVE_ALT = 0, 1, 2, 3
FRAME_GLOBAL_INT, FRAME_GLOBAL_RELATIVE_ALT_INT, FRAME_LOCAL_OFFSET_NED = 5, 6, 7
FRAME_BODY_NED, FRAME_BODY_OFFSET_NED, FRAME_GLOBAL_TERRAIN_ALT, FRAME_GLOBAL_TERRAIN_ALT_INT = 8, 9, 10, 11
GLOBAL_FRAMES = (FRAME_GLOBAL, FRAME_GLOBAL_RELATIVE_ALT, FRAME_GLOBAL_INT, FRAME_GLOBAL_RELATIVE_ALT_INT,
                 FRAME_GLOBAL_TERRAIN_ALT, FRAME_GLOBAL_TERRAIN_ALT_INT)
LOCAL_FRAMES = (FRAME_LOCAL_NED, FRAME_LOCAL_OFFSET_NED)
#: The global frames whose altitude is above mean sea level (the others are relative to home or terrain).
GLOBAL_MSL_FRAMES = (FRAME_GLOBAL, FRAME_GLOBAL_INT)

# POSITION_TARGET_TYPEMASK groups (a set bit = ignore that field).
MASK_POS, MASK_VEL, MASK_ACC, MASK_FORCE, MASK_YAW, MASK_YAW_RATE = 0x7, 0x38, 0x1C0, 0x200, 0x400, 0x800


def ned_to_global(north_m: float, east_m: float, down_m: float, home=HOME):
    """Flat-earth position about ``home`` (lat deg, lon deg, alt m MSL) → (lat deg, lon deg, alt m MSL)."""
    lat0, lon0, alt0 = home
    lat = lat0 + math.degrees(north_m / EARTH_RADIUS_M)
    lon = lon0 + math.degrees(east_m / (EARTH_RADIUS_M * math.cos(math.radians(lat0))))
    return lat, lon, alt0 - down_m


def global_to_ned(lat_deg: float, lon_deg: float, home=HOME):
    """Inverse of :func:`ned_to_global` for the horizontal part → (north m, east m)."""
    lat0, lon0, _ = home
    north = math.radians(lat_deg - lat0) * EARTH_RADIUS_M
    east = math.radians(lon_deg - lon0) * EARTH_RADIUS_M * math.cos(math.radians(lat0))
    return north, east


# ArduPilot's own flat-earth arithmetic (libraries/AP_Common/Location.cpp: get_distance_NE, offset,
# longitude_scale; libraries/AP_Math/definitions.h: LOCATION_SCALING_FACTOR), which the EKF uses between its
# origin and a latitude / longitude and which the firmware uses for every "fly to this lat/lon". A sphere of radius
# 6 378 100 m; east scaled by the cosine of the mean latitude of the two points (never below 0.01).
#: Metres per 1e-7 degree of latitude (ArduPilot's LOCATION_SCALING_FACTOR).
LATLON_E7_TO_M = 0.011131884502145034
#: The smallest longitude scale (ArduPilot's longitude_scale clamps the cosine here, so the poles stay finite).
MIN_LONGITUDE_SCALE = 0.01


def ne_from_latlon(lat_deg, lon_deg, origin_lat_deg: float, origin_lon_deg: float):
    """North, east (m) of ``lat_deg, lon_deg`` from the origin, as ArduPilot's ``Location::get_distance_NE``
    (longitude differences wrapped to ±180°). Scalars or NumPy arrays."""
    import numpy as np

    lat = np.asarray(lat_deg, np.float64)
    dlon = (np.asarray(lon_deg, np.float64) - origin_lon_deg + 180.0) % 360.0 - 180.0
    scale = np.maximum(np.cos(np.deg2rad(0.5 * (lat + origin_lat_deg))), MIN_LONGITUDE_SCALE)
    north = (lat - origin_lat_deg) * 1e7 * LATLON_E7_TO_M
    east = dlon * 1e7 * LATLON_E7_TO_M * scale
    if north.ndim == 0:
        return float(north), float(east)
    return north, east


def latlon_from_ne(north_m: float, east_m: float, origin_lat_deg: float, origin_lon_deg: float):
    """The latitude and longitude (deg) ``north_m, east_m`` from the origin, as ArduPilot's ``Location::offset``
    (the inverse of :func:`ne_from_latlon`: east scaled at the mean latitude). Scalars."""
    dlat = north_m / LATLON_E7_TO_M * 1e-7
    scale = max(math.cos(math.radians(origin_lat_deg + 0.5 * dlat)), MIN_LONGITUDE_SCALE)
    lon = origin_lon_deg + east_m / LATLON_E7_TO_M * 1e-7 / scale
    return origin_lat_deg + dlat, (lon + 180.0) % 360.0 - 180.0
