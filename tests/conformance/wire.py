"""Client-side MAVLink helpers the checks share: the mission protocol (upload, download) as a ground station runs
it, a small test mission about home, and field decoding."""

from __future__ import annotations

import math

from infra.mavlink.frames import FRAME_GLOBAL_RELATIVE_ALT_INT, ned_to_global
from infra.mavlink.mission import MissionWireItem
from tests.conformance.client import MAV, Client, Timeout

UNSET_CELL = 65535   # BATTERY_STATUS.voltages: a cell not reported


def battery_voltage_v(b) -> float:
    """A BATTERY_STATUS's total voltage, V: the sum of the reported cells (ArduPilot puts the pack's voltage in
    the cells when it knows no cell count)."""
    cells = [v for v in b.voltages if v != UNSET_CELL]
    return sum(cells) / 1000.0


def square_mission(home, alt_m: float = 15.0, side_m: float = 40.0) -> list[dict]:
    """home, takeoff to ``alt_m``, three corners of a square of ``side_m`` north-east of home."""
    lat0, lon0 = home
    def item(cmd, n, e, z):
        lat, lon, _ = ned_to_global(n, e, 0.0, (lat0, lon0, 0.0))
        return dict(command=cmd, frame=FRAME_GLOBAL_RELATIVE_ALT_INT, x=round(lat * 1e7), y=round(lon * 1e7), z=z)
    return [item(MAV.MAV_CMD_NAV_WAYPOINT, 0, 0, 0.0), item(MAV.MAV_CMD_NAV_TAKEOFF, 0, 0, alt_m),
            item(MAV.MAV_CMD_NAV_WAYPOINT, side_m, 0, alt_m), item(MAV.MAV_CMD_NAV_WAYPOINT, side_m, side_m, alt_m),
            item(MAV.MAV_CMD_NAV_WAYPOINT, 0, side_m, alt_m)]


def upload(c: Client, items: list[dict], sim_s: float = 20.0) -> None:
    """MISSION_COUNT, then MISSION_ITEM_INT for each MISSION_REQUEST(_INT); asserts MISSION_ACK ACCEPTED."""
    c.drain(0.05)
    c.m.mav.mission_count_send(1, 1, len(items), MAV.MAV_MISSION_TYPE_MISSION)
    while True:
        m = c.wait(lambda m: m.get_type() in ("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"), sim_s,
                   "MISSION_REQUEST or MISSION_ACK")
        if m.get_type() == "MISSION_ACK":
            assert m.type == MAV.MAV_MISSION_ACCEPTED, f"MISSION_ACK type {m.type}"
            return
        it = items[m.seq]
        c.m.mav.mission_item_int_send(1, 1, m.seq, it["frame"], it["command"], 1 if m.seq == 0 else 0, 1,
                                      it.get("p1", 0), it.get("p2", 0), it.get("p3", 0), it.get("p4", 0),
                                      it["x"], it["y"], it["z"], MAV.MAV_MISSION_TYPE_MISSION)


def download(c: Client, sim_s: float = 20.0) -> list[MissionWireItem]:
    """MISSION_REQUEST_LIST, then MISSION_REQUEST_INT each seq (re-asked once on a lost reply); MISSION_ACK."""
    c.drain(0.05)
    c.m.mav.mission_request_list_send(1, 1, MAV.MAV_MISSION_TYPE_MISSION)
    n = c.wait_msg("MISSION_COUNT", 5.0).count
    out = []
    for seq in range(n):
        for attempt in range(3):
            c.m.mav.mission_request_int_send(1, 1, seq, MAV.MAV_MISSION_TYPE_MISSION)
            try:
                m = c.wait_msg("MISSION_ITEM_INT", 2.0, lambda m: m.seq == seq, f"MISSION_ITEM_INT {seq}")
                break
            except Timeout:
                if attempt == 2:
                    raise
        out.append(MissionWireItem.from_msg(m))
    c.m.mav.mission_ack_send(1, 1, MAV.MAV_MISSION_ACCEPTED, MAV.MAV_MISSION_TYPE_MISSION)
    return out


def bearing_deg(lat1, lon1, lat2, lon2) -> float:
    """Flat-earth bearing from point 1 to point 2, degrees 0..360 (north 0, east 90)."""
    dn = math.radians(lat2 - lat1)
    de = math.radians(lon2 - lon1) * math.cos(math.radians(lat1))
    return math.degrees(math.atan2(de, dn)) % 360.0


def angle_diff_deg(a: float, b: float) -> float:
    return abs((a - b + 180.0) % 360.0 - 180.0)
