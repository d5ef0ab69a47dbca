"""Missions as both ends of a link hold them: :class:`MissionItem` (NED about home, what the autopilot flies),
:class:`MissionWireItem` (what MISSION_ITEM_INT carries, scalings undone), and :func:`mission_items_from_waypoints`
(a ``sitl.model.missions`` waypoint list as the items a ground station would upload), :func:`wire_items` (those
items in the wire form ArduPilot stores and a download returns) and :func:`local_item_from_wire` (the way back, as a
vehicle takes an upload); :func:`read_wpl` / :func:`wpl_text`, the QGC WPL 110 mission file ground stations and
ArduPilot's tools load and save.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from infra.mavlink.commands import (CMD_DO_CHANGE_SPEED, CMD_DO_GRIPPER, CMD_NAV_LAND, CMD_NAV_LOITER_TIME,
                                    CMD_NAV_LOITER_UNLIM, CMD_NAV_RETURN_TO_LAUNCH, CMD_NAV_TAKEOFF, CMD_NAV_WAYPOINT)
from infra.mavlink.frames import (FRAME_GLOBAL, FRAME_GLOBAL_RELATIVE_ALT_INT, FRAME_LOCAL_NED, FRAME_MISSION,
                                  GLOBAL_FRAMES, GLOBAL_MSL_FRAMES, LOCAL_FRAMES, latlon_from_ne, ne_from_latlon)

MAX_MISSION_ITEMS = 700   # what our vehicle stores (ArduCopter's limit depends on its storage; 700 on SITL)


@dataclass
class MissionItem:
    """One mission item in the local frame: ``command`` a MAV_CMD number, position NED relative to home, m."""

    command: int
    north_m: float = 0.0
    east_m: float = 0.0
    down_m: float = 0.0
    hold_s: float = 0.0
    speed_m_s: float | None = None
    relative: bool = True          # position given (False: this item keeps the current position, e.g. LAND here)


@dataclass(frozen=True)
class MissionWireItem:
    """One mission item as MISSION_ITEM_INT carries it, with the integer scalings undone: ``x``/``y`` are latitude /
    longitude in degrees in the global frames, north / east in metres in the local ones; ``z`` as on the wire
    (altitude m, relative or MSL by the frame; down m in MAV_FRAME_LOCAL_NED)."""

    seq: int
    frame: int
    command: int
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    current: int = 0
    autocontinue: int = 1

    @classmethod
    def from_msg(cls, msg) -> "MissionWireItem":
        """From a MISSION_ITEM_INT (x, y scaled integers) or a MISSION_ITEM (floats)."""
        x, y = float(msg.x), float(msg.y)
        if msg.get_type() == "MISSION_ITEM_INT":
            scale = 1e-4 if msg.frame in LOCAL_FRAMES else 1e-7
            x, y = x * scale, y * scale
        return cls(int(msg.seq), int(msg.frame), int(msg.command), float(msg.param1), float(msg.param2),
                   float(msg.param3), float(msg.param4), x, y, float(msg.z), int(msg.current),
                   int(msg.autocontinue))

    def wire_xy(self) -> tuple[int, int]:
        """``x``, ``y`` as MISSION_ITEM_INT's scaled integers (1e-7 deg, or 1e-4 m in the local frames), clipped."""
        scale = 1e4 if self.frame in LOCAL_FRAMES else 1e7
        return (int(min(max(round(self.x * scale), -2 ** 31), 2 ** 31 - 1)),
                int(min(max(round(self.y * scale), -2 ** 31), 2 ** 31 - 1)))


