"""The companion's MAVLink 2 client: one vehicle (system 1, component 1) over UDP, pymavlink underneath.

:class:`Link` opens ``mavutil.mavlink_connection('udpin:HOST:PORT')`` as system 255, component 190
(MAV_COMP_ID_ONBOARD_COMPUTER) with the ``hybrid_uav`` dialect of :mod:`infra.mavlink.dialect` (ardupilotmega plus
HYBRID_BATTERY_SETPOINT), waits for the vehicle's heartbeat, requests its streams with SET_MESSAGE_INTERVAL, changes
mode, arms and takes off, and parses what arrives into a plain :class:`Telemetry` (SI units, NED, the wire scalings
undone here and nowhere else). Outgoing setpoints pass :class:`SetpointLimits` first: speed, acceleration (the tilt
limit), a position fence, and the battery power window of the pack at its present SOC (C-rates and the SOC window,
:func:`companion.dispatch.soc_limits_w`). A non-finite value anywhere in a setpoint raises
:class:`NonFiniteSetpoint` and nothing is sent: the control loop takes that as a failsafe.

Receiving bypasses ``mavfile.recv_msg`` (whose per-message bookkeeping costs more than the decoding): each datagram
is read from the connection's own socket and decoded with the connection's own ``MAVLink.parse_buffer``; the
sender's address is kept so replies go to the vehicle the link locked on (the first heartbeat of ``target_system``),
never to whoever else writes to the port. Stale or duplicated LOCAL_POSITION_NED / ATTITUDE (a lossy or reordering
link) are dropped by their ``time_boot_ms``.

Mission protocol: :meth:`Link.download_mission` (MISSION_REQUEST_LIST → MISSION_COUNT → MISSION_REQUEST_INT per
item → MISSION_ITEM_INT, each request retried, MISSION_ACK at the end) and :meth:`Link.upload_mission` (the other
direction) carry :class:`MissionWireItem` (the wire's integer scalings undone: degrees for the global frames, metres
for the local ones). HOME_POSITION is kept in :attr:`Link.home` (lat deg, lon deg, alt m MSL).

A vehicle restart is noticed, never followed: LOCAL_POSITION_NED / ATTITUDE whose ``time_boot_ms`` goes back by
more than :attr:`Link.restart_backstep_s`, or a HEARTBEAT with another system id from the vehicle's address, sets
:attr:`Link.restart_reason` (the control loop takes it as a lost link); a HEARTBEAT of the target system from a new
address while the locked vehicle is silent is only recorded (``counters['new_vehicle']``, :attr:`Link.new_vehicle`),
since the heartbeat and stale-position rules already stop the loop.

Signing (optional): :meth:`Link.open` with a 32-byte key signs everything sent and drops every packet that is not
validly signed with that key (``allow_unsigned_callback`` refuses all), counting them in ``counters['bad_data']``.

Nothing is opened by the constructor; nothing happens at import.
"""

from __future__ import annotations

import math
import os
import select
import time
from dataclasses import dataclass, field

import numpy as np

from infra.mavlink.dialect import BATTERY_SETPOINT_NAME

os.environ.setdefault("MAVLINK20", "1")   # GENERATOR_STATUS (id 373) exists only in MAVLink 2

__all__ = ["Link", "Telemetry", "SetpointLimits", "NonFiniteSetpoint", "LinkError", "MissionWireItem", "parse_connect",
           "load_signing_key", "COPTER_MODES", "SOURCE_SYSTEM", "SOURCE_COMPONENT"]

SOURCE_SYSTEM = 255
SOURCE_COMPONENT = 190                    # MAV_COMP_ID_ONBOARD_COMPUTER
#: ArduCopter custom_mode numbers
COPTER_MODES = {"STABILIZE": 0, "AUTO": 3, "GUIDED": 4, "LOITER": 5, "RTL": 6, "LAND": 9, "BRAKE": 17}
_MODE_NAMES = {v: k for k, v in COPTER_MODES.items()}

