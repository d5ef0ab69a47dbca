"""The companion's MAVLink 2 client: one vehicle (system 1, component 1) over UDP, pymavlink underneath.

:class:`Link` opens ``mavutil.mavlink_connection('udpin:HOST:PORT')`` as system 255, component 190
(MAV_COMP_ID_ONBOARD_COMPUTER) with the ``hybrid_uav`` dialect of :mod:`infra.mavlink.dialect` (ardupilotmega plus
HYBRID_BATTERY_SETPOINT), waits for the vehicle's heartbeat, requests its streams with SET_MESSAGE_INTERVAL, changes
mode, arms and takes off, heartbeats once a wall second (as an onboard controller: ArduPilot sends STATUSTEXT only to
links that heartbeat), and hands what arrives to :class:`companion.telemetry.Telemetry` (the companion's view of
the vehicle, decoded there). Outgoing setpoints pass :class:`companion.limits.SetpointLimits` first; a non-finite
value anywhere in a setpoint raises :class:`companion.limits.NonFiniteSetpoint` and nothing is sent: the control
loop takes that as a failsafe. Every MAVLink number (commands, results, frames, type-mask bits, modes) is
:mod:`infra.mavlink`'s, the vehicle's own.

Receiving bypasses ``mavfile.recv_msg`` (whose per-message bookkeeping costs more than the decoding): each datagram
is read from the connection's own socket and decoded with the connection's own ``MAVLink.parse_buffer``; the
sender's address is kept so replies go to the vehicle the link locked on (the first heartbeat of ``target_system``),
never to whoever else writes to the port. Stale or duplicated LOCAL_POSITION_NED / ATTITUDE (a lossy or reordering
link) are dropped by their ``time_boot_ms``.

Mission protocol: :meth:`Link.download_mission` (MISSION_REQUEST_LIST → MISSION_COUNT → MISSION_REQUEST_INT per
item → MISSION_ITEM_INT, each request retried, MISSION_ACK at the end) and :meth:`Link.upload_mission` (the other
direction) carry :class:`infra.mavlink.mission.MissionWireItem` (the wire's integer scalings undone: degrees for the
global frames, metres for the local ones). HOME_POSITION is kept in :attr:`Link.home` (lat deg, lon deg, alt m MSL).

A vehicle restart is noticed, never followed: LOCAL_POSITION_NED / ATTITUDE whose ``time_boot_ms`` goes back by
more than :attr:`Link.restart_backstep_s`, or a HEARTBEAT with another system id from the vehicle's address, sets
:attr:`Link.restart_reason` (the control loop takes it as a lost link); a HEARTBEAT of the target system from a new
address while the locked vehicle is silent is only recorded (``counters['new_vehicle']``, :attr:`Link.new_vehicle`),
since the heartbeat and stale-position rules already stop the loop.

Signing (optional): :meth:`Link.open` with a 32-byte key signs everything sent and drops every packet that is not
validly signed with that key, unsigned ones included, counting them in ``counters['bad_data']``. The check is
:func:`infra.mavlink.signing.enable_signing`'s, the vehicle's: the signature first, then the stream's timestamp, so
a forged frame cannot lock a stream out.

Nothing is opened by the constructor; nothing happens at import.
"""

from __future__ import annotations

import math
import os
import select
import time

import numpy as np

from companion.limits import NonFiniteSetpoint, SetpointLimits, all_finite
from companion.telemetry import TELEMETRY_MESSAGES, Stale, Telemetry, generator_fields_for
from infra.mavlink.commands import (AUX_GENERATOR, AUX_GENERATOR_POSITIONS, CMD_COMPONENT_ARM_DISARM,
                                    CMD_DO_AUX_FUNCTION, CMD_DO_GRIPPER, CMD_DO_SET_MODE, CMD_LOWEHEISER_SET_STATE,
                                    CMD_NAV_TAKEOFF, CMD_REQUEST_MESSAGE, CMD_SET_MESSAGE_INTERVAL, COPTER_MODES,
                                    LOWEHEISER_FULL_THROTTLE_RPM, MISSION_ACCEPTED, MISSION_TYPE_MISSION,
                                    RESULT_ACCEPTED)
from infra.mavlink.dialect import BATTERY_SETPOINT_NAME, GENERATOR_SETPOINT_NAME
from infra.mavlink.frames import FRAME_LOCAL_NED, MASK_ACC, MASK_POS, MASK_VEL, MASK_YAW, MASK_YAW_RATE
from infra.mavlink.mission import MissionWireItem
from infra.mavlink.signing import check_signing_key, enable_signing

os.environ.setdefault("MAVLINK20", "1")   # GENERATOR_STATUS (id 373) exists only in MAVLink 2