def mission_items_from_waypoints(waypoints, altitude_m: float | None = None,
                                 payload_drop: tuple[int, float] | None = None) -> list[MissionItem]:
    """Mission items (seq 0 home, then a takeoff, then the waypoints) for ``sitl.model.missions`` waypoints.

    ``waypoints`` are objects with ``north_m, east_m, down_m, speed_m_s, hold_s`` (or tuples in that order), NED
    relative to home. The takeoff goes to ``altitude_m`` (default: the first waypoint's height). ``payload_drop``
    ``(waypoint index, kg)`` splits that waypoint's hold in two halves with a DO_GRIPPER release between them.
    """
    wps = []
    for w in waypoints:
        if not hasattr(w, "north_m"):
            n, e, d, *rest = w
            w = dataclasses.make_dataclass("W", ["north_m", "east_m", "down_m", "speed_m_s", "hold_s"])(
                n, e, d, rest[0] if rest else None, rest[1] if len(rest) > 1 else 0.0)
        wps.append(w)
    items = [MissionItem(CMD_NAV_WAYPOINT)]  # home
    if wps:
        alt = altitude_m if altitude_m is not None else -float(wps[0].down_m)
        items.append(MissionItem(CMD_NAV_TAKEOFF, down_m=-float(alt), relative=False))
    for k, w in enumerate(wps):
        hold = float(getattr(w, "hold_s", 0.0) or 0.0)
        drop = payload_drop is not None and int(payload_drop[0]) == k
        wp = MissionItem(CMD_NAV_WAYPOINT, float(w.north_m), float(w.east_m), float(w.down_m),
                         hold_s=hold / 2 if drop else hold, speed_m_s=getattr(w, "speed_m_s", None))
        items.append(wp)
        if drop:
            items.append(MissionItem(CMD_DO_GRIPPER, hold_s=0.0))
            items.append(dataclasses.replace(wp))
    return items


def wire_items(items, home, home_down_m: float = 0.0) -> list[MissionWireItem]:
    """:class:`MissionItem` s (seq 0 = home) in the wire form ArduPilot stores them: seq 0 home in MAV_FRAME_GLOBAL
    (``home`` = lat deg, lon deg, alt m MSL), NAV items in MAV_FRAME_GLOBAL_RELATIVE_ALT_INT about home, a
    DO_CHANGE_SPEED before each waypoint whose leg speed changes, DO_GRIPPER as a release. ``home_down_m``: home's
    own down coordinate in the items' NED frame (the altitudes on the wire are above home)."""
    out: list[MissionWireItem] = []
    lat0, lon0, alt0 = (float(x) for x in home)
    speed = None

    def add(frame, cmd, p1=0.0, p2=0.0, p3=0.0, p4=0.0, x=0.0, y=0.0, z=0.0):
        out.append(MissionWireItem(len(out), frame, cmd, float(p1), float(p2), float(p3), float(p4), float(x),
                                   float(y), float(z)))

    for k, it in enumerate(items):
        if k == 0:
            add(FRAME_GLOBAL, it.command, x=lat0, y=lon0, z=alt0)
        elif it.command == CMD_DO_GRIPPER:
            add(FRAME_MISSION, it.command, p1=1.0, p2=it.hold_s)
        elif it.command == CMD_DO_CHANGE_SPEED:
            add(FRAME_MISSION, it.command, p1=1.0, p2=it.speed_m_s or -1.0, p3=-1.0)
            speed = it.speed_m_s
        elif it.command == CMD_NAV_TAKEOFF:
            add(FRAME_GLOBAL_RELATIVE_ALT_INT, it.command, z=home_down_m - it.down_m)
        else:
            if it.speed_m_s is not None and it.speed_m_s != speed:
                add(FRAME_MISSION, CMD_DO_CHANGE_SPEED, p1=1.0, p2=it.speed_m_s, p3=-1.0)
                speed = it.speed_m_s
            if not it.relative:
                add(FRAME_GLOBAL_RELATIVE_ALT_INT, it.command, p1=it.hold_s, z=home_down_m - it.down_m)
            else:
                lat, lon = latlon_from_ne(it.north_m, it.east_m, lat0, lon0)   # ArduPilot's flat earth
                add(FRAME_GLOBAL_RELATIVE_ALT_INT, it.command, p1=it.hold_s, x=lat, y=lon, z=home_down_m - it.down_m)
    return out