# MAV_CMD
CMD_DO_SET_MODE = 176
CMD_COMPONENT_ARM_DISARM = 400
CMD_NAV_TAKEOFF = 22
CMD_SET_MESSAGE_INTERVAL = 511
#: The battery setpoint's two encodings (see :class:`Link`); the named value (infra.mavlink.dialect.BATTERY_SETPOINT_NAME)
#: is what the ArduPilot script reads.
BATTERY_TRANSPORTS = ("dialect", "named-value")
CMD_REQUEST_MESSAGE = 512
CMD_DO_GRIPPER = 211
CMD_DO_ENGINE_CONTROL = 223
CMD_LOWEHEISER_SET_STATE = 10151
MAV_RESULT_ACCEPTED = 0
FRAME_LOCAL_NED = 1
# POSITION_TARGET_TYPEMASK: a set bit ignores the field
_IGN_POS, _IGN_VEL, _IGN_ACC, _IGN_YAW, _IGN_YAW_RATE = 0x7, 0x38, 0x1C0, 0x400, 0x800
MASK_POS_VEL_YAW = _IGN_ACC | _IGN_YAW_RATE               # 0x9C0: position + velocity feed-forward + yaw
MASK_POS_VEL_ACC_YAW = _IGN_YAW_RATE                      # 0x800
MASK_ACC_YAW = _IGN_POS | _IGN_VEL | _IGN_YAW_RATE        # 0x83F
MASK_TICK = _IGN_POS | _IGN_VEL | _IGN_ACC | _IGN_YAW | _IGN_YAW_RATE  # 0xDFF: a pure lockstep clock tick
UINT16_MAX = 65535
# mission protocol
MAV_MISSION_ACCEPTED = 0
MAV_MISSION_TYPE_MISSION = 0
FRAME_GLOBAL, FRAME_GLOBAL_RELATIVE_ALT, FRAME_GLOBAL_INT, FRAME_GLOBAL_RELATIVE_ALT_INT = 0, 3, 5, 6
FRAME_LOCAL_OFFSET_NED = 7
GLOBAL_FRAMES = (FRAME_GLOBAL, FRAME_GLOBAL_RELATIVE_ALT, FRAME_GLOBAL_INT, FRAME_GLOBAL_RELATIVE_ALT_INT,
                 10, 11)                                    # + GLOBAL_TERRAIN_ALT(_INT)
LOCAL_FRAMES = (FRAME_LOCAL_NED, FRAME_LOCAL_OFFSET_NED)
GRAVITY_M_S2 = 9.80665
SIGNING_KEY_LEN = 32


class LinkError(RuntimeError):
    """The link could not be set up (no heartbeat, a command refused, ...); the message says what."""


class NonFiniteSetpoint(ValueError):
    """A setpoint with a NaN or infinity in it: never sent; the loop goes to its failsafe."""


def parse_connect(spec: str) -> tuple[str, str, int]:
    """``udpin:HOST:PORT`` / ``udpout:HOST:PORT`` (``udp:`` = ``udpin:``) → (kind, host, port); ValueError else."""
    kind, sep, rest = str(spec).partition(":")
    if not sep or kind not in ("udpin", "udpout", "udp"):
        raise ValueError(f"bad --connect {spec!r}: expected udpin:HOST:PORT")
    host, sep, port = rest.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"bad --connect {spec!r}: expected udpin:HOST:PORT")
    return ("udpin" if kind == "udp" else kind), host, int(port)


def load_signing_key(path) -> bytes:
    """A MAVLink 2 secret key file: 32 raw bytes or 64 hex digits; ValueError with a one-line message naming the file
    otherwise. The same rules as the vehicle's ``sitl run --signing-key`` (one reader: sitl.mavlink_vehicle)."""
    from sitl.mavlink_vehicle import load_signing_key as _load
    return _load(path)


