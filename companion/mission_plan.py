"""Missions between the wire and the reference: :func:`mission_from_items` turns the vehicle's mission (the
:class:`~infra.mavlink.mission.MissionWireItem` list :meth:`companion.link.Link.download_mission` returns) into the
:class:`sitl.model.missions.Mission` the loop's reference is built from, and :func:`mission_wire_items` is the other
direction (what a ground station would upload for a named mission).

The rules of :func:`mission_from_items`: NED about home (the global frames through
:func:`infra.mavlink.frames.global_to_ned` about HOME_POSITION, else item 0, else the simulator's home,
:data:`infra.mavlink.frames.HOME`; MAV_FRAME_LOCAL_NED as is), a NAV_TAKEOFF a climb at
:data:`sitl.model.missions.CLIMB_SPEED_M_S` over home (merged with a first waypoint at the same place), leg speeds
from DO_CHANGE_SPEED (param2), holds from NAV_WAYPOINT / NAV_LOITER_TIME param1, a DO_GRIPPER release between the two
halves of a hold the payload drop, the altitude from the takeoff, calm wind, duration the path time + 10 s (rounded
up, as :mod:`sitl.model.missions`). LAND / RTL / LOITER_UNLIM end the tracked path. A mission the reference cannot
express raises :class:`MissionError`.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from infra.mavlink.commands import (CMD_DO_CHANGE_SPEED, CMD_DO_GRIPPER, CMD_NAV_LAND, CMD_NAV_LOITER_TIME,
                                    CMD_NAV_LOITER_UNLIM, CMD_NAV_RETURN_TO_LAUNCH, CMD_NAV_TAKEOFF, CMD_NAV_WAYPOINT)
from infra.mavlink.frames import (FRAME_GLOBAL, FRAME_GLOBAL_RELATIVE_ALT_INT, FRAME_LOCAL_NED, FRAME_MISSION,
                                  GLOBAL_FRAMES, GLOBAL_MSL_FRAMES, HOME, HOME_ALT_M, global_to_ned, ned_to_global)
from infra.mavlink.mission import MissionWireItem, mission_items_from_waypoints
from sitl.model import missions as ms
from sitl.model.params import WindParams

__all__ = ["MissionError", "mission_from_items", "mission_wire_items", "VEHICLE_MISSION"]

VEHICLE_MISSION = "vehicle"          # RunConfig.mission / --mission: download it from the vehicle
#: two positions closer than this, m, are the same place (a hold split by the payload release, a takeoff's target)
SAME_PLACE_M = 0.01


class MissionError(ValueError):
    """The vehicle's mission cannot be flown (none, or items the reference cannot express); the message says why."""


