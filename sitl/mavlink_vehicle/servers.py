"""The simulated vehicle's protocol servers: parameters (PARAM_REQUEST_LIST / _READ / PARAM_SET, each answered with
PARAM_VALUE) and missions (upload, download, clear, set current; MISSION_ITEM_INT and MISSION_ITEM).

Uploads are driven by the vehicle as ArduPilot drives them: MISSION_REQUEST_INT for each item in turn, re-sent after
1 s of silence at most 5 times, then the upload is cancelled. Uploaded items are held in their wire form too, so a
download gives back what went up; a preloaded mission (``sitl run --mission``) is put in that form as ArduPilot stores
it.
"""

from __future__ import annotations

import math
import time

from infra.mavlink.frames import LOCAL_FRAMES
from infra.mavlink.mission import MAX_MISSION_ITEMS, MissionItem, MissionWireItem, local_item_from_wire, wire_items
from sitl.mavlink_vehicle.fields import int32, text_field
from sitl.vehicle_params import INT_RANGES, PARAMS, plant_params

UPLOAD_RETRY_S = 1.0      # silence after which the item is asked for again
UPLOAD_MAX_RETRIES = 5


class ParamServer:
    """The vehicle's parameters (:data:`sitl.vehicle_params.PARAMS`, then the plant's
    :func:`~sitl.vehicle_params.plant_params`) over the parameter protocol of ``endpoint``.

    Each PARAM_VALUE carries its ArduPilot wire type (``param_type``), its value as a float as ArduPilot sends it
    (an integer parameter's value, not its bytes), the count of every parameter and its index in that one order, so
    a download by index and one by name agree. A PARAM_SET of an integer parameter is rounded as ``AP_Param``
    rounds it (towards zero after adding 0.01 away from zero: 2.999 is 3, 2.7 is 2); the echo carries the value now
    in force (the old one if refused, and always for the plant's read-only ones).
    """

    def __init__(self, endpoint):
        self.ep = endpoint
        self._plant = None

    def handlers(self) -> dict:
        """Message type -> ``handler(link, msg)``."""
        return {"PARAM_REQUEST_LIST": self._on_param_request_list, "PARAM_REQUEST_READ": self._on_param_request_read,
                "PARAM_SET": self._on_param_set}

    def plant_values(self) -> dict[str, tuple[float, str]]:
        """The plant's read-only parameters, ``{name: (value, wire type)}`` (from its tank and flight pack)."""
        if self._plant is None:
            plant = self.ep.vehicle.plant
            battery = getattr(getattr(plant, "params", None), "battery", None)
            cap_ah = float(getattr(battery, "capacity_ah", None) or getattr(plant, "capacity_ah", 5.0))
            tank_l = float(getattr(self.ep.vehicle.state, "fuel_capacity_l", 0.0) or 0.0)
            self._plant = plant_params(tank_l, cap_ah)
        return self._plant

    def names(self) -> list[str]:
        """Every parameter in index order."""
        return list(PARAMS) + [n for n in self.plant_values() if n not in PARAMS]

    def value_and_type(self, name: str) -> tuple[float, str]:
        if name in PARAMS:
            return float(self.ep.vehicle.params[name]), PARAMS[name].wire_type
        return self.plant_values()[name]

    def _param_value(self, name: str, link, names: list[str] | None = None, by_name: bool = False) -> None:
        """One PARAM_VALUE. ``by_name``: the answer to a read by name or a PARAM_SET, whose param_index ArduPilot
        sends as 65535 (-1: GCS_Param's ``send_parameter_value`` and a by-name read keep the request's index)."""
        names = names or self.names()
        value, wire_type = self.value_and_type(name)
        self.ep.send(self.ep.enc.param_value_encode(name.encode("ascii"), value,
                                                    getattr(self.ep.mod, f"MAV_PARAM_TYPE_{wire_type}"), len(names),
                                                    65535 if by_name else names.index(name)), link)

    def _on_param_request_list(self, link, msg) -> None:
        if not self.ep.for_us(msg):
            return
        names = self.names()
        for name in names:
            self._param_value(name, link, names)

    def _on_param_request_read(self, link, msg) -> None:
        if not self.ep.for_us(msg):
            return
        names = self.names()
        name = text_field(msg.param_id)
        if msg.param_index >= 0:
            if msg.param_index >= len(names):
                self.ep.count("param_unknown")
                return
            name = names[msg.param_index]
        if name not in names:
            self.ep.count("param_unknown")
            return
        self._param_value(name, link, names, by_name=msg.param_index < 0)

    def _on_param_set(self, link, msg) -> None:
        if not self.ep.for_us(msg):
            return
        name = text_field(msg.param_id)
        if name not in PARAMS:
            if name in self.plant_values():
                self.ep.vehicle.say(f"{name} is the plant's: read-only"[:50], 4)
                self._param_value(name, link, by_name=True)
            else:
                self.ep.count("param_unknown")
            return
        value = float(msg.param_value)
        if PARAMS[name].wire_type in INT_RANGES and math.isfinite(value):
            value = float(math.trunc(value + math.copysign(0.01, value)))
        r = self.ep.vehicle.set_param(name, value)
        if not r.ok:
            self.ep.vehicle.say(r.reason[:50], 4)
        self._param_value(name, link, by_name=True)  # the value now in force (old value if refused)