@dataclass
class SetpointLimits:
    """What the companion may ask of the vehicle. Every outgoing setpoint is clamped to these.

    speed_xy_m_s, speed_up_m_s, speed_dn_m_s : velocity limits, m/s (horizontal norm; climb; descent).
    accel_xy_m_s2 : horizontal acceleration limit, m/s^2 (default: g·tan(max tilt)).
    accel_z_m_s2 : vertical acceleration limit, m/s^2 (either sign).
    fence_radius_m, fence_alt_m : position targets are kept within this horizontal radius of the origin and
        between the ground (down = 0) and this height, m.
    params : plant parameters whose battery (C-rates, SOC window) bounds the battery setpoint; None: no bound.
    """

    speed_xy_m_s: float = 15.0
    speed_up_m_s: float = 2.5
    speed_dn_m_s: float = 1.5
    accel_xy_m_s2: float = GRAVITY_M_S2 * math.tan(math.radians(35.0))
    accel_z_m_s2: float = 5.0
    fence_radius_m: float = 5000.0
    fence_alt_m: float = 150.0
    params: object | None = None

    @classmethod
    def for_vehicle(cls, params, speed_xy_m_s: float, speed_up_m_s: float = 2.5, speed_dn_m_s: float = 1.5):
        """Limits from the plant parameters (tilt → horizontal acceleration) and the mission's speed limit."""
        tilt = float(params.airframe.max_tilt_rad)
        return cls(speed_xy_m_s=float(speed_xy_m_s), speed_up_m_s=speed_up_m_s, speed_dn_m_s=speed_dn_m_s,
                   accel_xy_m_s2=GRAVITY_M_S2 * math.tan(tilt), params=params)

    def clamp_position(self, pos) -> np.ndarray:
        p = np.array(pos, float)
        r = math.hypot(p[0], p[1])
        if r > self.fence_radius_m:
            p[:2] *= self.fence_radius_m / r
        p[2] = min(max(p[2], -self.fence_alt_m), 0.0)
        return p

    def clamp_velocity(self, vel) -> np.ndarray:
        v = np.array(vel, float)
        n = math.hypot(v[0], v[1])
        if n > self.speed_xy_m_s:
            v[:2] *= self.speed_xy_m_s / n
        v[2] = min(max(v[2], -self.speed_up_m_s), self.speed_dn_m_s)
        return v

    def clamp_accel(self, acc) -> np.ndarray:
        a = np.array(acc, float)
        n = math.hypot(a[0], a[1])
        if n > self.accel_xy_m_s2:
            a[:2] *= self.accel_xy_m_s2 / n
        a[2] = min(max(a[2], -self.accel_z_m_s2), self.accel_z_m_s2)
        return a

    def battery_window_w(self, soc: float) -> tuple[float, float]:
        """(lowest, highest) battery terminal power, W, at ``soc`` (charge < 0)."""
        if self.params is None or not math.isfinite(soc):
            return -math.inf, math.inf
        from companion.dispatch import soc_limits_w
        chg, dis = soc_limits_w(min(max(soc, 0.0), 1.0), self.params)
        return -chg, dis

    def clamp_battery_w(self, power_w: float, soc: float) -> float:
        lo, hi = self.battery_window_w(soc)
        return float(min(max(power_w, lo), hi))

    def check_position_target(self, pos, vel, acc) -> bool:
        """Whether a (pos, vel, acc) target is within these limits (each may be None)."""
        tol = 1e-6
        ok = True
        if pos is not None:
            p = np.asarray(pos, float)
            ok &= math.hypot(p[0], p[1]) <= self.fence_radius_m + tol and -self.fence_alt_m - tol <= p[2] <= tol
        if vel is not None:
            v = np.asarray(vel, float)
            ok &= math.hypot(v[0], v[1]) <= self.speed_xy_m_s + tol and \
                -self.speed_up_m_s - tol <= v[2] <= self.speed_dn_m_s + tol
        if acc is not None:
            a = np.asarray(acc, float)
            ok &= math.hypot(a[0], a[1]) <= self.accel_xy_m_s2 + tol and abs(a[2]) <= self.accel_z_m_s2 + tol
        return bool(ok)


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
        scale = 1e4 if self.frame in LOCAL_FRAMES else 1e7
        return (int(min(max(round(self.x * scale), -2 ** 31), 2 ** 31 - 1)),
                int(min(max(round(self.y * scale), -2 ** 31), 2 ** 31 - 1)))


def _finite(*arrays) -> bool:
    for a in arrays:
        if a is not None and not np.all(np.isfinite(np.asarray(a, float))):
            return False
    return True