def mission_from_items(items, home=None, name: str = VEHICLE_MISSION, seed: int = 0,
                       default_speed_m_s: float = 10.0, payload_kg: float = 0.0):
    """A :class:`sitl.model.missions.Mission` from downloaded :class:`~infra.mavlink.mission.MissionWireItem` (seq
    0 = home; see the module docstring for the rules). ``home`` (lat deg, lon deg, alt m MSL) for the global frames;
    None: item 0 if it carries a position, else the simulator's home. ``default_speed_m_s`` until the first
    DO_CHANGE_SPEED (ArduCopter: WPNAV_SPEED). MissionError if nothing can be flown."""
    items = sorted(items, key=lambda it: it.seq)
    if len(items) < 2:
        raise MissionError("the vehicle has no mission (nothing after the home item)")
    if home is None:
        h = items[0]
        if h.frame in GLOBAL_FRAMES and (h.x != 0.0 or h.y != 0.0) and \
                all(math.isfinite(v) for v in (h.x, h.y, h.z)):
            home = (h.x, h.y, h.z if h.frame in GLOBAL_MSL_FRAMES else HOME_ALT_M)
        else:
            home = HOME

    def position(it):
        """(north, east, down); north/east None for "here" (no position on a global item)."""
        if not all(math.isfinite(v) for v in (it.x, it.y, it.z)):
            raise MissionError(f"mission item {it.seq}: non-finite position")
        if it.frame == FRAME_LOCAL_NED:
            return it.x, it.y, it.z
        # the relative-altitude frames take terrain altitude as relative too: flat ground
        if it.frame in GLOBAL_FRAMES:
            n = e = None
            if it.x != 0.0 or it.y != 0.0:
                n, e = global_to_ned(it.x, it.y, home)
            d = -(it.z - home[2]) if it.frame in GLOBAL_MSL_FRAMES else -it.z
            return n, e, d
        raise MissionError(f"mission item {it.seq}: frame {it.frame} is not supported (global or local NED only)")

    speed = float(default_speed_m_s)
    wps: list = []
    takeoff_idx = None         # index of a takeoff climb waypoint a first waypoint at the same place replaces
    drop_after = None          # waypoint index a DO_GRIPPER release followed
    payload_drop = None
    altitude = None
    here = np.zeros(3)
    for it in items[1:]:
        cmd = it.command
        if cmd == CMD_DO_CHANGE_SPEED:
            if math.isfinite(it.param2) and it.param2 > 0:
                speed = float(it.param2)
            continue
        if cmd == CMD_DO_GRIPPER:
            if it.param2 == 0 and wps:            # param2 0: release
                drop_after = len(wps) - 1
            continue
        if cmd in (CMD_NAV_LAND, CMD_NAV_RETURN_TO_LAUNCH, CMD_NAV_LOITER_UNLIM):
            break                                 # the tracked path ends here (the reference holds)
        if cmd not in (CMD_NAV_WAYPOINT, CMD_NAV_LOITER_TIME, CMD_NAV_TAKEOFF):
            continue                              # other DO items: nothing the reference tracks
        n, e, d = position(it)
        if cmd == CMD_NAV_TAKEOFF:
            d = -abs(it.z) if it.frame != FRAME_LOCAL_NED else d
            altitude = -d if altitude is None else altitude
            wps.append(ms.Waypoint(float(here[0]), float(here[1]), float(d), ms.CLIMB_SPEED_M_S, 0.0))
            takeoff_idx = len(wps) - 1
            here = np.array([here[0], here[1], d])
            continue
        if n is None:
            n, e = float(here[0]), float(here[1])
        hold = float(it.param1) if math.isfinite(it.param1) and it.param1 > 0 else 0.0
        q = np.array([n, e, d], float)
        if drop_after is not None and drop_after == len(wps) - 1 and float(np.linalg.norm(q - here)) < SAME_PLACE_M:
            w = wps[-1]                               # the second half of a hold split by the release
            wps[-1] = dataclasses.replace(w, hold_s=w.hold_s + hold)
            payload_drop = (len(wps) - 1, float(payload_kg))
            drop_after = None
            continue
        drop_after = None
        wp = ms.Waypoint(float(n), float(e), float(d), speed, hold)
        if takeoff_idx is not None and takeoff_idx == len(wps) - 1 and float(np.linalg.norm(q - here)) < SAME_PLACE_M:
            wps[-1] = wp                              # the first waypoint is the takeoff's target: one climb
        else:
            wps.append(wp)
        takeoff_idx = None
        here = q
    if not wps:
        raise MissionError("the vehicle's mission has no waypoint to fly")
    if altitude is None:
        altitude = -wps[0].down_m
    wps = tuple(wps)
    m = ms.Mission(name, 0.0, wps, float(altitude), WindParams.calm(), payload_drop,
                   max(w.speed_m_s for w in wps), seed)
    t_end = ms.path_time_s(m)
    if not math.isfinite(t_end):
        raise MissionError("the vehicle's mission has no finite path time")
    return dataclasses.replace(m, duration_s=float(math.ceil(t_end + 10.0)))


def mission_wire_items(mission, home=None) -> list[MissionWireItem]:
    """The wire items of ``mission`` as a ground station would upload it: seq 0 home (MAV_FRAME_GLOBAL), a
    NAV_TAKEOFF to the mission altitude, then per waypoint a DO_CHANGE_SPEED where the leg speed changes and a
    NAV_WAYPOINT (MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, hold in param1); the payload drop as a DO_GRIPPER release
    between the halves of its hold (:func:`infra.mavlink.mission.mission_items_from_waypoints`). The inverse of
    :func:`mission_from_items` up to the wire's 1e-7 degree resolution (about 1 cm)."""
    home = HOME if home is None else tuple(home)
    out = [MissionWireItem(0, FRAME_GLOBAL, CMD_NAV_WAYPOINT, x=home[0], y=home[1], z=home[2])]
    speed = None
    for it in mission_items_from_waypoints(mission.waypoints, mission.altitude_m, mission.payload_drop)[1:]:
        seq = len(out)
        if it.command == CMD_NAV_TAKEOFF:
            out.append(MissionWireItem(seq, FRAME_GLOBAL_RELATIVE_ALT_INT, CMD_NAV_TAKEOFF, z=-it.down_m))
        elif it.command == CMD_DO_GRIPPER:
            out.append(MissionWireItem(seq, FRAME_MISSION, CMD_DO_GRIPPER, param1=1.0, param2=0.0))
        elif it.command == CMD_NAV_WAYPOINT:
            if it.speed_m_s is not None and it.speed_m_s != speed:
                speed = it.speed_m_s
                out.append(MissionWireItem(seq, FRAME_MISSION, CMD_DO_CHANGE_SPEED, param1=1.0, param2=speed,
                                           param3=-1.0))
                seq += 1
            lat, lon, _ = ned_to_global(it.north_m, it.east_m, it.down_m, home)
            out.append(MissionWireItem(seq, FRAME_GLOBAL_RELATIVE_ALT_INT, CMD_NAV_WAYPOINT, param1=it.hold_s,
                                       x=lat, y=lon, z=-it.down_m))
    return out