class _Upload:
    """A mission upload in progress: who sends it, how many items, what has arrived."""

    def __init__(self, link, sysid, compid, count):
        self.link, self.sysid, self.compid, self.count = link, sysid, compid, count
        self.items: list = []
        self.last_wall = 0.0
        self.retries = 0


class MissionServer:
    """The mission protocol of ``endpoint``: uploads into the vehicle's mission, downloads of it.

    ``raw_mission`` holds the mission in wire form (seq, frame, command, autocontinue, p1..p4, x, y, z; x, y in
    degrees or metres, scalings undone), ``upload`` the upload in progress.
    """

    def __init__(self, endpoint):
        self.ep = endpoint
        self.upload: _Upload | None = None
        self.raw_mission: list[tuple] = []   # what was uploaded, for download

    def handlers(self) -> dict:
        """Message type -> ``handler(link, msg)``."""
        return {"MISSION_COUNT": self._on_mission_count, "MISSION_ITEM_INT": self._on_mission_item_int,
                "MISSION_ITEM": self._on_mission_item, "MISSION_REQUEST_LIST": self._on_mission_request_list,
                "MISSION_REQUEST_INT": self._on_mission_request_int,
                "MISSION_REQUEST": self._on_mission_request_int,
                "MISSION_ACK": self._on_mission_ack,
                "MISSION_CLEAR_ALL": self._on_mission_clear_all, "MISSION_SET_CURRENT": self._on_mission_set_current}

    def service(self) -> None:
        """Wall-clock chore: ask again for the item an upload waits for, or give the upload up."""
        up = self.upload
        if up is not None and time.monotonic() - up.last_wall > UPLOAD_RETRY_S:
            if up.retries >= UPLOAD_MAX_RETRIES:
                self.upload = None
                self._mission_ack(up.link, up.sysid, up.compid, self.ep.mod.MAV_MISSION_OPERATION_CANCELLED)
            else:
                up.retries += 1
                self._request_next()

    def _mission_ack(self, link, sysid, compid, result: int, mission_type: int = 0) -> None:
        self.ep.send(self.ep.enc.mission_ack_encode(sysid, compid, result, mission_type), link)

    def _on_mission_count(self, link, msg) -> None:
        if not self.ep.for_us(msg):
            return
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        mtype = getattr(msg, "mission_type", 0)
        if mtype != 0:
            self._mission_ack(link, *src, self.ep.mod.MAV_MISSION_UNSUPPORTED, mtype)
            return
        if msg.count > MAX_MISSION_ITEMS:
            self._mission_ack(link, *src, self.ep.mod.MAV_MISSION_NO_SPACE)
            return
        if msg.count == 0:
            self.raw_mission = []
            self.ep.vehicle.set_mission([])
            self._mission_ack(link, *src, self.ep.mod.MAV_MISSION_ACCEPTED)
            return
        self.upload = _Upload(link, *src, msg.count)
        self._request_next()

    def _request_next(self) -> None:
        up = self.upload
        up.last_wall = time.monotonic()
        self.ep.send(self.ep.enc.mission_request_int_encode(up.sysid, up.compid, len(up.items)), up.link)

    def _on_mission_item_int(self, link, msg, scale: float = 1e-7) -> None:
        if not self.ep.for_us(msg):
            return
        if msg.current in (2, 3) and getattr(msg, "mission_type", 0) == 0:
            # GCS_MAVLINK::handle_mission_item: current 2 is a "guided mode" waypoint (MAVProxy's guided LAT LON
            # ALT), not part of the mission: ACCEPTED if flown to, ERROR if not (not GUIDED, not a waypoint, a bad
            # position, disarmed); current 3 an altitude change ArduCopter acknowledges and does nothing with
            src = (msg.get_srcSystem(), msg.get_srcComponent())
            ok = msg.current == 3 or self.ep.command_handler.guided_waypoint(msg)
            self._mission_ack(link, *src, self.ep.mod.MAV_MISSION_ACCEPTED if ok else self.ep.mod.MAV_MISSION_ERROR)
            return
        up = self.upload
        if up is None or getattr(msg, "mission_type", 0) != 0:
            self.ep.count("mission_unexpected")
            return
        if msg.seq != len(up.items):
            self.ep.count("mission_out_of_sequence")
            self._request_next()
            return
        frame = msg.frame
        local = frame in LOCAL_FRAMES
        xs = 1e-4 if local and scale != 1.0 else scale  # MISSION_ITEM_INT: local x, y are m * 1e4
        raw = (msg.seq, frame, msg.command, msg.autocontinue, msg.param1, msg.param2, msg.param3, msg.param4,
               msg.x * xs, msg.y * xs, msg.z)
        if not all(math.isfinite(x) for x in raw[8:]):
            self.upload = None
            self._mission_ack(link, up.sysid, up.compid, self.ep.mod.MAV_MISSION_INVALID)
            return
        up.items.append(raw)
        if len(up.items) < up.count:
            self._request_next()
            return
        self.upload = None
        try:
            items = [self._to_item(r) for r in up.items]
        except ValueError:
            self._mission_ack(link, up.sysid, up.compid, self.ep.mod.MAV_MISSION_UNSUPPORTED_FRAME)
            return
        self.raw_mission = up.items
        self.ep.vehicle.set_mission(items)
        self._mission_ack(link, up.sysid, up.compid, self.ep.mod.MAV_MISSION_ACCEPTED)
        self.ep.vehicle.say(f"Flight plan received ({len(items)} items)")

    def _on_mission_item(self, link, msg) -> None:
        self._on_mission_item_int(link, msg, scale=1.0)

    def _to_item(self, raw) -> MissionItem:
        """One uploaded item → local :class:`MissionItem` (NED about the home position):
        :func:`infra.mavlink.mission.local_item_from_wire`."""
        seq, frame, cmd, auto, p1, p2, p3, p4, x, y, z = raw
        return local_item_from_wire(MissionWireItem(seq, frame, cmd, p1, p2, p3, p4, x, y, z, autocontinue=auto),
                                    self.ep.home, float(self.ep.vehicle.ms.home_ned_m[2]))

    def _raw_from_items(self, items) -> list[tuple]:
        """A preloaded mission (``sitl run --mission``) in the wire form a download returns, as ArduPilot stores
        it (:func:`infra.mavlink.mission.wire_items`, which ``sitl ardupilot`` uploads too; the inverse of
        :meth:`_to_item`), as (seq, frame, command, autocontinue, p1..p4, x, y, z) rows."""
        home_down = float(self.ep.vehicle.ms.home_ned_m[2])
        return [(w.seq, w.frame, w.command, 1, w.param1, w.param2, w.param3, w.param4, w.x, w.y, w.z)
                for w in wire_items(items, self.ep.home, home_down)]

    def _on_mission_request_list(self, link, msg) -> None:
        if not self.ep.for_us(msg):
            return
        if not self.raw_mission and self.ep.vehicle.ms.mission:
            self.raw_mission = self._raw_from_items(self.ep.vehicle.ms.mission)
        mtype = getattr(msg, "mission_type", 0)
        count = len(self.raw_mission) if mtype == 0 else 0
        self.ep.send(self.ep.enc.mission_count_encode(msg.get_srcSystem(), msg.get_srcComponent(), count, mtype), link)

    def _on_mission_request_int(self, link, msg) -> None:
        """One item of a download: MISSION_ITEM_INT for MISSION_REQUEST_INT, MISSION_ITEM (floats) for the older
        MISSION_REQUEST, as ArduPilot answers each. The frame comes back as it went up. (Deliberate difference:
        ArduPilot keeps only the altitude's meaning and reports the plain frame numbers, GLOBAL_RELATIVE_ALT_INT
        back as GLOBAL_RELATIVE_ALT, AP_Mission's mission_cmd_to_mavlink_int; the companion's mission test holds
        our download to what it uploaded, frame for frame.)"""
        if not self.ep.for_us(msg):
            return
        if not 0 <= msg.seq < len(self.raw_mission):
            self._mission_ack(link, msg.get_srcSystem(), msg.get_srcComponent(),
                              self.ep.mod.MAV_MISSION_INVALID_SEQUENCE)
            return
        seq, frame, cmd, auto, p1, p2, p3, p4, x, y, z = self.raw_mission[msg.seq]
        current = int(seq == self.ep.vehicle.ms.mission_index)
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if msg.get_type() == "MISSION_REQUEST":
            self.ep.send(self.ep.enc.mission_item_encode(*src, seq, frame, cmd, current, auto, p1, p2, p3, p4,
                                                         float(x), float(y), z), link)
            return
        xs = 1e4 if frame in LOCAL_FRAMES else 1e7
        self.ep.send(self.ep.enc.mission_item_int_encode(*src, seq, frame, cmd, current, auto, p1, p2, p3, p4,
                                                         int32(x * xs), int32(y * xs), z), link)

    def _on_mission_clear_all(self, link, msg) -> None:
        if not self.ep.for_us(msg):
            return
        self.raw_mission = []
        self.upload = None
        self.ep.vehicle.set_mission([])
        self._mission_ack(link, msg.get_srcSystem(), msg.get_srcComponent(), self.ep.mod.MAV_MISSION_ACCEPTED,
                          getattr(msg, "mission_type", 0))

    def _on_mission_set_current(self, link, msg) -> None:
        if not self.ep.for_us(msg):
            return
        if self.ep.vehicle.set_mission_current(int(msg.seq)).ok:
            self.ep.send_named("MISSION_CURRENT")

    def _on_mission_ack(self, link, msg) -> None:
        """The end of a download: nothing to do."""