@dataclass
class Telemetry:
    """The latest of everything the vehicle reported, SI units, NED. NaN = not received yet.

    ``last_seen`` maps a message name to the wall time (``time.monotonic()``) it last arrived; ``counts`` to how many
    were taken (stale and duplicate LOCAL_POSITION_NED / ATTITUDE are not).
    """

    time_boot_s: float = math.nan                 # LOCAL_POSITION_NED time_boot_ms
    pos_ned_m: np.ndarray = field(default_factory=lambda: np.full(3, math.nan))
    vel_ned_m_s: np.ndarray = field(default_factory=lambda: np.full(3, math.nan))
    attitude_time_s: float = math.nan
    roll_rad: float = math.nan
    pitch_rad: float = math.nan
    yaw_rad: float = math.nan
    mode: str = ""
    armed: bool = False
    batt_voltage_v: float = math.nan              # BATTERY_STATUS id 0 (cells summed), mV on the wire
    batt_current_a: float = math.nan              # GENERATOR_STATUS battery_current (float) when present, else cA
    batt_consumed_ah: float = math.nan            # BATTERY_STATUS id 0 current_consumed, mAh on the wire
    batt_remaining: float = math.nan              # BATTERY_STATUS id 0 battery_remaining, 0..1 (1 % steps)
    soc: float = math.nan                         # the loop's estimate (coulomb counting), 0..1
    bus_voltage_v: float = math.nan               # GENERATOR_STATUS
    gen_power_w: float = math.nan
    load_current_a: float = math.nan
    gen_speed_rpm: float = math.nan
    gen_status_flags: int = 0
    batt_current_setpoint_a: float = math.nan
    engine_rpm: float = math.nan                  # EFI_STATUS
    fuel_used_l: float = math.nan                 # EFI_STATUS fuel_consumed, cm^3 on the wire
    fuel_flow_l_h: float = math.nan
    fuel_frac: float = math.nan                   # BATTERY_STATUS id 1 (ArduPilot's generator-fuel monitor)
    wind_ned_m_s: np.ndarray = field(default_factory=lambda: np.zeros(3))   # WIND if the vehicle sends it
    last_seen: dict = field(default_factory=dict)
    counts: dict = field(default_factory=dict)

    @property
    def load_power_w(self) -> float:
        return self.load_current_a * self.bus_voltage_v

    @property
    def batt_power_w(self) -> float:
        return self.batt_voltage_v * self.batt_current_a

    @property
    def engine_on(self) -> bool:
        return not (self.gen_status_flags & 1)   # MAV_GENERATOR_STATUS_FLAG_OFF

    def age_s(self, name: str, now: float | None = None) -> float:
        t = self.last_seen.get(name)
        return math.inf if t is None else (time.monotonic() if now is None else now) - t


