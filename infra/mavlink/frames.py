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
