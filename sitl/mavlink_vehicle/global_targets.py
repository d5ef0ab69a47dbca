""""Fly here" targets given as latitude, longitude and altitude, as ArduCopter takes them: MAV_CMD_DO_REPOSITION
(COMMAND_INT), MISSION_ITEM_INT with ``current = 2`` (the "guided mode" waypoint of MAVProxy's ``guided LAT LON
ALT``) and SET_POSITION_TARGET_GLOBAL_INT. Each becomes a position in the vehicle's local NED frame about its EKF
origin (the endpoint's ``home``), with ArduPilot's own flat-earth arithmetic
(:func:`infra.mavlink.frames.ne_from_latlon`, ``Location::get_vector_from_origin_NEU`` in the firmware).

Altitude frames (ArduPilot's ``Location::AltFrame`` of a MAV_FRAME): GLOBAL / GLOBAL_INT above mean sea level;
GLOBAL_RELATIVE_ALT(_INT) above home (home may have moved from the origin, MAV_CMD_DO_SET_HOME); GLOBAL_TERRAIN_ALT
(_INT) above the ground under the target, which for this vehicle is the plant's flat ground at the origin's
altitude (ArduCopter reads its terrain database; SITL's CMAC is nearly flat, so the two agree to a few metres there).
"""

from __future__ import annotations

import numpy as np

from infra.mavlink.frames import (FRAME_GLOBAL, FRAME_GLOBAL_INT, FRAME_GLOBAL_RELATIVE_ALT,
                                  FRAME_GLOBAL_RELATIVE_ALT_INT, FRAME_GLOBAL_TERRAIN_ALT,
                                  FRAME_GLOBAL_TERRAIN_ALT_INT, ne_from_latlon)

MSL_FRAMES = (FRAME_GLOBAL, FRAME_GLOBAL_INT)
RELATIVE_FRAMES = (FRAME_GLOBAL_RELATIVE_ALT, FRAME_GLOBAL_RELATIVE_ALT_INT)
TERRAIN_FRAMES = (FRAME_GLOBAL_TERRAIN_ALT, FRAME_GLOBAL_TERRAIN_ALT_INT)
ALT_FRAMES = MSL_FRAMES + RELATIVE_FRAMES + TERRAIN_FRAMES
#: |altitude| beyond which a target is refused (ArduPilot's LOCATION_ALT_MAX_M: 83 km, what its cm int32 holds).
ALT_MAX_M = 83000.0


def latlon_ok(lat_e7: int, lon_e7: int) -> bool:
    """ArduPilot's ``check_latlng``: latitude within ±90°, longitude within ±180° (1e-7 degree integers)."""
    return abs(int(lat_e7)) <= 900000000 and abs(int(lon_e7)) <= 1800000000


def down_of(frame: int, alt_m: float, origin_alt_m: float, home_down_m: float) -> float | None:
    """The NED down (m, about the origin) of an altitude in MAV_FRAME ``frame``; None for a frame with no
    altitude meaning here (local or body frames) or a non-finite or absurd altitude."""
    if frame not in ALT_FRAMES or not np.isfinite(alt_m) or abs(alt_m) > ALT_MAX_M:
        return None
    if frame in MSL_FRAMES:
        return origin_alt_m - float(alt_m)
    if frame in RELATIVE_FRAMES:
        return home_down_m - float(alt_m)
    return -float(alt_m)   # above the plant's flat ground, which lies at the origin's altitude (module doc)


def target_ned(lat_e7: int, lon_e7: int, alt_m: float, frame: int, origin, home_down_m: float):
    """NED (m, about ``origin`` = (lat deg, lon deg, alt m MSL)) of a global target; None if it is not valid."""
    if not latlon_ok(lat_e7, lon_e7):
        return None
    d = down_of(frame, alt_m, float(origin[2]), home_down_m)
    if d is None:
        return None
    n, e = ne_from_latlon(int(lat_e7) * 1e-7, int(lon_e7) * 1e-7, float(origin[0]), float(origin[1]))
    return np.array([n, e, d], float)