class Link:
    """A MAVLink 2 link to one vehicle.

    Parameters
    ----------
    connect : ``udpin:HOST:PORT`` (listen; the vehicle's ``--out`` points here) or ``udpout:HOST:PORT``.
    limits : :class:`SetpointLimits` applied to every outgoing setpoint.
    signing_key : 32-byte MAVLink 2 secret key, or None for an unsigned link.
    target_system, target_component : the vehicle's ids.
    battery_transport : how the battery setpoint travels: "dialect" (HYBRID_BATTERY_SETPOINT) or "named-value"
        (NAMED_VALUE_FLOAT "HBS_SETP", which stock ArduPilot firmware hands to a Lua script:
        ``ardupilot/scripts/hybrid_battery_setpoint.lua``).
    """

    def __init__(self, connect: str, limits: SetpointLimits | None = None, signing_key: bytes | None = None,
                 target_system: int = 1, target_component: int = 1, source_system: int = SOURCE_SYSTEM,
                 source_component: int = SOURCE_COMPONENT, battery_transport: str = "dialect"):
        if battery_transport not in BATTERY_TRANSPORTS:
            raise ValueError(f"battery transport must be one of {', '.join(BATTERY_TRANSPORTS)}, got "
                             f"{battery_transport!r}")
        self.battery_transport = battery_transport
        self.kind, self.host, self.port = parse_connect(connect)
        self.connect = connect
        self.limits = limits or SetpointLimits()
        if signing_key is not None and len(signing_key) != SIGNING_KEY_LEN:
            raise ValueError(f"signing key must be {SIGNING_KEY_LEN} bytes")
        self.signing_key = signing_key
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
        self.last_battery_w: float | None = None
        self.on_message = None           # optional callable(msg) after each message is taken
        self.command_timeout_s = 0.5     # per attempt: a lost command or ack costs this much
        self.command_retries = 5
        self.home: tuple[float, float, float] | None = None    # HOME_POSITION: lat deg, lon deg, alt m MSL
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
            self.conn.setup_signing(self.signing_key, sign_outgoing=True,
                                    allow_unsigned_callback=lambda *a: False)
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
        if t == "HEARTBEAT":
            if msg.get_srcComponent() != self.target_component:
                return
            tel.mode = _MODE_NAMES.get(msg.custom_mode, str(msg.custom_mode))
            tel.armed = bool(msg.base_mode & 128)        # MAV_MODE_FLAG_SAFETY_ARMED
        elif t == "LOCAL_POSITION_NED":
            ts = msg.time_boot_ms * 1e-3
            if math.isfinite(tel.time_boot_s) and ts <= tel.time_boot_s:
                self.count("stale_position" if ts < tel.time_boot_s else "duplicate_position")
                self._went_back("LOCAL_POSITION_NED", ts, tel.time_boot_s)
                return
            tel.time_boot_s = ts
            tel.pos_ned_m = np.array([msg.x, msg.y, msg.z], float)
            tel.vel_ned_m_s = np.array([msg.vx, msg.vy, msg.vz], float)
        elif t == "ATTITUDE":
            ts = msg.time_boot_ms * 1e-3
            if math.isfinite(tel.attitude_time_s) and ts <= tel.attitude_time_s:
                self.count("stale_attitude")
                self._went_back("ATTITUDE", ts, tel.attitude_time_s)
                return
            tel.attitude_time_s = ts
            tel.roll_rad, tel.pitch_rad, tel.yaw_rad = float(msg.roll), float(msg.pitch), float(msg.yaw)
        elif t == "BATTERY_STATUS":
            if msg.id == 0:
                cells = [v for v in msg.voltages if v != UINT16_MAX]
                tel.batt_voltage_v = sum(cells) * 1e-3 if cells else math.nan
                if not math.isfinite(tel.gen_power_w) and msg.current_battery != -1:
                    tel.batt_current_a = msg.current_battery * 1e-2
                tel.batt_consumed_ah = msg.current_consumed * 1e-3 if msg.current_consumed >= 0 else math.nan
                tel.batt_remaining = msg.battery_remaining * 1e-2 if msg.battery_remaining >= 0 else math.nan
            elif msg.id == 1:
                tel.fuel_frac = msg.battery_remaining * 1e-2 if msg.battery_remaining >= 0 else math.nan
            t = f"BATTERY_STATUS{msg.id}"
        elif t == "GENERATOR_STATUS":
            tel.gen_status_flags = int(msg.status)
            tel.gen_speed_rpm = float(msg.generator_speed) if msg.generator_speed != UINT16_MAX else math.nan
            tel.batt_current_a = float(msg.battery_current)
            tel.load_current_a = float(msg.load_current)
            tel.gen_power_w = float(msg.power_generated)
            tel.bus_voltage_v = float(msg.bus_voltage)
            tel.batt_current_setpoint_a = float(msg.bat_current_setpoint)
        elif t == "EFI_STATUS":
            tel.engine_rpm = float(msg.rpm)
            tel.fuel_used_l = float(msg.fuel_consumed) * 1e-3
            tel.fuel_flow_l_h = float(msg.fuel_flow) * 60e-3
        elif t == "WIND":
            # direction the wind comes FROM, deg; speed m/s; speed_z m/s (up positive in ArduPilot)
            d = math.radians(msg.direction)
            tel.wind_ned_m_s = np.array([-msg.speed * math.cos(d), -msg.speed * math.sin(d), -msg.speed_z])
        elif t == "COMMAND_ACK":
            self.acks[int(msg.command)] = (int(msg.result), now)
        elif t in ("MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ITEM", "MISSION_ACK", "MISSION_REQUEST_INT",
                   "MISSION_REQUEST"):
            if msg.target_system not in (0, self.source_system) or \
                    getattr(msg, "mission_type", 0) != MAV_MISSION_TYPE_MISSION:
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
        elif t == "PARAM_VALUE":
            name = msg.param_id.decode("ascii", "replace") if isinstance(msg.param_id, bytes) else msg.param_id
            self.params[name.split("\x00", 1)[0]] = float(msg.param_value)
        elif t == "STATUSTEXT":
            text = msg.text.decode("ascii", "replace") if isinstance(msg.text, bytes) else str(msg.text)
            self.statustext.append((int(msg.severity), text.split("\x00", 1)[0]))
            del self.statustext[:-50]
        tel.last_seen[t] = now
        tel.counts[t] = tel.counts.get(t, 0) + 1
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
                if code != MAV_MISSION_ACCEPTED:
                    return code
            return None

        count = None
        for _ in range(retries + 1):
            sent = time.monotonic()
            self.mav.mission_request_list_send(ts, tc, MAV_MISSION_TYPE_MISSION)
            if self.wait_for(lambda: self._mission_count_at >= sent or refused() is not None, timeout_s):
                if refused() is not None:
                    raise LinkError(f"the vehicle refused the mission download (MAV_MISSION_RESULT {refused()})")
                count = self._mission_count
                break
        if count is None:
            raise LinkError(f"no MISSION_COUNT from the vehicle within {retries + 1} requests")
        if count == 0:
            self.mav.mission_ack_send(ts, tc, MAV_MISSION_ACCEPTED, MAV_MISSION_TYPE_MISSION)
            return []
        items = []
        for seq in range(count):
            for _ in range(retries + 1):
                self.mav.mission_request_int_send(ts, tc, seq, MAV_MISSION_TYPE_MISSION)
                if self.wait_for(lambda: seq in self._mission_items or refused() is not None, timeout_s):
                    break
            code = refused()
            if code is not None:
                raise LinkError(f"the vehicle refused mission item {seq} (MAV_MISSION_RESULT {code})")
            if seq not in self._mission_items:
                raise LinkError(f"no MISSION_ITEM_INT {seq} of {count} from the vehicle within {retries + 1} "
                                f"requests")
            items.append(self._mission_items[seq])
        self.mav.mission_ack_send(ts, tc, MAV_MISSION_ACCEPTED, MAV_MISSION_TYPE_MISSION)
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
        self.mav.mission_count_send(ts, tc, len(items), MAV_MISSION_TYPE_MISSION)
        while True:
            got = self.wait_for(lambda: bool(self._mission_requests) or len(self._mission_acks) > acks0, timeout_s)
            if len(self._mission_acks) > acks0:
                code = self._mission_acks[acks0][0]
                if code != MAV_MISSION_ACCEPTED:
                    raise LinkError(f"the vehicle refused the mission (MAV_MISSION_RESULT {code})")
                if served < len(items) and items:
                    raise LinkError(f"the vehicle ended the upload after {served} of {len(items)} items")
                return
            if not got:
                misses += 1
                if misses > retries:
                    raise LinkError("the vehicle stopped asking for mission items")
                if served == 0:
                    self.mav.mission_count_send(ts, tc, len(items), MAV_MISSION_TYPE_MISSION)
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
                                               MAV_MISSION_TYPE_MISSION)
                served = max(served, seq + 1)

    # -------------------------------------------------------------------------------------------------- sending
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
            out[name] = self.command(CMD_SET_MESSAGE_INTERVAL, (msg_id, us), timeout_s) == MAV_RESULT_ACCEPTED
        return out

    def request_message(self, name: str, timeout_s: float | None = None) -> bool:
        msg_id = getattr(self.mod, f"MAVLINK_MSG_ID_{name}")
        return self.command(CMD_REQUEST_MESSAGE, (msg_id,), timeout_s) == MAV_RESULT_ACCEPTED

    def set_mode(self, name: str, timeout_s: float | None = None) -> bool:
        r = self.command(CMD_DO_SET_MODE, (1, COPTER_MODES[name]), timeout_s)
        return r == MAV_RESULT_ACCEPTED

    def arm(self, arm: bool = True, timeout_s: float | None = None) -> bool:
        return self.command(CMD_COMPONENT_ARM_DISARM, (1.0 if arm else 0.0,), timeout_s) == MAV_RESULT_ACCEPTED

    def takeoff(self, alt_m: float, timeout_s: float | None = None) -> bool:
        return self.command(CMD_NAV_TAKEOFF, (0, 0, 0, 0, 0, 0, float(alt_m)), timeout_s) == MAV_RESULT_ACCEPTED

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

    def send_engine(self, engine: str, governor_rpm: float | None) -> None:
        """Engine state (``run``/``idle``/``stop``) and governed speed (None = the governor's own schedule), as
        MAV_CMD_LOWEHEISER_SET_STATE (throttle % carries the speed demand, 6000 rpm = 100 %)."""
        state = {"stop": 0, "run": 1, "idle": 2}[engine]
        if governor_rpm is None:
            self.command_nowait(CMD_LOWEHEISER_SET_STATE, (0, state, 1, 0))
        else:
            if not math.isfinite(governor_rpm):
                raise NonFiniteSetpoint(f"governor rpm {governor_rpm}")
            pct = min(max(100.0 * governor_rpm / 6000.0, 0.0), 100.0)
            self.command_nowait(CMD_LOWEHEISER_SET_STATE, (0, state, 0, pct))

    def release_payload(self) -> None:
        self.command_nowait(CMD_DO_GRIPPER, (1, 0))

    def send_position_target(self, pos_ned_m, vel_ned_m_s=None, accel_ned_m_s2=None, yaw_rad: float | None = None):
        """SET_POSITION_TARGET_LOCAL_NED with position (+ velocity, + acceleration feed-forward, + yaw), each clamped
        to :attr:`limits`; returns the (pos, vel, acc) sent. NonFiniteSetpoint if anything is not finite."""
        if not _finite(pos_ned_m, vel_ned_m_s, accel_ned_m_s2, yaw_rad):
            raise NonFiniteSetpoint("non-finite position target")
        lim = self.limits
        pos = lim.clamp_position(pos_ned_m)
        vel = None if vel_ned_m_s is None else lim.clamp_velocity(vel_ned_m_s)
        acc = None if accel_ned_m_s2 is None else lim.clamp_accel(accel_ned_m_s2)
        mask = _IGN_YAW_RATE | (_IGN_VEL if vel is None else 0) | (_IGN_ACC if acc is None else 0) | \
            (_IGN_YAW if yaw_rad is None else 0)
        v = vel if vel is not None else np.zeros(3)
        a = acc if acc is not None else np.zeros(3)
        self.mav.set_position_target_local_ned_send(0, self.target_system, self.target_component, FRAME_LOCAL_NED,
                                                    mask, pos[0], pos[1], pos[2], v[0], v[1], v[2], a[0], a[1],
                                                    a[2], 0.0 if yaw_rad is None else float(yaw_rad), 0.0)
        self.sent_setpoints += 1
        return pos, vel, acc

    def send_accel_target(self, accel_ned_m_s2, yaw_rad: float | None = None) -> np.ndarray:
        """SET_POSITION_TARGET_LOCAL_NED with acceleration only (+ yaw), clamped; returns the acceleration sent."""
        if not _finite(accel_ned_m_s2, yaw_rad):
            raise NonFiniteSetpoint("non-finite acceleration target")
        a = self.limits.clamp_accel(accel_ned_m_s2)
        mask = _IGN_POS | _IGN_VEL | _IGN_YAW_RATE | (_IGN_YAW if yaw_rad is None else 0)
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
        if self.battery_transport == "dialect":
            self.mav.hybrid_battery_setpoint_send(self.target_system, self.target_component, value)
        else:
            boot_ms = int(max(0.0, self.tel.time_boot_s) * 1e3) & 0xFFFFFFFF
            self.mav.named_value_float_send(boot_ms, BATTERY_SETPOINT_NAME.encode(), value)
        self.sent_battery += 1
        self.last_battery_w = None if power_w is None else value
        return value