def local_item_from_wire(w: MissionWireItem, home, home_down_m: float = 0.0) -> MissionItem:
    """One wire item as the vehicle flies it: NED about home (``home`` = lat deg, lon deg, alt m MSL; ``home_down_m``
    home's own down coordinate), ArduPilot's rules: a global item at lat = lon = 0 is "here", NAV_TAKEOFF's altitude
    above home, a hold from param1 of NAV_WAYPOINT / NAV_LOITER_TIME, DO_CHANGE_SPEED's speed from param2 (≤ 0: no
    change). ValueError for a frame the vehicle does not fly (the inverse of :func:`wire_items`)."""
    cmd, frame, p1, p2 = w.command, w.frame, w.param1, w.param2
    if cmd == CMD_DO_CHANGE_SPEED:
        return MissionItem(cmd, speed_m_s=p2 if math.isfinite(p2) and p2 > 0 else None)
    if cmd == CMD_DO_GRIPPER:
        return MissionItem(cmd, hold_s=p2)
    if cmd == CMD_NAV_RETURN_TO_LAUNCH or frame == FRAME_MISSION:
        return MissionItem(cmd, relative=False)
    if frame == FRAME_LOCAL_NED:
        n, e, d = w.x, w.y, w.z
    elif frame in GLOBAL_FRAMES:
        if w.x == 0 and w.y == 0:           # ArduPilot: no position = here
            n = e = math.nan
        else:
            n, e = ne_from_latlon(w.x, w.y, home[0], home[1])
        d = -(w.z - home[2]) if frame in GLOBAL_MSL_FRAMES else home_down_m - w.z
    else:
        raise ValueError(f"frame {frame}")
    hold = p1 if cmd in (CMD_NAV_WAYPOINT, CMD_NAV_LOITER_TIME) and math.isfinite(p1) and p1 > 0 else 0.0
    here = not (math.isfinite(n) and math.isfinite(e))
    if cmd == CMD_NAV_TAKEOFF:
        return MissionItem(cmd, down_m=home_down_m - abs(w.z) if frame != FRAME_LOCAL_NED else d, relative=False)
    if cmd in (CMD_NAV_LAND, CMD_NAV_LOITER_UNLIM, CMD_NAV_LOITER_TIME) and here:
        return MissionItem(cmd, down_m=d, hold_s=hold, relative=False)
    if here:
        n, e = 0.0, 0.0
    return MissionItem(cmd, n, e, d, hold_s=hold)


def read_wpl(path) -> list[MissionWireItem]:
    """A QGC WPL 110 mission file (tab-separated: seq current frame command p1 p2 p3 p4 x y z autocontinue; seq 0 is
    home) as wire items. ValueError naming the problem (and the line) when it is not one."""
    import pathlib
    try:
        lines = pathlib.Path(path).read_text(encoding="utf-8").splitlines()
    except UnicodeDecodeError:
        raise ValueError("not a text file") from None
    if not lines or not lines[0].startswith("QGC WPL 110"):
        raise ValueError("not a mission (first line must be 'QGC WPL 110')")
    items = []
    for n, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        f = line.split()
        try:
            if len(f) != 12:
                raise ValueError
            items.append(MissionWireItem(int(f[0]), int(f[2]), int(f[3]), *(float(x) for x in f[4:11]),
                                         current=int(f[1]), autocontinue=int(f[11])))
        except ValueError:
            raise ValueError(f"line {n}: expected 12 fields (seq current frame command p1..p4 x y z "
                             f"autocontinue)") from None
    if not items:
        raise ValueError("no items")
    return items


def wpl_text(items) -> str:
    """QGC WPL 110 text of wire items (the format ground stations and ArduPilot's tools load)."""
    out = ["QGC WPL 110"]
    for it in items:
        out.append("\t".join([str(it.seq), str(it.current), str(it.frame), str(it.command)]
                              + [f"{v:.8f}" for v in (it.param1, it.param2, it.param3, it.param4)]
                              + [f"{it.x:.8f}", f"{it.y:.8f}", f"{it.z:.6f}", str(it.autocontinue)]))
    return "\n".join(out) + "\n"