__all__ = ["Link", "LinkError", "parse_connect", "BATTERY_TRANSPORTS", "ENGINE_TRANSPORTS", "SOURCE_SYSTEM",
           "SOURCE_COMPONENT", "SCRIPT_ECHO_NAME"]

SOURCE_SYSTEM = 255
SOURCE_COMPONENT = 190                    # MAV_COMP_ID_ONBOARD_COMPUTER
#: The battery setpoint's two encodings (see :class:`Link`); the named value (infra.mavlink.dialect.BATTERY_SETPOINT_NAME)
#: is what the ArduPilot script reads.
BATTERY_TRANSPORTS = ("auto", "dialect", "named-value")
#: a parameter the ArduPilot script adds: a vehicle that has it runs the script (``auto`` → named-value)
SCRIPT_PARAM = "HBS_ENABLE"
#: The engine command's two encodings: MAV_CMD_LOWEHEISER_SET_STATE (our vehicle) or MAV_CMD_DO_AUX_FUNCTION with
#: ArduPilot's generator aux function (the only way a ground station starts and stops ArduPilot's generator drivers)
ENGINE_TRANSPORTS = ("loweheiser", "aux")
#: what the ArduPilot script reports back: the applied battery setpoint, W (NaN passive), NAMED_VALUE_FLOAT at 2 Hz
SCRIPT_ECHO_NAME = "HBS_W"
# The type masks the link sends (SET_POSITION_TARGET_LOCAL_NED; a set bit ignores the field), from infra's groups.
MASK_POS_VEL_ACC_YAW = MASK_YAW_RATE                     # 0x800: everything but the yaw rate (fields left out add bits)
MASK_ACC_YAW = MASK_POS | MASK_VEL | MASK_YAW_RATE       # 0x83F: an acceleration target + yaw (the lqr-* laws)
MASK_TICK = MASK_POS | MASK_VEL | MASK_ACC | MASK_YAW | MASK_YAW_RATE  # 0xDFF: a pure lockstep clock tick


class LinkError(RuntimeError):
    """The link could not be set up (no heartbeat, a command refused, ...); the message says what."""


def parse_connect(spec: str) -> tuple[str, str, int]:
    """``udpin:HOST:PORT`` / ``udpout:HOST:PORT`` (``udp:`` = ``udpin:``) → (kind, host, port); ValueError else."""
    kind, sep, rest = str(spec).partition(":")
    if not sep or kind not in ("udpin", "udpout", "udp"):
        raise ValueError(f"bad --connect {spec!r}: expected udpin:HOST:PORT")
    host, sep, port = rest.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"bad --connect {spec!r}: expected udpin:HOST:PORT")
    return ("udpin" if kind == "udp" else kind), host, int(port)


class Link:
    """A MAVLink 2 link to one vehicle.

    Parameters
    ----------
    connect : ``udpin:HOST:PORT`` (listen; the vehicle's ``--out`` points here) or ``udpout:HOST:PORT``.
    limits : :class:`SetpointLimits` applied to every outgoing setpoint.
    signing_key : 32-byte MAVLink 2 secret key, or None for an unsigned link.
    target_system, target_component : the vehicle's ids.
    battery_transport : how the battery setpoint travels: "dialect" (HYBRID_BATTERY_SETPOINT), "named-value"
        (NAMED_VALUE_FLOAT "HBS_SETP", which stock ArduPilot firmware hands to a Lua script:
        ``ardupilot/scripts/hybrid_battery_setpoint.lua``) or "auto" (:meth:`resolve_battery_transport`).
    """

    def __init__(self, connect: str, limits: SetpointLimits | None = None, signing_key: bytes | None = None,
                 target_system: int = 1, target_component: int = 1, source_system: int = SOURCE_SYSTEM,
                 source_component: int = SOURCE_COMPONENT, battery_transport: str = "auto"):
        if battery_transport not in BATTERY_TRANSPORTS:
            raise ValueError(f"battery transport must be one of {', '.join(BATTERY_TRANSPORTS)}, got "
                             f"{battery_transport!r}")
        self.battery_transport = battery_transport
        self.engine_transport = "loweheiser"
        self.kind, self.host, self.port = parse_connect(connect)
        self.connect = connect
        self.limits = limits or SetpointLimits()
        self.signing_key = None if signing_key is None else check_signing_key(signing_key)
        self.target_system, self.target_component = int(target_system), int(target_component)
        self.source_system, self.source_component = int(source_system), int(source_component)
        self.conn = None
        self.mod = None
        self.mav = None
        self.tel = Telemetry()
        self.vehicle_addr = None
        self.excluded_addrs: set = set()     # earlier vehicles (forget_vehicle): never taken again
        self.acks: dict[int, tuple[int, float]] = {}       # command -> (result, wall time)
        self.params: dict[str, float] = {}
        self.statustext: list[tuple[int, str]] = []
        self.counters: dict[str, int] = {}
        self.sent_setpoints = 0
        self.sent_battery = 0
        self.sent_generator = 0
        self.last_battery_w: float | None = None
        self.on_message = None           # optional callable(msg) after each message is taken
        self.command_timeout_s = 0.5     # per attempt: a lost command or ack costs this much
        self.command_retries = 5
        self.home: tuple[float, float, float] | None = None    # HOME_POSITION: lat deg, lon deg, alt m MSL
        #: SYS_STATUS onboard_control_sensors_(present, enabled, health) bit fields, None until one came
        self.sensors: tuple[int, int, int] | None = None
        #: the script's echo (SCRIPT_ECHO_NAME): how many came, and the last value, W (NaN: passive)
        self.echo_count = 0
        self.echo_w = math.nan
        self._mission_count: int | None = None
        self._mission_count_at = -math.inf
        self._mission_items: dict[int, MissionWireItem] = {}
        self._mission_acks: list[tuple[int, float]] = []       # (MAV_MISSION_RESULT, wall time)
        self._mission_requests: list[tuple[int, float]] = []   # (seq, wall time) the vehicle asked for (upload)
        #: set when the vehicle this link locked on restarted (see the module docstring); the loop fails safe
        self.restart_reason: str | None = None
        self.restart_backstep_s = 1.0
        self.new_vehicle: tuple | None = None                  # (address, wall time) of a new vehicle process
        self.replaced_after_s = 0.5      # the locked vehicle silent this long: a new address is looked at
        self._last_rx = -math.inf        # wall time of the last datagram from the locked vehicle
        #: our own deafness (see :meth:`poll`): a stretch longer than this between two reads of the socket, or a
        #: wait that overslept by more than this, ends at ``heard_from``
        self.deaf_threshold_s = math.inf
        self.heard_from = -math.inf      # wall time since which the socket has been read without a deaf stretch
        self.deaf_max_s = 0.0            # the longest deaf stretch seen
        self._read_at = -math.inf        # wall time the last poll finished reading
        #: our own HEARTBEAT, every this many wall seconds from :meth:`poll` (ArduPilot routes STATUSTEXT only to
        #: links that heartbeat, and its GCS failsafe watches them); None: never
        self.heartbeat_every_s: float | None = 1.0
        self._heartbeat_at = -math.inf

    # ----------------------------------------------------------------------------------------------- lifecycle
    def open(self) -> "Link":
        if self.conn is not None:
            return self
        from pymavlink import mavutil

        from infra.mavlink import dialect
        self.mod = dialect.load()
        self.conn = mavutil.mavlink_connection(f"{self.kind}:{self.host}:{self.port}",
                                               source_system=self.source_system,
                                               source_component=self.source_component)
        # the connection's own parser, but for the hybrid_uav dialect (HYBRID_BATTERY_SETPOINT)
        self.mav = self.mod.MAVLink(self.conn, srcSystem=self.source_system, srcComponent=self.source_component)
        self.mav.robust_parsing = True
        self.conn.mav = self.mav
        if self.signing_key is not None:
            enable_signing(self.mav, self.signing_key)      # nothing accepted unsigned
        return self

    def close(self) -> None:
        if self.conn is not None:
            try:
                self.conn.close()
            except OSError:
                pass
            self.conn = None

    def __enter__(self):
        return self.open()

    def __exit__(self, *exc):
        self.close()

    def count(self, what: str, n: int = 1) -> None:
        self.counters[what] = self.counters.get(what, 0) + n

    def forget_vehicle(self) -> None:
        """Drop the lock on the vehicle's address and all telemetry, to take a new vehicle process on the same port
        (its address is never taken again)."""
        if self.vehicle_addr is not None:
            self.excluded_addrs.add(self.vehicle_addr)
        self.vehicle_addr = None
        self.tel = Telemetry()
        self.acks.clear()
        self.home = None
        self.restart_reason = None
        self.new_vehicle = None
        self._last_rx = -math.inf
        if self.conn is not None and self.kind == "udpin":
            self.conn.clients = set()
            self.conn.clients_last_alive = {}

    # ------------------------------------------------------------------------------------------------ receiving
    def poll(self, timeout_s: float = 0.0) -> int:
        """Take every datagram waiting (waiting up to ``timeout_s`` for the first); return messages taken.

        It also keeps account of our own deafness: the time between two reads of the socket, and how far a wait
        overslept its timeout. A stretch longer than ``deaf_threshold_s`` (the loop sets one control period) means
        this process was not running (a stall of the machine or the scheduler, not the vehicle's doing: the vehicle,
        on the same machine or not, may not have been able to send either); ``heard_from`` is then moved to the end
        of it, so that a staleness check can wait until it has listened for a while before blaming the link."""
        sock = self.conn.port
        t_in = time.monotonic()
        if self.heartbeat_every_s is not None and t_in - self._heartbeat_at >= self.heartbeat_every_s:
            self.send_heartbeat()
        if timeout_s > 0:
            r, _, _ = select.select([sock], [], [], timeout_s)
            t_up = time.monotonic()
            self._deafness(t_in, t_up, timeout_s)
            if not r:
                self._read_at = t_up
                return 0
        else:
            self._deafness(t_in, t_in, 0.0)
        n = 0
        while True:
            try:
                data, addr = sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:            # ICMP port unreachable after the vehicle went away
                self.count("recv_error")
                break
            n += self._datagram(data, addr)
        self._read_at = time.monotonic()
        return n

    def _deafness(self, t_in: float, t_up: float, slept_s: float) -> None:
        deaf = max(t_in - self._read_at, (t_up - t_in) - slept_s)
        if deaf > self.deaf_threshold_s:
            self.heard_from = t_up
            self.deaf_max_s = max(self.deaf_max_s, deaf)
            self.count("deaf")

    def listened_s(self, now: float | None = None) -> float:
        """Wall time since the last deaf stretch of this process (:meth:`poll`); inf when there was none."""
        return (time.monotonic() if now is None else now) - self.heard_from

    def _datagram(self, data: bytes, addr) -> int:
        if (self.vehicle_addr is not None and addr != self.vehicle_addr) or addr in self.excluded_addrs:
            self.count("other_sender")
            if self.vehicle_addr is not None and addr not in self.excluded_addrs and \
                    time.monotonic() - self._last_rx > self.replaced_after_s:
                self._look_at_new_sender(data, addr)
            return 0
        if self.vehicle_addr is not None:
            self._last_rx = time.monotonic()
        msgs = self._parse(data)
        if msgs is None:
            return 0
        k = 0
        for msg in msgs:
            if msg.get_type() == "BAD_DATA":
                self.count("bad_data")
                if "signature" in str(getattr(msg, "reason", "")):
                    self.count("bad_signature")   # unsigned, wrongly signed or replayed: dropped, counted
                continue
            if msg.get_srcSystem() != self.target_system:
                self.count("other_system")
                if self.vehicle_addr is not None and msg.get_type() == "HEARTBEAT" and \
                        msg.get_srcComponent() == self.target_component and self.restart_reason is None:
                    self.restart_reason = (f"the vehicle's address {addr[0]}:{addr[1]} now sends as system "
                                           f"{msg.get_srcSystem()}, not {self.target_system}")
                continue
            if self.vehicle_addr is None:
                if msg.get_type() != "HEARTBEAT" or msg.get_srcComponent() != self.target_component:
                    continue
                self.vehicle_addr = addr
                self._last_rx = time.monotonic()
                if self.kind == "udpin":
                    self.conn.clients = {addr}
                    self.conn.clients_last_alive = {addr: time.time()}
            self._take(msg)
            k += 1
        return k

    def _look_at_new_sender(self, data: bytes, addr) -> None:
        """The locked vehicle has gone quiet and someone else sends: record a heartbeat of the target system."""
        if self.new_vehicle is not None and self.new_vehicle[0] == addr:
            return
        for msg in self._parse(data) or []:
            if msg.get_type() == "HEARTBEAT" and msg.get_srcSystem() == self.target_system and \
                    msg.get_srcComponent() == self.target_component:
                self.new_vehicle = (addr, time.monotonic())
                self.count("new_vehicle")
                return

    def _parse(self, data: bytes):
        mav = self.mav
        # a datagram carries whole frames: whatever a bad header left waiting is junk
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = self.mod.HEADER_LEN_V1 + 2
        mav.have_prefix_error = False
        try:
            return mav.parse_buffer(data) or []
        except Exception:  # noqa: BLE001 - a parser raising on garbage must not stop the loop
            self.count("bad_data")
            return None

    def _went_back(self, what: str, ts: float, last: float) -> None:
        if last - ts > self.restart_backstep_s and self.restart_reason is None:
            self.restart_reason = f"{what} time_boot_ms went back from {last:.1f} s to {ts:.1f} s (a reboot)"

    def _take(self, msg) -> None:
        t = msg.get_type()
        tel = self.tel
        now = time.monotonic()
        if t in TELEMETRY_MESSAGES:
            taken = tel.take(msg, self.target_component)
            if taken is None:
                return
            if isinstance(taken, Stale):
                self.count(taken.counter)
                self._went_back(taken.message, taken.time_boot_s, taken.held_time_boot_s)
                return
            t = taken
        elif t == "COMMAND_ACK":
            self.acks[int(msg.command)] = (int(msg.result), now)
        elif t in ("MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ITEM", "MISSION_ACK", "MISSION_REQUEST_INT",
                   "MISSION_REQUEST"):
            if msg.target_system not in (0, self.source_system) or \
                    getattr(msg, "mission_type", 0) != MISSION_TYPE_MISSION:
                self.count("mission_not_for_us")
                return
            if t == "MISSION_COUNT":
                self._mission_count, self._mission_count_at = int(msg.count), now
            elif t == "MISSION_ACK":
                self._mission_acks.append((int(msg.type), now))
                del self._mission_acks[:-20]
            elif t in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
                self._mission_requests.append((int(msg.seq), now))
                del self._mission_requests[:-20]
            else:
                self._mission_items[int(msg.seq)] = MissionWireItem.from_msg(msg)
        elif t == "HOME_POSITION":
            self.home = (msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)
        elif t == "SYS_STATUS":
            self.sensors = (int(msg.onboard_control_sensors_present), int(msg.onboard_control_sensors_enabled),
                            int(msg.onboard_control_sensors_health))
        elif t == "NAMED_VALUE_FLOAT":
            name = msg.name.decode("ascii", "replace") if isinstance(msg.name, bytes) else str(msg.name)
            if name.split("\x00", 1)[0] == SCRIPT_ECHO_NAME:
                self.echo_count += 1
                self.echo_w = float(msg.value)
        elif t == "PARAM_VALUE":
            name = msg.param_id.decode("ascii", "replace") if isinstance(msg.param_id, bytes) else msg.param_id
            self.params[name.split("\x00", 1)[0]] = float(msg.param_value)
        elif t == "STATUSTEXT":
            self.count("statustext")
            text = msg.text.decode("ascii", "replace") if isinstance(msg.text, bytes) else str(msg.text)
            self.statustext.append((int(msg.severity), text.split("\x00", 1)[0]))
            del self.statustext[:-50]
        tel.stamp(t, now)
        if self.on_message is not None:
            self.on_message(msg)

    def wait_heartbeat(self, timeout_s: float = 10.0) -> bool:
        """Wait for the vehicle's heartbeat (and lock onto its address); False on timeout."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            self.poll(min(0.1, max(end - time.monotonic(), 0.0)))
            if "HEARTBEAT" in self.tel.last_seen:
                return True
        return False

    def wait_for(self, cond, timeout_s: float) -> bool:
        end = time.monotonic() + timeout_s
        while True:
            if cond():
                return True
            left = end - time.monotonic()
            if left <= 0:
                return False
            self.poll(min(0.05, left))

    # ------------------------------------------------------------------------------------------ mission protocol
    def download_mission(self, timeout_s: float | None = None, retries: int | None = None) -> list[MissionWireItem]:
        """The vehicle's mission (MISSION_REQUEST_LIST → MISSION_COUNT → MISSION_REQUEST_INT / MISSION_ITEM_INT per
        item → MISSION_ACK), each request resent up to ``retries`` times after ``timeout_s`` (defaults: the command
        ones). ``[]`` when the vehicle has none (seq 0, home, counts as an item). LinkError if the vehicle stops
        answering or refuses (its MISSION_ACK error)."""
        timeout_s = self.command_timeout_s if timeout_s is None else timeout_s
        retries = self.command_retries if retries is None else retries
        ts, tc = self.target_system, self.target_component
        self._mission_items.clear()
        acks0 = len(self._mission_acks)

        def refused():
            for code, _ in self._mission_acks[acks0:]:
                if code != MISSION_ACCEPTED:
                    return code
            return None

        count = None
        for _ in range(retries + 1):
            sent = time.monotonic()
            self.mav.mission_request_list_send(ts, tc, MISSION_TYPE_MISSION)
            if self.wait_for(lambda: self._mission_count_at >= sent or refused() is not None, timeout_s):
                if refused() is not None:
                    raise LinkError(f"the vehicle refused the mission download (MAV_MISSION_RESULT {refused()})")
                count = self._mission_count
                break
        if count is None:
            raise LinkError(f"no MISSION_COUNT from the vehicle within {retries + 1} requests")
        if count == 0:
            self.mav.mission_ack_send(ts, tc, MISSION_ACCEPTED, MISSION_TYPE_MISSION)
            return []
        items = []
        for seq in range(count):
            for _ in range(retries + 1):
                self.mav.mission_request_int_send(ts, tc, seq, MISSION_TYPE_MISSION)
                if self.wait_for(lambda: seq in self._mission_items or refused() is not None, timeout_s):
                    break
            code = refused()
            if code is not None:
                raise LinkError(f"the vehicle refused mission item {seq} (MAV_MISSION_RESULT {code})")
            if seq not in self._mission_items:
                raise LinkError(f"no MISSION_ITEM_INT {seq} of {count} from the vehicle within {retries + 1} "
                                f"requests")
            items.append(self._mission_items[seq])
        self.mav.mission_ack_send(ts, tc, MISSION_ACCEPTED, MISSION_TYPE_MISSION)
        self.count("mission_downloads")
        return items

    def upload_mission(self, items, timeout_s: float | None = None, retries: int | None = None) -> None:
        """Send ``items`` (:class:`MissionWireItem`, seq 0 = home) with the mission protocol: MISSION_COUNT, then
        MISSION_ITEM_INT for each MISSION_REQUEST(_INT) until the vehicle's MISSION_ACK. LinkError if it refuses
        or stops asking (MISSION_COUNT resent ``retries`` times while nothing is asked)."""
        timeout_s = self.command_timeout_s if timeout_s is None else timeout_s
        retries = self.command_retries if retries is None else retries
        items = list(items)
        ts, tc = self.target_system, self.target_component
        self._mission_requests.clear()
        acks0 = len(self._mission_acks)
        misses = 0
        served = 0
        self.mav.mission_count_send(ts, tc, len(items), MISSION_TYPE_MISSION)
        while True:
            got = self.wait_for(lambda: bool(self._mission_requests) or len(self._mission_acks) > acks0, timeout_s)
            if len(self._mission_acks) > acks0:
                code = self._mission_acks[acks0][0]
                if code != MISSION_ACCEPTED:
                    raise LinkError(f"the vehicle refused the mission (MAV_MISSION_RESULT {code})")
                if served < len(items) and items:
                    raise LinkError(f"the vehicle ended the upload after {served} of {len(items)} items")
                return
            if not got:
                misses += 1
                if misses > retries:
                    raise LinkError("the vehicle stopped asking for mission items")
                if served == 0:
                    self.mav.mission_count_send(ts, tc, len(items), MISSION_TYPE_MISSION)
                continue
            misses = 0
            while self._mission_requests:
                seq, _ = self._mission_requests.pop(0)
                if not 0 <= seq < len(items):
                    continue
                it = items[seq]
                x, y = it.wire_xy()
                self.mav.mission_item_int_send(ts, tc, seq, it.frame, it.command, it.current, it.autocontinue,
                                               it.param1, it.param2, it.param3, it.param4, x, y, it.z,
                                               MISSION_TYPE_MISSION)
                served = max(served, seq + 1)

    # -------------------------------------------------------------------------------------------------- sending
    def send_heartbeat(self) -> None:
        """HEARTBEAT as an onboard controller (MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID), state active."""
        try:
            self.mav.heartbeat_send(self.mod.MAV_TYPE_ONBOARD_CONTROLLER, self.mod.MAV_AUTOPILOT_INVALID, 0, 0,
                                    self.mod.MAV_STATE_ACTIVE)
        except OSError:              # nobody listening yet (udpout before the vehicle is up)
            self.count("send_error")
        self._heartbeat_at = time.monotonic()

    def command(self, cmd: int, params=(), timeout_s: float | None = None, retries: int | None = None) -> int | None:
        """COMMAND_LONG, resent (confirmation field counting up) until its COMMAND_ACK, waiting ``timeout_s``
        (default :attr:`command_timeout_s`) each time, ``retries`` times (default :attr:`command_retries`);
        the MAV_RESULT or None."""
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        timeout_s = self.command_timeout_s if timeout_s is None else timeout_s
        retries = self.command_retries if retries is None else retries
        for attempt in range(retries + 1):
            sent = time.monotonic()
            self.mav.command_long_send(self.target_system, self.target_component, cmd, attempt, *p)
            if self.wait_for(lambda: self.acks.get(cmd, (0, -math.inf))[1] >= sent, timeout_s):
                return self.acks[cmd][0]
        return None

    def command_nowait(self, cmd: int, params=()) -> None:
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        self.mav.command_long_send(self.target_system, self.target_component, cmd, 0, *p)

    def request_message_intervals(self, rates_hz: dict[str, float], timeout_s: float | None = None) -> dict[str, bool]:
        """SET_MESSAGE_INTERVAL per message name (rate ≤ 0: stop the stream); {name: accepted}."""
        out = {}
        for name, hz in rates_hz.items():
            msg_id = getattr(self.mod, f"MAVLINK_MSG_ID_{name}")
            us = -1.0 if hz <= 0 else 1e6 / hz
            out[name] = self.command(CMD_SET_MESSAGE_INTERVAL, (msg_id, us), timeout_s) == RESULT_ACCEPTED
        return out

    def request_message(self, name: str, timeout_s: float | None = None) -> bool:
        msg_id = getattr(self.mod, f"MAVLINK_MSG_ID_{name}")
        return self.command(CMD_REQUEST_MESSAGE, (msg_id,), timeout_s) == RESULT_ACCEPTED

    def set_mode(self, name: str, timeout_s: float | None = None) -> bool:
        r = self.command(CMD_DO_SET_MODE, (1, COPTER_MODES[name]), timeout_s)
        return r == RESULT_ACCEPTED

    def arm(self, arm: bool = True, timeout_s: float | None = None) -> bool:
        return self.command(CMD_COMPONENT_ARM_DISARM, (1.0 if arm else 0.0,), timeout_s) == RESULT_ACCEPTED

    def takeoff(self, alt_m: float, timeout_s: float | None = None) -> bool:
        return self.command(CMD_NAV_TAKEOFF, (0, 0, 0, 0, 0, 0, float(alt_m)), timeout_s) == RESULT_ACCEPTED

    def set_param(self, name: str, value: float, timeout_s: float | None = None, retries: int | None = None) -> bool:
        """PARAM_SET until the echo carries ``value`` (float32 compare)."""
        want = float(np.float32(value))
        timeout_s = self.command_timeout_s if timeout_s is None else timeout_s
        retries = self.command_retries if retries is None else retries
        for _ in range(retries + 1):
            self.params.pop(name, None)
            self.mav.param_set_send(self.target_system, self.target_component, name.encode("ascii"), float(value),
                                    self.mod.MAV_PARAM_TYPE_REAL32)
            if self.wait_for(lambda: name in self.params, timeout_s):
                return float(np.float32(self.params[name])) == want
        return False

    def resolve_battery_transport(self, has_script: bool | None = None) -> str:
        """``auto``: "named-value" when the vehicle has the script's parameter (:data:`SCRIPT_PARAM`: stock
        ArduPilot with ``hybrid_battery_setpoint.lua``, which drops a message id it was not built with), else
        "dialect" (HYBRID_BATTERY_SETPOINT, our vehicle); ``has_script`` None asks the vehicle. The others stay."""
        if self.battery_transport == "auto":
            if has_script is None:
                has_script = SCRIPT_PARAM in self.read_params((SCRIPT_PARAM,))
            self.battery_transport = "named-value" if has_script else "dialect"
        return self.battery_transport

    @property
    def carries_engine_speed(self) -> bool:
        """Whether an engine command reaches the engine with a speed: not as ArduPilot's generator aux function
        (run / idle / stop; its Loweheiser driver sends "governed" in flight: docs/loweheiser.md)."""
        return self.engine_transport != "aux"

    def set_generator_type(self, gen_type: float | None) -> str:
        """How this vehicle's GENERATOR_STATUS is read, from its ``GEN_TYPE`` (None: it has none):
        :func:`companion.telemetry.generator_fields_for`; returns the convention."""
        self.tel.generator_fields = generator_fields_for(gen_type)
        return self.tel.generator_fields

    def read_params(self, names, timeout_s: float | None = None, retries: int = 1) -> dict[str, float]:
        """PARAM_REQUEST_READ of each name, all waited for together; {name: value} of those the vehicle answered
        (ArduPilot does not answer a name it lacks: those cost the whole wait)."""
        timeout_s = self.command_timeout_s if timeout_s is None else timeout_s
        names = list(names)
        for n in names:
            self.params.pop(n, None)
        for _ in range(retries + 1):
            for n in names:
                if n not in self.params:
                    self.mav.param_request_read_send(self.target_system, self.target_component, n.encode("ascii"),
                                                     -1)
            if self.wait_for(lambda: all(n in self.params for n in names), timeout_s):
                break
        return {n: self.params[n] for n in names if n in self.params}

    def send_engine(self, engine: str, governor_rpm: float | None) -> None:
        """Engine state (``run``/``idle``/``stop``) and governed speed (None = the governor's own schedule), as
        MAV_CMD_LOWEHEISER_SET_STATE (throttle % carries the speed demand, 8000 rpm = 100 %), or with
        ``engine_transport == "aux"`` as ArduPilot's generator aux function (stop / idle / run; the governed speed
        is the generator driver's own business there)."""
        if governor_rpm is not None and not math.isfinite(governor_rpm):
            raise NonFiniteSetpoint(f"governor rpm {governor_rpm}")
        if self.engine_transport == "aux":
            self.command_nowait(CMD_DO_AUX_FUNCTION, (AUX_GENERATOR, AUX_GENERATOR_POSITIONS[engine]))
            return
        state = {"stop": 0, "run": 1, "idle": 2}[engine]
        if governor_rpm is None:
            self.command_nowait(CMD_LOWEHEISER_SET_STATE, (0, state, 1, 0))
        else:
            if not math.isfinite(governor_rpm):
                raise NonFiniteSetpoint(f"governor rpm {governor_rpm}")
            pct = min(max(100.0 * governor_rpm / LOWEHEISER_FULL_THROTTLE_RPM, 0.0), 100.0)
            self.command_nowait(CMD_LOWEHEISER_SET_STATE, (0, state, 0, pct))

    def release_payload(self) -> None:
        self.command_nowait(CMD_DO_GRIPPER, (1, 0))

    def send_position_target(self, pos_ned_m, vel_ned_m_s=None, accel_ned_m_s2=None, yaw_rad: float | None = None):
        """SET_POSITION_TARGET_LOCAL_NED with position (+ velocity, + acceleration feed-forward, + yaw), each clamped
        to :attr:`limits`; returns the (pos, vel, acc) sent. NonFiniteSetpoint if anything is not finite."""
        if not all_finite(pos_ned_m, vel_ned_m_s, accel_ned_m_s2, yaw_rad):
            raise NonFiniteSetpoint("non-finite position target")
        lim = self.limits
        pos = lim.clamp_position(pos_ned_m)
        vel = None if vel_ned_m_s is None else lim.clamp_velocity(vel_ned_m_s)
        acc = None if accel_ned_m_s2 is None else lim.clamp_accel(accel_ned_m_s2)
        mask = MASK_POS_VEL_ACC_YAW | (MASK_VEL if vel is None else 0) | (MASK_ACC if acc is None else 0) | \
            (MASK_YAW if yaw_rad is None else 0)
        v = vel if vel is not None else np.zeros(3)
        a = acc if acc is not None else np.zeros(3)
        self.mav.set_position_target_local_ned_send(0, self.target_system, self.target_component, FRAME_LOCAL_NED,
                                                    mask, pos[0], pos[1], pos[2], v[0], v[1], v[2], a[0], a[1],
                                                    a[2], 0.0 if yaw_rad is None else float(yaw_rad), 0.0)
        self.sent_setpoints += 1
        return pos, vel, acc

    def send_accel_target(self, accel_ned_m_s2, yaw_rad: float | None = None) -> np.ndarray:
        """SET_POSITION_TARGET_LOCAL_NED with acceleration only (+ yaw), clamped; returns the acceleration sent."""
        if not all_finite(accel_ned_m_s2, yaw_rad):
            raise NonFiniteSetpoint("non-finite acceleration target")
        a = self.limits.clamp_accel(accel_ned_m_s2)
        mask = MASK_ACC_YAW | (MASK_YAW if yaw_rad is None else 0)
        self.mav.set_position_target_local_ned_send(0, self.target_system, self.target_component, FRAME_LOCAL_NED,
                                                    mask, 0, 0, 0, 0, 0, 0, a[0], a[1], a[2],
                                                    0.0 if yaw_rad is None else float(yaw_rad), 0.0)
        self.sent_setpoints += 1
        return a

    def send_tick(self) -> None:
        """A target that ignores everything: in lockstep it only advances the vehicle's clock one period."""
        self.mav.set_position_target_local_ned_send(0, self.target_system, self.target_component, FRAME_LOCAL_NED,
                                                    MASK_TICK, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)

    def send_battery_setpoint(self, power_w: float | None, soc: float | None = None) -> float:
        """HYBRID_BATTERY_SETPOINT: battery terminal power, W (> 0 discharging), clamped to the pack's window at
        ``soc`` (default: the telemetry's estimate); None = the passive bus (NaN on the wire). Returns what was sent.
        NonFiniteSetpoint for a NaN or infinite ``power_w``: passive is asked for with None, never by accident."""
        if power_w is None:
            value = math.nan
        else:
            if not math.isfinite(power_w):
                raise NonFiniteSetpoint(f"battery setpoint {power_w}")
            value = self.limits.clamp_battery_w(float(power_w), self.tel.soc if soc is None else soc)
        if self.battery_transport != "named-value":     # "dialect", or "auto" not resolved yet
            self.mav.hybrid_battery_setpoint_send(self.target_system, self.target_component, value)
        else:
            self._send_named_value(BATTERY_SETPOINT_NAME, value)
        self.sent_battery += 1
        self.last_battery_w = None if power_w is None else value
        return value

    def send_generator_setpoint(self, power_w: float | None) -> float:
        """NAMED_VALUE_FLOAT ``HBS_GEN``: the generator power the DC-DC holds, W at the bus (clamped to 0 and up);
        None = none (NaN on the wire: the battery setpoint rules). Sent after the period's battery setpoint, which a
        vehicle without this input flies. Returns what was sent; NonFiniteSetpoint as for the battery's."""
        if power_w is None:
            value = math.nan
        else:
            if not math.isfinite(power_w):
                raise NonFiniteSetpoint(f"generator setpoint {power_w}")
            value = max(float(power_w), 0.0)
        self._send_named_value(GENERATOR_SETPOINT_NAME, value)
        self.sent_generator += 1
        return value

    def _send_named_value(self, name: str, value: float) -> None:
        """NAMED_VALUE_FLOAT ``name`` = ``value``, stamped with the vehicle's boot time as last reported."""
        boot_ms = int(max(0.0, self.tel.time_boot_s) * 1e3) & 0xFFFFFFFF
        self.mav.named_value_float_send(boot_ms, name.encode(), value)
