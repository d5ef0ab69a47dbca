"""The MAVLink face of the simulated vehicle: system 1, component 1, speaking like ArduCopter 4.6 SITL.

Links are UDP "outs" as ArduPilot SITL and MAVProxy make them (``--out udp:HOST:PORT``): the vehicle sends to a
listening GCS or companion from its own socket and takes the replies arriving on that socket. Each out has its own
parser. Messages are encoded and decoded with the ``hybrid_uav`` dialect (ardupilotmega plus
``HYBRID_BATTERY_SETPOINT``, see :mod:`infra.mavlink.dialect`), MAVLink 2.

Streams (rates in simulated time, as the ArduPilot scheduler runs in simulated time): HEARTBEAT 1 Hz; ATTITUDE
10 Hz; SYS_STATUS, LOCAL_POSITION_NED, GLOBAL_POSITION_INT, BATTERY_STATUS (id 0 flight battery, id 1 fuel),
GENERATOR_STATUS and EFI_STATUS 5 Hz; GPS_RAW_INT, EXTENDED_SYS_STATE, HOME_POSITION, MISSION_CURRENT and
SYSTEM_TIME 1 Hz. SET_MESSAGE_INTERVAL, REQUEST_DATA_STREAM and REQUEST_MESSAGE change or trigger them.

Clocking (:class:`Clock`): real time × ``speed``, as fast as possible (``speed=None``), or lockstep: the vehicle
stands still until a SET_POSITION_TARGET_LOCAL_NED addressed to it arrives, applies it and advances exactly one
control period, then sends what is due (in lockstep LOCAL_POSITION_NED, ATTITUDE, BATTERY_STATUS and
GENERATOR_STATUS are due every period, so the companion sees every step). A target whose type mask ignores
everything is a pure clock tick. While the clock stands still HEARTBEAT is still sent once per wall-clock second.
A companion that has started the clock and then sends nothing for ``link_timeout_s`` (10 s wall) is taken as lost:
:meth:`MavlinkVehicle.run` returns with ``link_lost`` set.

Hostile input never raises out of the endpoint: undecodable bytes (bad CRC, unknown message ids) are counted in
``counters['bad_data']``; messages for another system are ignored (``counters['other_system']``); unknown commands get
COMMAND_ACK UNSUPPORTED, invalid arguments DENIED, refusals in the current state FAILED; non-finite or absurd
setpoints are dropped and counted; battery setpoints beyond HYB_BATT_PMAX are clamped.

Signing (MAVLink 2, as ArduPilot with a key set): given a 32-byte ``signing_key`` the vehicle signs everything it
sends (link id 0, timestamp in 10 µs units since 2015-01-01, kept at least at wall-clock time and never behind the
newest timestamp accepted) and drops every incoming packet that is not validly signed with that key, except
RADIO_STATUS, which ArduPilot also takes unsigned (from radios that cannot sign). The dropped ones are counted:
``counters['unsigned']`` (no signature, MAVLink 1 included), ``counters['bad_signature']`` (wrong key or mangled) and
``counters['bad_timestamp']`` (a correct signature whose timestamp is not newer than the last one accepted from that
(link id, system, component) stream, i.e. a replay, or a new stream more than 60 s behind the vehicle's clock). As in
ArduPilot's C library (and unlike pymavlink's own check) the signature is checked before the timestamp, so a
packet with a wrong signature cannot move a stream's timestamp forward and lock out the real sender.
SETUP_SIGNING is not acted on (the key comes only from the command line or the constructor).
"""

from __future__ import annotations

import hashlib
import hmac
import math
import os
import select
import socket
import time
from dataclasses import dataclass

import numpy as np

from infra.mavlink import dialect
from sitl.autopilot import (CMD_DO_CHANGE_SPEED, CMD_NAV_LAND, CMD_NAV_LOITER_TIME, CMD_NAV_LOITER_UNLIM,
                            CMD_NAV_RETURN_TO_LAUNCH, CMD_NAV_TAKEOFF, CMD_NAV_WAYPOINT, GuidedTarget, MissionItem)
from sitl.flightlog import EARTH_RADIUS_M, HOME_ALT_M, HOME_LAT_DEG, HOME_LON_DEG
from sitl.vehicle import MODE_NAMES, PARAMS, Result, Vehicle

os.environ.setdefault("MAVLINK20", "1")

# MAV_RESULT
RESULT_ACCEPTED, RESULT_TEMP_REJECTED, RESULT_DENIED, RESULT_UNSUPPORTED, RESULT_FAILED = 0, 1, 2, 3, 4
_RESULT = {"accepted": RESULT_ACCEPTED, "denied": RESULT_DENIED, "failed": RESULT_FAILED}

# Default stream intervals, s of simulated time.
DEFAULT_INTERVALS_S = {
    "HEARTBEAT": 1.0, "ATTITUDE": 0.1, "SYS_STATUS": 0.2, "LOCAL_POSITION_NED": 0.2, "GLOBAL_POSITION_INT": 0.2,
    "BATTERY_STATUS": 0.2, "GENERATOR_STATUS": 0.2, "EFI_STATUS": 0.2, "GPS_RAW_INT": 1.0,
    "EXTENDED_SYS_STATE": 1.0, "HOME_POSITION": 1.0, "MISSION_CURRENT": 1.0, "SYSTEM_TIME": 1.0, "WIND": 0.5,
}
LOCKSTEP_EVERY_PERIOD = ("LOCAL_POSITION_NED", "ATTITUDE", "BATTERY_STATUS", "GENERATOR_STATUS")
# REQUEST_DATA_STREAM groups (MAV_DATA_STREAM ids) as ArduPilot fills them.
DATA_STREAMS = {
    1: ("GPS_RAW_INT",),
    2: ("SYS_STATUS", "MISSION_CURRENT", "GPS_RAW_INT", "EXTENDED_SYS_STATE"),
    6: ("GLOBAL_POSITION_INT", "LOCAL_POSITION_NED"),
    10: ("ATTITUDE",),
    12: ("BATTERY_STATUS", "GENERATOR_STATUS", "EFI_STATUS", "HOME_POSITION", "SYSTEM_TIME", "WIND"),
}
DATA_STREAMS[0] = tuple(sorted({n for g in DATA_STREAMS.values() for n in g}))

# MAV_CMD numbers handled here (common.xml, ardupilotmega.xml / loweheiser.xml).
CMD_DO_SET_MODE = 176
CMD_COMPONENT_ARM_DISARM = 400
CMD_REQUEST_MESSAGE = 512
CMD_SET_MESSAGE_INTERVAL = 511
CMD_REQUEST_AUTOPILOT_CAPABILITIES = 520
CMD_DO_ENGINE_CONTROL = 223
CMD_LOWEHEISER_SET_STATE = 10151
CMD_DO_SET_MISSION_CURRENT = 224
CMD_MISSION_START = 300
CMD_DO_GRIPPER = 211
ARM_FORCE_MAGIC = 21196

# MAV_FRAME
FRAME_GLOBAL, FRAME_LOCAL_NED, FRAME_MISSION, FRAME_GLOBAL_RELATIVE_ALT = 0, 1, 2, 3
FRAME_GLOBAL_INT, FRAME_GLOBAL_RELATIVE_ALT_INT, FRAME_LOCAL_OFFSET_NED = 5, 6, 7
FRAME_BODY_NED, FRAME_BODY_OFFSET_NED, FRAME_GLOBAL_TERRAIN_ALT, FRAME_GLOBAL_TERRAIN_ALT_INT = 8, 9, 10, 11

# POSITION_TARGET_TYPEMASK groups (a set bit = ignore that field).
MASK_POS, MASK_VEL, MASK_ACC, MASK_FORCE, MASK_YAW, MASK_YAW_RATE = 0x7, 0x38, 0x1C0, 0x200, 0x400, 0x800
MAX_ABS_POS_M, MAX_ABS_VEL_M_S, MAX_ABS_ACC_M_S2 = 1.0e5, 100.0, 50.0

INT16_MAX, UINT16_MAX = 32767, 65535

# MAVLink 2 signing
SIGNING_KEY_LEN = 32
SIGNING_EPOCH_UNIX_S = 1420070400          # 2015-01-01T00:00:00Z; signing timestamps count 10 us from here
MSG_ID_RADIO_STATUS = 109
UNSIGNED_ACCEPTED_IDS = frozenset({MSG_ID_RADIO_STATUS})   # ArduPilot's GCS_MAVLINK::accept_unsigned_callback
MAX_SIGNING_STREAMS = 16                   # MAVLINK_MAX_SIGNING_STREAMS in the C library
NEW_STREAM_MAX_LAG = 6000 * 1000           # a new stream may be at most 60 s (in 10 us) behind our timestamp
MAX_MISSION_ITEMS = 700


# ---------------------------------------------------------------------------------------------------- codecs
def ned_to_global(north_m: float, east_m: float, down_m: float, home=(HOME_LAT_DEG, HOME_LON_DEG, HOME_ALT_M)):
    """Flat-earth position about ``home`` (lat deg, lon deg, alt m MSL) → (lat deg, lon deg, alt m MSL)."""
    lat0, lon0, alt0 = home
    lat = lat0 + math.degrees(north_m / EARTH_RADIUS_M)
    lon = lon0 + math.degrees(east_m / (EARTH_RADIUS_M * math.cos(math.radians(lat0))))
    return lat, lon, alt0 - down_m


def global_to_ned(lat_deg: float, lon_deg: float, home=(HOME_LAT_DEG, HOME_LON_DEG, HOME_ALT_M)):
    """Inverse of :func:`ned_to_global` for the horizontal part → (north m, east m)."""
    lat0, lon0, _ = home
    north = math.radians(lat_deg - lat0) * EARTH_RADIUS_M
    east = math.radians(lon_deg - lon0) * EARTH_RADIUS_M * math.cos(math.radians(lat0))
    return north, east


def _i(x: float, lo: int, hi: int) -> int:
    """Round to an integer wire field, clipping to its range; NaN becomes ``lo`` (never raises)."""
    if not math.isfinite(x):
        return lo if math.isnan(x) else (hi if x > 0 else lo)
    return int(min(max(round(x), lo), hi))


def _text(b) -> str:
    if isinstance(b, bytes):
        b = b.decode("ascii", "replace")
    return str(b).split("\x00", 1)[0]


def parse_out(spec: str) -> tuple[str, int]:
    """``udp:HOST:PORT`` (or ``udpout:``, or ``HOST:PORT``) → (host, port); ValueError on anything else."""
    s = spec
    for prefix in ("udpout:", "udp:"):
        if s.startswith(prefix):
            s = s[len(prefix):]
            break
    else:
        if s.count(":") != 1:
            raise ValueError(f"bad --out {spec!r}: expected udp:HOST:PORT")
    host, _, port = s.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"bad --out {spec!r}: expected udp:HOST:PORT")
    return host, int(port)


def check_signing_key(key) -> bytes:
    """``key`` as the 32 bytes of a MAVLink 2 secret key; ValueError if it is not 32 bytes or is all zero."""
    if not isinstance(key, (bytes, bytearray, memoryview)):
        raise ValueError(f"signing key must be bytes, got {type(key).__name__}")
    key = bytes(key)
    if len(key) != SIGNING_KEY_LEN:
        raise ValueError(f"signing key must be {SIGNING_KEY_LEN} bytes, got {len(key)}")
    if not any(key):
        raise ValueError("signing key is all zero (ArduPilot takes that as signing disabled)")
    return key


def load_signing_key(path) -> bytes:
    """Read a secret key file: exactly 32 raw bytes, or 64 hex digits (either case; surrounding whitespace and
    newlines allowed, nothing else). ValueError with a one-line message naming the file otherwise."""
    try:
        with open(path, "rb") as f:
            data = f.read(4097)
    except OSError as exc:
        raise ValueError(f"{path}: cannot read ({exc.strerror or exc})") from None
    if len(data) == SIGNING_KEY_LEN:
        key = data
    else:
        text = data.strip()
        if len(text) != 2 * SIGNING_KEY_LEN or not all(c in b"0123456789abcdefABCDEF" for c in text):
            raise ValueError(f"{path}: expected {SIGNING_KEY_LEN} raw bytes or {2 * SIGNING_KEY_LEN} hex digits, "
                             f"got {len(data) if len(data) <= 4096 else 'more than 4096'} bytes"
                             + ("" if len(text) != 2 * SIGNING_KEY_LEN else " with non-hex characters"))
        key = bytes.fromhex(text.decode("ascii"))
    try:
        return check_signing_key(key)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None


def signing_timestamp_now() -> int:
    """Wall-clock time as a MAVLink signing timestamp (10 us units since 2015-01-01)."""
    return int(max(time.time() - SIGNING_EPOCH_UNIX_S, 0.0) * 100_000)


def _signature_matches(key: bytes, msgbuf) -> bool:
    """Whether the 6-byte signature at the end of the signed MAVLink 2 frame ``msgbuf`` is right for ``key``."""
    h = hashlib.sha256()
    h.update(key)
    h.update(msgbuf[:-6])
    return hmac.compare_digest(h.digest()[:6], bytes(msgbuf[-6:]))


def _check_signature(mav, msgbuf, src_system: int, src_component: int) -> bool:
    """Replacement for ``MAVLink.check_signature`` in the C library's order: signature first, then timestamp.

    pymavlink's own check records a stream's timestamp before comparing the signature, so one forged packet with a
    far-future timestamp would make every later genuine packet of that stream look like a replay.
    """
    sig = mav.signing
    if not _signature_matches(sig.secret_key, msgbuf):
        return False
    link_id = msgbuf[-13]
    stamp = int.from_bytes(bytes(msgbuf[-12:-6]), "little")
    key = (link_id, src_system, src_component)
    last = sig.stream_timestamps.get(key)
    if last is None:
        if stamp + NEW_STREAM_MAX_LAG < sig.timestamp or len(sig.stream_timestamps) >= MAX_SIGNING_STREAMS:
            return False
    elif stamp <= last:
        return False
    sig.stream_timestamps[key] = stamp
    sig.timestamp = max(sig.timestamp, stamp)
    return True


@dataclass
class Clock:
    """How simulated time relates to wall time: ``speed`` × real time, ``None`` = as fast as possible, or lockstep."""

    speed: float | None = 1.0
    lockstep: bool = False


class _Link:
    def __init__(self, host: str, port: int, mav):
        self.addr = (host, port)
        self.mav = mav  # its own parser (the parser keeps partial-frame state per byte stream)
        self.sock: socket.socket | None = None
        self.peer: tuple[int, int] | None = None   # (sysid, compid) of the last GCS heartbeat


class _Upload:
    def __init__(self, link, sysid, compid, count):
        self.link, self.sysid, self.compid, self.count = link, sysid, compid, count
        self.items: list = []
        self.last_wall = 0.0
        self.retries = 0


class MavlinkVehicle:
    """Serve a :class:`~sitl.vehicle.Vehicle` over MAVLink UDP outs.

    Parameters
    ----------
    vehicle : the vehicle.
    outs : ``[(host, port), ...]`` or ``["udp:HOST:PORT", ...]``.
    clock : :class:`Clock`; default real time.
    home : (lat deg, lon deg, alt m MSL) of the local origin; ArduPilot SITL's CMAC by default.
    sysid, compid : the vehicle's MAVLink ids.
    signing_key : 32-byte MAVLink 2 secret key (see :func:`load_signing_key`); None (default) = no signing.

    Nothing is opened until :meth:`open` (or :meth:`run`).
    """

    def __init__(self, vehicle: Vehicle, outs, clock: Clock | None = None,
                 home=(HOME_LAT_DEG, HOME_LON_DEG, HOME_ALT_M), sysid: int = 1, compid: int = 1,
                 signing_key: bytes | None = None):
        self.vehicle = vehicle
        self.signing_key = None if signing_key is None else check_signing_key(signing_key)
        self.signing = None   # the MAVLinkSigning state shared by the encoder and every link's parser, once open
        self.clock = clock or Clock()
        self.home = tuple(home)
        self.sysid, self.compid = int(sysid), int(compid)
        self._outs = [parse_out(o) if isinstance(o, str) else (str(o[0]), int(o[1])) for o in outs]
        self.links: list[_Link] = []
        self.mod = None
        self.counters: dict[str, int] = {}
        self.intervals_s = dict(DEFAULT_INTERVALS_S)
        self._due: dict[str, float] = {}
        self._last_hb_wall = -math.inf
        self._upload: _Upload | None = None
        self._raw_mission: list[tuple] = []   # what was uploaded, for download
        self._ticks = 0
        self._stop = False
        self.duration_s: float | None = None
        self.sent = 0
        self.received = 0
        #: lockstep only: wall seconds without any message from the companion, once it has started the clock,
        #: after which :meth:`run` gives up and sets ``link_lost`` (the CLI exits 3)
        self.link_timeout_s: float | None = 10.0
        self.link_lost = False
        self._last_rx_wall = -math.inf

    # --------------------------------------------------------------------------------------------- lifecycle
    def open(self) -> "MavlinkVehicle":
        if self.mod is not None:
            return self
        self.mod = dialect.load()
        self._enc = self.mod.MAVLink(None, srcSystem=self.sysid, srcComponent=self.compid)
        self._enc.robust_parsing = True
        if self.signing_key is not None:
            # One signing state for sending and for every link's parser, as ArduPilot keeps one timestamp and one
            # table of streams: what we send is never timestamped behind what we have accepted.
            sig = self._enc.signing
            sig.secret_key = self.signing_key
            sig.link_id = 0
            sig.timestamp = signing_timestamp_now()
            sig.sign_outgoing = True
            sig.allow_unsigned_callback = lambda _mav, msg_id: msg_id in UNSIGNED_ACCEPTED_IDS
            self.signing = sig
        if self.clock.lockstep:
            for name in LOCKSTEP_EVERY_PERIOD:
                self.intervals_s[name] = min(self.intervals_s[name], self.vehicle.period_s)
        for host, port in self._outs:
            mav = self.mod.MAVLink(None, srcSystem=self.sysid, srcComponent=self.compid)
            mav.robust_parsing = True
            if self.signing is not None:
                mav.signing = self.signing
                mav.check_signature = (lambda m: lambda buf, ss, sc: _check_signature(m, buf, ss, sc))(mav)
            link = _Link(host, port, mav)
            fam = socket.AF_INET6 if ":" in host else socket.AF_INET
            s = socket.socket(fam, socket.SOCK_DGRAM)
            local = host in ("127.0.0.1", "localhost", "::1")
            s.bind(((host if local else ("::" if fam == socket.AF_INET6 else "0.0.0.0")), 0))
            s.setblocking(False)
            link.sock = s
            self.links.append(link)
        return self

    def close(self) -> None:
        for link in self.links:
            if link.sock is not None:
                link.sock.close()
                link.sock = None
        self.links = []

    def __enter__(self):
        return self.open()

    def __exit__(self, *exc):
        self.close()

    def stop(self) -> None:
        """Ask :meth:`run` to return (thread-safe enough: a flag read every loop)."""
        self._stop = True

    def count(self, what: str) -> None:
        self.counters[what] = self.counters.get(what, 0) + 1

    # ---------------------------------------------------------------------------------------------- sending
    def send(self, msg, link: _Link | None = None) -> None:
        buf = msg.pack(self._enc)
        self._enc.seq = (self._enc.seq + 1) % 256
        for ln in ([link] if link is not None else self.links):
            try:
                ln.sock.sendto(buf, ln.addr)
                self.sent += 1
            except OSError:  # nobody listening yet (ECONNREFUSED from an earlier ICMP) or a full buffer
                self.count("send_error")

    def _time_boot_ms(self) -> int:
        return int(round(self.vehicle.time_s * 1000.0)) & 0xFFFFFFFF

    def _build(self, name: str, instance: int = 0):
        """The message ``name`` for the current state (None if not something this vehicle sends)."""
        m, v, s = self._enc, self.vehicle, self.vehicle.state
        if name == "HEARTBEAT":
            base = self.mod.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | self.mod.MAV_MODE_FLAG_STABILIZE_ENABLED
            if v.mode in ("GUIDED", "AUTO", "RTL", "LOITER", "BRAKE", "LAND"):
                base |= self.mod.MAV_MODE_FLAG_GUIDED_ENABLED
            if v.armed:
                base |= self.mod.MAV_MODE_FLAG_SAFETY_ARMED
            status = self.mod.MAV_STATE_ACTIVE if v.armed else self.mod.MAV_STATE_STANDBY
            return m.heartbeat_encode(self.mod.MAV_TYPE_HEXAROTOR, self.mod.MAV_AUTOPILOT_ARDUPILOTMEGA, base,
                                      v.mode_number, status, 3)
        if name == "SYS_STATUS":
            M = self.mod
            sensors = (M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                       | M.MAV_SYS_STATUS_SENSOR_3D_MAG | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
                       | M.MAV_SYS_STATUS_SENSOR_GPS | M.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
                       | M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION | M.MAV_SYS_STATUS_SENSOR_YAW_POSITION
                       | M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL | M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
                       | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | M.MAV_SYS_STATUS_AHRS | M.MAV_SYS_STATUS_SENSOR_BATTERY
                       | M.MAV_SYS_STATUS_PREARM_CHECK)
            return m.sys_status_encode(sensors, sensors, sensors, 100, _i(s.batt_voltage_v * 1000, 0, 65535),
                                       _i(s.batt_current_a * 100, -1, 32767), _i(s.soc * 100, -1, 100),
                                       0, 0, 0, 0, 0, 0)
        if name == "ATTITUDE":
            return m.attitude_encode(self._time_boot_ms(), s.roll_rad, s.pitch_rad, s.yaw_rad, 0.0, 0.0, 0.0)
        if name == "LOCAL_POSITION_NED":
            p, vel = s.pos_ned_m, s.vel_ned_m_s
            return m.local_position_ned_encode(self._time_boot_ms(), p[0], p[1], p[2], vel[0], vel[1], vel[2])
        if name == "GLOBAL_POSITION_INT":
            p, vel = s.pos_ned_m, s.vel_ned_m_s
            lat, lon, alt = ned_to_global(p[0], p[1], p[2], self.home)
            hdg = math.degrees(s.yaw_rad) % 360.0
            return m.global_position_int_encode(self._time_boot_ms(), _i(lat * 1e7, -900000000, 900000000),
                                                _i(lon * 1e7, -1800000000, 1800000000),
                                                _i(alt * 1000, -2**31, 2**31 - 1), _i(-p[2] * 1000, -2**31, 2**31 - 1),
                                                _i(vel[0] * 100, -32768, 32767), _i(vel[1] * 100, -32768, 32767),
                                                _i(vel[2] * 100, -32768, 32767), _i(hdg * 100, 0, 35999))
        if name == "GPS_RAW_INT":
            p, vel = s.pos_ned_m, s.vel_ned_m_s
            lat, lon, alt = ned_to_global(p[0], p[1], p[2], self.home)
            gs = math.hypot(vel[0], vel[1])
            cog = math.degrees(math.atan2(vel[1], vel[0])) % 360.0 if gs > 0.1 else 0.0
            return m.gps_raw_int_encode(int(self.vehicle.time_s * 1e6), 3, _i(lat * 1e7, -900000000, 900000000),
                                        _i(lon * 1e7, -1800000000, 1800000000), _i(alt * 1000, -2**31, 2**31 - 1),
                                        121, 200, _i(gs * 100, 0, 65534), _i(cog * 100, 0, 35999), 10)
        if name == "HOME_POSITION":
            h = v.ms.home_ned_m
            lat, lon, alt = ned_to_global(h[0], h[1], h[2], self.home)
            return m.home_position_encode(_i(lat * 1e7, -900000000, 900000000),
                                          _i(lon * 1e7, -1800000000, 1800000000), _i(alt * 1000, -2**31, 2**31 - 1),
                                          float(h[0]), float(h[1]), float(h[2]), [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
                                          int(v.time_s * 1e6))
        if name == "EXTENDED_SYS_STATE":
            M = self.mod
            if s.on_ground:
                ls = M.MAV_LANDED_STATE_ON_GROUND
            elif v.ms.takeoff_down_m is not None:
                ls = M.MAV_LANDED_STATE_TAKEOFF
            elif v.ms.landing:
                ls = M.MAV_LANDED_STATE_LANDING
            else:
                ls = M.MAV_LANDED_STATE_IN_AIR
            return m.extended_sys_state_encode(M.MAV_VTOL_STATE_UNDEFINED, ls)
        if name == "BATTERY_STATUS":
            return self._battery(instance)
        if name == "GENERATOR_STATUS":
            return self._generator()
        if name == "EFI_STATUS":
            rpm = float(s.engine_rpm)
            return m.efi_status_encode(1, 0.0, rpm, s.fuel_used_l * 1000.0, s.fuel_flow_l_h * 1000.0 / 60.0,
                                       s.throttle_pct, s.throttle_pct, math.nan, 101.3, math.nan, math.nan,
                                       math.nan, math.nan, math.nan, math.nan, s.throttle_pct, math.nan, 12.0,
                                       math.nan)
        if name == "MISSION_CURRENT":
            ms = v.ms
            n = len(ms.mission)
            if n < 2:
                state = self.mod.MISSION_STATE_NO_MISSION
            elif ms.mission_done:
                state = self.mod.MISSION_STATE_COMPLETE
            elif v.mode == "AUTO":
                state = self.mod.MISSION_STATE_ACTIVE
            else:
                state = self.mod.MISSION_STATE_NOT_STARTED if ms.mission_index == 0 else \
                    self.mod.MISSION_STATE_PAUSED
            return m.mission_current_encode(min(ms.mission_index, max(n - 1, 0)), max(n - 1, 0), state)
        if name == "SYSTEM_TIME":
            return m.system_time_encode(0, self._time_boot_ms())
        if name == "WIND":
            # ArduPilot's WIND: the direction the wind blows FROM (deg), horizontal speed, vertical speed (up +)
            wn, we, wd = (float(x) for x in s.wind_ned_m_s)
            frm = math.degrees(math.atan2(-we, -wn)) % 360.0
            return m.wind_encode(frm, math.hypot(wn, we), -wd)
        if name == "AUTOPILOT_VERSION":
            M = self.mod
            caps = (M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                    | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                    | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2)
            return m.autopilot_version_encode(caps, (4 << 24) | (6 << 16) | (2 << 8) | 255, 0, 0, 0,
                                              [0] * 8, [0] * 8, [0] * 8, 0, 0, 1)
        return None

    def _battery(self, instance: int):
        m, s = self._enc, self.vehicle.state
        if instance == 0:
            mv = _i(s.batt_voltage_v * 1000.0, 0, 10 * 65534)
            cells = [UINT16_MAX] * 10
            # A pack above 65.5 V is split over the cell slots, as ArduPilot does.
            k = 0
            while mv > 0 and k < 10:
                cells[k] = _i(min(mv, 65534.0), 0, 65534)
                mv -= cells[k]
                k += 1
            return m.battery_status_encode(0, self.mod.MAV_BATTERY_FUNCTION_ALL, self.mod.MAV_BATTERY_TYPE_LIPO,
                                           INT16_MAX, cells, _i(s.batt_current_a * 100, -32768, 32767),
                                           _i(s.batt_consumed_ah * 1000, -1, 2**31 - 1), -1, _i(s.soc * 100, -1, 100))
        # Fuel, as ArduPilot's Generator-Fuel monitor reports it: 1 V, capacity 100 "mAh", consumed = % of tank
        # used, remaining = fuel %; the current slot carries the fuel flow (A <-> l/h, LOGS.md §B.2).
        cap = float(s.fuel_capacity_l) if s.fuel_capacity_l and s.fuel_capacity_l > 0 else math.nan
        frac = s.fuel_l / cap if math.isfinite(cap) else math.nan
        cells = [1000] + [UINT16_MAX] * 9
        return m.battery_status_encode(1, self.mod.MAV_BATTERY_FUNCTION_UNKNOWN, self.mod.MAV_BATTERY_TYPE_UNKNOWN,
                                       INT16_MAX, cells, _i(s.fuel_flow_l_h * 100, -1, 32767),
                                       _i((1.0 - frac) * 100, -1, 100), -1, _i(frac * 100, -1, 100))

    def _generator(self):
        M, s, ms = self.mod, self.vehicle.state, self.vehicle.ms
        if not s.engine_on:
            flags = M.MAV_GENERATOR_STATUS_FLAG_OFF
        elif ms.engine == "idle":
            flags = M.MAV_GENERATOR_STATUS_FLAG_IDLE | M.MAV_GENERATOR_STATUS_FLAG_READY
        else:
            flags = M.MAV_GENERATOR_STATUS_FLAG_READY
            if s.gen_power_w > 0:
                flags |= M.MAV_GENERATOR_STATUS_FLAG_GENERATING
            if s.batt_power_w < 0:
                flags |= M.MAV_GENERATOR_STATUS_FLAG_CHARGING
        bus = s.bus_voltage_v if s.bus_voltage_v > 1.0 else math.nan
        sp = ms.batt_power_setpoint_w
        sp_a = sp / bus if sp is not None and math.isfinite(bus) else math.nan
        return self._enc.generator_status_encode(flags, _i(s.engine_rpm, 0, 65534), float(s.batt_current_a),
                                                 float(s.load_power_w / bus) if math.isfinite(bus) else math.nan,
                                                 float(s.gen_power_w), float(s.bus_voltage_v), INT16_MAX,
                                                 float(sp_a), INT16_MAX, _i(s.time_s, 0, 2**32 - 1), -1)

    def send_named(self, name: str, link: _Link | None = None) -> bool:
        if name == "BATTERY_STATUS":
            self.send(self._build(name, 0), link)
            self.send(self._build(name, 1), link)
            return True
        msg = self._build(name)
        if msg is None:
            return False
        self.send(msg, link)
        return True

    def statustext(self, text: str, severity: int = 6) -> None:
        self.send(self._enc.statustext_encode(severity, text.encode("ascii", "replace")[:50]))

    def _send_due(self) -> None:
        t = self.vehicle.time_s
        eps = 1e-6
        for name, interval in self.intervals_s.items():
            if interval is None or interval <= 0:
                continue
            due = self._due.get(name, 0.0)
            if t + eps >= due:
                self.send_named(name)
                if name == "HEARTBEAT":
                    self._last_hb_wall = time.monotonic()
                # next multiple of the interval after now: no burst after a pause
                self._due[name] = (math.floor((t + eps) / interval) + 1) * interval

    def _wall_heartbeat(self) -> None:
        now = time.monotonic()
        if now - self._last_hb_wall >= 1.0:
            self._last_hb_wall = now
            self.send_named("HEARTBEAT")

    def _report_events(self) -> None:
        v = self.vehicle
        for sev, text in v.messages:
            self.statustext(text, sev)
        v.messages.clear()
        for kind, arg in v.events:
            if kind == "reached":
                self.send(self._enc.mission_item_reached_encode(int(arg)))
            elif kind in ("current", "mission_done"):
                self.send_named("MISSION_CURRENT")
            elif kind == "mode":
                self.send_named("HEARTBEAT")
        v.events.clear()

    # -------------------------------------------------------------------------------------------- receiving
    def poll(self, timeout_s: float = 0.0) -> int:
        """Receive and handle every datagram waiting (waiting up to ``timeout_s`` for the first); return count."""
        socks = [ln.sock for ln in self.links if ln.sock is not None]
        if not socks:
            if timeout_s > 0:
                time.sleep(timeout_s)
            return 0
        if timeout_s > 0:
            ready, _, _ = select.select(socks, [], [], timeout_s)
            if not ready:
                return 0
        n = 0
        for link in self.links:
            while link.sock is not None:
                try:
                    data, _addr = link.sock.recvfrom(65535)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:  # ICMP port unreachable from an out nobody listens on
                    self.count("recv_error")
                    break
                n += 1
                self._handle_bytes(link, data)
        return n

    def _handle_bytes(self, link: _Link, data: bytes) -> None:
        mav = link.mav
        if mav.buf_len() > 0:
            # A UDP datagram carries whole frames: what a bogus header left waiting is junk, not the start of the
            # next datagram (keeping it would let one hostile datagram swallow the next good command).
            self.count("partial_frame")
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = self.mod.HEADER_LEN_V1 + 2
        mav.have_prefix_error = False
        try:
            msgs = link.mav.parse_buffer(data) or []
        except Exception:  # noqa: BLE001 - the parser raising on garbage must not stop the vehicle
            self.count("bad_data")
            link.mav.buf = bytearray()
            link.mav.buf_index = 0
            return
        for msg in msgs:
            if self.signing is not None and not self._signed_ok(msg):
                continue
            self.received += 1
            self._last_rx_wall = time.monotonic()
            try:
                self.handle(link, msg)
            except Exception as exc:  # noqa: BLE001 - hostile content must never take the vehicle down
                self.count("handler_error")
                self.vehicle.say(f"MAVLink: error handling {msg.get_type()}: {exc}"[:50], 4)

    def _signed_ok(self, msg) -> bool:
        """With a key: False (and counted) for what the parser refused on signing grounds or let through unchecked."""
        t = msg.get_type()
        if t == "BAD_DATA":
            if msg.reason != "Invalid signature":
                return True   # counted as bad_data by handle()
            data = bytes(msg.data)
            if not self._has_signature(data):
                self.count("unsigned")
            elif _signature_matches(self.signing_key, data):
                self.count("bad_timestamp")   # right key: a replay, or a new stream too far behind
            else:
                self.count("bad_signature")
            return False
        if getattr(msg, "_signed", False):
            return True
        if t.startswith("UNKNOWN_"):
            # pymavlink returns unknown ids before it looks at the signature; nothing acts on them anyway
            if self._has_signature(bytes(getattr(msg, "data", b"") or b"")):
                return True   # counted as ignored by handle()
            self.count("unsigned")
            return False
        if msg.get_msgId() in UNSIGNED_ACCEPTED_IDS:
            return True
        self.count("unsigned")   # not reached with pymavlink 2.4.50: belt and braces
        return False

    def _has_signature(self, frame: bytes) -> bool:
        return (len(frame) > 2 and frame[0] == self.mod.PROTOCOL_MARKER_V2
                and bool(frame[2] & self.mod.MAVLINK_IFLAG_SIGNED))

    def _for_us(self, msg) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        if ts not in (0, self.sysid) or tc not in (0, self.compid):
            self.count("other_system")
            return False
        return True

    def handle(self, link: _Link, msg) -> None:
        """Act on one decoded message from ``link``."""
        t = msg.get_type()
        if t == "BAD_DATA":
            self.count("bad_data")
            return
        if msg.get_srcSystem() == self.sysid and msg.get_srcComponent() == self.compid:
            self.count("own_echo")
            return
        h = getattr(self, "_on_" + t.lower(), None)
        if h is None:
            self.count("ignored")
            return
        h(link, msg)

    def _ack(self, link, msg, command: int, result: int) -> None:
        self.send(self._enc.command_ack_encode(command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()),
                  link)

    def _on_heartbeat(self, link, msg) -> None:
        link.peer = (msg.get_srcSystem(), msg.get_srcComponent())

    def _on_timesync(self, link, msg) -> None:
        if msg.tc1 == 0:
            self.send(self._enc.timesync_encode(int(self.vehicle.time_s * 1e9), msg.ts1), link)

    # commands --------------------------------------------------------------------------------------------
    def _on_command_long(self, link, msg) -> None:
        if not self._for_us(msg):
            return
        params = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
        self._ack(link, msg, msg.command, self.command(link, msg.command, params, msg))

    def _on_command_int(self, link, msg) -> None:
        if not self._for_us(msg):
            return
        params = [msg.param1, msg.param2, msg.param3, msg.param4, msg.x * 1e-7, msg.y * 1e-7, msg.z]
        self._ack(link, msg, msg.command, self.command(link, msg.command, params, msg))

    def command(self, link, cmd: int, p: list[float], msg=None) -> int:
        """Execute MAV_CMD ``cmd`` with params ``p`` (7 floats); return the MAV_RESULT."""
        v = self.vehicle

        def res(r: Result) -> int:
            if not r.ok and r.reason:
                v.say(r.reason[:50], 4)
            return _RESULT[r.code]

        if cmd == CMD_COMPONENT_ARM_DISARM:
            if p[0] not in (0.0, 1.0):
                return RESULT_DENIED
            return res(v.arm(p[0] == 1.0, force=(p[1] == ARM_FORCE_MAGIC)))
        if cmd == CMD_DO_SET_MODE:
            if not all(math.isfinite(x) for x in p[:2]):
                return RESULT_DENIED
            if not int(p[0]) & 1:  # only custom modes, as ArduPilot
                return RESULT_UNSUPPORTED
            mode = int(p[1])
            if mode != p[1] or mode not in MODE_NAMES:
                return RESULT_DENIED
            return res(v.set_mode(mode))
        if cmd == CMD_NAV_TAKEOFF:
            alt = p[6]
            return res(v.takeoff(None if math.isnan(alt) else alt))
        if cmd == CMD_NAV_LAND:
            return res(v.set_mode("LAND"))
        if cmd == CMD_NAV_RETURN_TO_LAUNCH:
            return res(v.set_mode("RTL"))
        if cmd == CMD_MISSION_START:
            return res(v.set_mode("AUTO"))
        if cmd == CMD_DO_SET_MISSION_CURRENT:
            if not math.isfinite(p[0]):
                return RESULT_DENIED
            r = v.set_mission_current(int(p[0]))
            if r.ok:
                self.send_named("MISSION_CURRENT")
            return res(r)
        if cmd == CMD_DO_CHANGE_SPEED:
            speed = p[1]
            if not math.isfinite(speed) or speed <= 0:
                return RESULT_DENIED
            v.ms.speed_m_s = min(speed, v.autopilot.params.speed_xy_m_s)
            return RESULT_ACCEPTED
        if cmd in (CMD_REQUEST_MESSAGE, CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            msg_id = 148 if cmd == CMD_REQUEST_AUTOPILOT_CAPABILITIES else p[0]
            if not math.isfinite(msg_id):
                return RESULT_DENIED
            cls = self.mod.mavlink_map.get(int(msg_id))
            if cls is None:
                return RESULT_DENIED
            name = cls.msgname
            if name == "PARAM_VALUE" or name == "MISSION_COUNT":
                return RESULT_UNSUPPORTED
            ok = self.send_named(name, link)
            return RESULT_ACCEPTED if ok else RESULT_UNSUPPORTED
        if cmd == CMD_SET_MESSAGE_INTERVAL:
            if not (math.isfinite(p[0]) and math.isfinite(p[1])):
                return RESULT_DENIED
            cls = self.mod.mavlink_map.get(int(p[0]))
            if cls is None or cls.msgname not in DEFAULT_INTERVALS_S:
                return RESULT_UNSUPPORTED if cls is not None else RESULT_DENIED
            us = p[1]
            name = cls.msgname
            if us == -1:
                self.intervals_s[name] = None
            elif us == 0:
                self.intervals_s[name] = DEFAULT_INTERVALS_S[name]
            elif us > 0:
                self.intervals_s[name] = max(us * 1e-6, 0.01)
                self._due[name] = self.vehicle.time_s
            else:
                return RESULT_DENIED
            return RESULT_ACCEPTED
        if cmd == CMD_DO_ENGINE_CONTROL:
            if p[0] not in (0.0, 1.0):
                return RESULT_DENIED
            return res(v.set_engine("run" if p[0] == 1.0 else "stop", v.ms.governor_rpm))
        if cmd == CMD_LOWEHEISER_SET_STATE:
            # p2 engine state 0 off / 1 run (2 = idle, our extension); p3 governor 0 manual / 1 governed;
            # p4 manual throttle % (taken as a speed demand: rpm = 6000 x throttle / 100, the unit's nominal).
            if not all(math.isfinite(x) for x in p[1:3]) or p[1] not in (0.0, 1.0, 2.0) or p[2] not in (0.0, 1.0):
                return RESULT_DENIED
            engine = {0.0: "stop", 1.0: "run", 2.0: "idle"}[p[1]]
            rpm = None
            if p[2] == 0.0:
                if not math.isfinite(p[3]) or not 0.0 <= p[3] <= 100.0:
                    return RESULT_DENIED
                rpm = 6000.0 * p[3] / 100.0
            return res(v.set_engine(engine, rpm))
        if cmd == CMD_DO_GRIPPER:
            return res(v.release_payload()) if p[1] == 0.0 else RESULT_ACCEPTED
        self.count("unsupported_command")
        return RESULT_UNSUPPORTED

    def _on_set_mode(self, link, msg) -> None:
        if msg.target_system != self.sysid:
            self.count("other_system")
            return
        if not msg.base_mode & 1:
            result = RESULT_UNSUPPORTED
        elif msg.custom_mode not in MODE_NAMES:
            result = RESULT_DENIED
        else:
            result = _RESULT[self.vehicle.set_mode(int(msg.custom_mode)).code]
        self._ack(link, msg, 11, result)  # ArduPilot acks SET_MODE with command = the message id

    # setpoints ------------------------------------------------------------------------------------------
    def _on_set_position_target_local_ned(self, link, msg) -> None:
        if not self._for_us(msg):
            return
        try:
            self._apply_target(msg)
        finally:
            if self.clock.lockstep:
                self._tick()

    def _apply_target(self, msg) -> None:
        v = self.vehicle
        mask = msg.type_mask
        if mask & (MASK_POS | MASK_VEL | MASK_ACC | MASK_YAW | MASK_YAW_RATE) == \
                (MASK_POS | MASK_VEL | MASK_ACC | MASK_YAW | MASK_YAW_RATE):
            return  # a pure clock tick
        groups = {}
        for key, bits, vals, limit in (("pos", MASK_POS, (msg.x, msg.y, msg.z), MAX_ABS_POS_M),
                                       ("vel", MASK_VEL, (msg.vx, msg.vy, msg.vz), MAX_ABS_VEL_M_S),
                                       ("acc", MASK_ACC, (msg.afx, msg.afy, msg.afz), MAX_ABS_ACC_M_S2)):
            used = mask & bits
            if used == bits:
                continue
            if used != 0 or (key == "acc" and mask & MASK_FORCE):
                self.count("setpoint_rejected")  # partly ignored vectors and force targets: ArduCopter refuses
                return
            arr = np.array(vals, float)
            if not np.all(np.isfinite(arr)) or np.any(np.abs(arr) > limit):
                self.count("setpoint_rejected")
                v.say(f"Guided: bad {key} target ignored", 4)
                return
            groups[key] = arr
        yaw = None if mask & MASK_YAW else msg.yaw
        yaw_rate = None if mask & MASK_YAW_RATE else msg.yaw_rate
        if (yaw is not None and not math.isfinite(yaw)) or (yaw_rate is not None and not math.isfinite(yaw_rate)):
            self.count("setpoint_rejected")
            return
        frame = msg.coordinate_frame
        s = v.state
        if frame in (FRAME_BODY_NED, FRAME_BODY_OFFSET_NED):
            c, sn = math.cos(s.yaw_rad), math.sin(s.yaw_rad)
            rot = np.array([[c, -sn, 0.0], [sn, c, 0.0], [0.0, 0.0, 1.0]])
            groups = {k: rot @ a for k, a in groups.items()}
            if yaw is not None and frame == FRAME_BODY_OFFSET_NED:
                yaw = s.yaw_rad + yaw
        elif frame not in (FRAME_LOCAL_NED, FRAME_LOCAL_OFFSET_NED):
            self.count("setpoint_rejected")
            return
        if "pos" in groups and frame in (FRAME_LOCAL_OFFSET_NED, FRAME_BODY_OFFSET_NED, FRAME_BODY_NED):
            groups["pos"] = groups["pos"] + s.pos_ned_m
        if not groups and yaw is None and yaw_rate is None:
            return
        if not groups:  # yaw only: hold here with that heading
            groups["pos"] = np.array(v.ms.hold_ned_m if v.ms.hold_ned_m is not None else s.pos_ned_m, float)
        r = v.set_guided_target(GuidedTarget(groups.get("pos"), groups.get("vel"), groups.get("acc"), yaw, yaw_rate))
        if not r.ok:
            self.count("setpoint_refused")

    def _on_hybrid_battery_setpoint(self, link, msg) -> None:
        if not self._for_us(msg):
            return
        self._battery_setpoint(msg.power_w)

    def _on_named_value_float(self, link, msg) -> None:
        # the transport stock ArduPilot firmware can carry (ardupilot/scripts/hybrid_battery_setpoint.lua reads it)
        if _text(msg.name) == dialect.BATTERY_SETPOINT_NAME:
            self._battery_setpoint(msg.value)

    def _battery_setpoint(self, p: float) -> None:
        if math.isinf(p):
            self.count("batt_setpoint_clamped")
        self.vehicle.set_battery_setpoint(None if math.isnan(p) else p)

    # params ---------------------------------------------------------------------------------------------
    def _param_value(self, name: str, link) -> None:
        names = list(PARAMS)
        self.send(self._enc.param_value_encode(name.encode("ascii"), float(self.vehicle.params[name]),
                                               self.mod.MAV_PARAM_TYPE_REAL32, len(names), names.index(name)), link)

    def _on_param_request_list(self, link, msg) -> None:
        if not self._for_us(msg):
            return
        for name in PARAMS:
            self._param_value(name, link)

    def _on_param_request_read(self, link, msg) -> None:
        if not self._for_us(msg):
            return
        names = list(PARAMS)
        name = _text(msg.param_id)
        if msg.param_index >= 0:
            if msg.param_index >= len(names):
                self.count("param_unknown")
                return
            name = names[msg.param_index]
        if name not in PARAMS:
            self.count("param_unknown")
            return
        self._param_value(name, link)

    def _on_param_set(self, link, msg) -> None:
        if not self._for_us(msg):
            return
        name = _text(msg.param_id)
        if name not in PARAMS:
            self.count("param_unknown")
            return
        r = self.vehicle.set_param(name, float(msg.param_value))
        if not r.ok:
            self.vehicle.say(r.reason[:50], 4)
        self._param_value(name, link)  # the echo carries the value now in force (old value if refused)

    # mission --------------------------------------------------------------------------------------------
    def _mission_ack(self, link, sysid, compid, result: int, mission_type: int = 0) -> None:
        self.send(self._enc.mission_ack_encode(sysid, compid, result, mission_type), link)

    def _on_mission_count(self, link, msg) -> None:
        if not self._for_us(msg):
            return
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        mtype = getattr(msg, "mission_type", 0)
        if mtype != 0:
            self._mission_ack(link, *src, self.mod.MAV_MISSION_UNSUPPORTED, mtype)
            return
        if msg.count > MAX_MISSION_ITEMS:
            self._mission_ack(link, *src, self.mod.MAV_MISSION_NO_SPACE)
            return
        if msg.count == 0:
            self._raw_mission = []
            self.vehicle.set_mission([])
            self._mission_ack(link, *src, self.mod.MAV_MISSION_ACCEPTED)
            return
        self._upload = _Upload(link, *src, msg.count)
        self._request_next()

    def _request_next(self) -> None:
        up = self._upload
        up.last_wall = time.monotonic()
        self.send(self._enc.mission_request_int_encode(up.sysid, up.compid, len(up.items)), up.link)

    def _on_mission_item_int(self, link, msg, scale: float = 1e-7) -> None:
        if not self._for_us(msg):
            return
        up = self._upload
        if up is None or getattr(msg, "mission_type", 0) != 0:
            self.count("mission_unexpected")
            return
        if msg.seq != len(up.items):
            self.count("mission_out_of_sequence")
            self._request_next()
            return
        frame = msg.frame
        local = frame in (FRAME_LOCAL_NED, FRAME_LOCAL_OFFSET_NED)
        xs = 1e-4 if local and scale != 1.0 else scale  # MISSION_ITEM_INT: local x, y are m * 1e4
        raw = (msg.seq, frame, msg.command, msg.autocontinue, msg.param1, msg.param2, msg.param3, msg.param4,
               msg.x * xs, msg.y * xs, msg.z)
        if not all(math.isfinite(x) for x in raw[8:]):
            self._upload = None
            self._mission_ack(link, up.sysid, up.compid, self.mod.MAV_MISSION_INVALID)
            return
        up.items.append(raw)
        if len(up.items) < up.count:
            self._request_next()
            return
        self._upload = None
        try:
            items = [self._to_item(r) for r in up.items]
        except ValueError:
            self._mission_ack(link, up.sysid, up.compid, self.mod.MAV_MISSION_UNSUPPORTED_FRAME)
            return
        self._raw_mission = up.items
        self.vehicle.set_mission(items)
        self._mission_ack(link, up.sysid, up.compid, self.mod.MAV_MISSION_ACCEPTED)
        self.vehicle.say(f"Flight plan received ({len(items)} items)")

    def _on_mission_item(self, link, msg) -> None:
        self._on_mission_item_int(link, msg, scale=1.0)

    def _to_item(self, raw) -> MissionItem:
        """One uploaded item → local :class:`MissionItem` (NED about the home position)."""
        seq, frame, cmd, _auto, p1, p2, _p3, _p4, x, y, z = raw
        if cmd == CMD_DO_CHANGE_SPEED:
            return MissionItem(cmd, speed_m_s=p2 if math.isfinite(p2) and p2 > 0 else None)
        if cmd == CMD_DO_GRIPPER:
            return MissionItem(cmd, hold_s=p2)
        if cmd == CMD_NAV_RETURN_TO_LAUNCH or frame == FRAME_MISSION:
            return MissionItem(cmd, relative=False)
        home_down = float(self.vehicle.ms.home_ned_m[2])
        if frame in (FRAME_LOCAL_NED,):
            n, e, d = x, y, z
        elif frame in (FRAME_GLOBAL, FRAME_GLOBAL_INT, FRAME_GLOBAL_RELATIVE_ALT, FRAME_GLOBAL_RELATIVE_ALT_INT,
                       FRAME_GLOBAL_TERRAIN_ALT, FRAME_GLOBAL_TERRAIN_ALT_INT):
            if x == 0 and y == 0:  # ArduPilot: no position = here
                n = e = math.nan
            else:
                n, e = global_to_ned(x, y, self.home)
            d = -(z - self.home[2]) if frame in (FRAME_GLOBAL, FRAME_GLOBAL_INT) else home_down - z
        else:
            raise ValueError(f"frame {frame}")
        hold = p1 if cmd in (CMD_NAV_WAYPOINT, CMD_NAV_LOITER_TIME) and math.isfinite(p1) and p1 > 0 else 0.0
        here = not (math.isfinite(n) and math.isfinite(e))
        if cmd == CMD_NAV_TAKEOFF:
            return MissionItem(cmd, down_m=home_down - abs(z) if frame != FRAME_LOCAL_NED else d, relative=False)
        if cmd in (CMD_NAV_LAND, CMD_NAV_LOITER_UNLIM, CMD_NAV_LOITER_TIME) and here:
            return MissionItem(cmd, down_m=d, hold_s=hold, relative=False)
        if here:
            n, e = 0.0, 0.0
        return MissionItem(cmd, n, e, d, hold_s=hold)

    def _raw_from_items(self, items) -> list[tuple]:
        """A preloaded mission (``sitl run --mission``) in the wire form a download returns, as ArduPilot stores
        it: seq 0 home (global), NAV items in GLOBAL_RELATIVE_ALT_INT about home, a DO_CHANGE_SPEED before each
        waypoint whose leg speed changes, DO_GRIPPER as a release (the inverse of :meth:`_to_item`)."""
        raw: list[tuple] = []
        home_down = float(self.vehicle.ms.home_ned_m[2])
        lat0, lon0, alt0 = self.home
        speed = None

        def add(frame, cmd, p1=0.0, p2=0.0, p3=0.0, p4=0.0, x=0.0, y=0.0, z=0.0):
            raw.append((len(raw), frame, cmd, 1, float(p1), float(p2), float(p3), float(p4), x, y, float(z)))

        for k, it in enumerate(items):
            if k == 0:
                add(FRAME_GLOBAL, it.command, x=lat0, y=lon0, z=alt0)
                continue
            if it.command == CMD_DO_GRIPPER:
                add(FRAME_MISSION, it.command, p1=1.0, p2=it.hold_s)
                continue
            if it.command == CMD_DO_CHANGE_SPEED:
                add(FRAME_MISSION, it.command, p1=1.0, p2=it.speed_m_s or -1.0, p3=-1.0)
                speed = it.speed_m_s
                continue
            if it.command == CMD_NAV_TAKEOFF:
                add(FRAME_GLOBAL_RELATIVE_ALT_INT, it.command, z=home_down - it.down_m)
                continue
            if it.speed_m_s is not None and it.speed_m_s != speed:
                add(FRAME_MISSION, CMD_DO_CHANGE_SPEED, p1=1.0, p2=it.speed_m_s, p3=-1.0)
                speed = it.speed_m_s
            if not it.relative:
                add(FRAME_GLOBAL_RELATIVE_ALT_INT, it.command, p1=it.hold_s, z=home_down - it.down_m)
                continue
            lat, lon, _ = ned_to_global(it.north_m, it.east_m, it.down_m, self.home)
            add(FRAME_GLOBAL_RELATIVE_ALT_INT, it.command, p1=it.hold_s, x=lat, y=lon, z=home_down - it.down_m)
        return raw

    def _on_mission_request_list(self, link, msg) -> None:
        if not self._for_us(msg):
            return
        if not self._raw_mission and self.vehicle.ms.mission:
            self._raw_mission = self._raw_from_items(self.vehicle.ms.mission)
        mtype = getattr(msg, "mission_type", 0)
        count = len(self._raw_mission) if mtype == 0 else 0
        self.send(self._enc.mission_count_encode(msg.get_srcSystem(), msg.get_srcComponent(), count, mtype), link)

    def _on_mission_request_int(self, link, msg) -> None:
        if not self._for_us(msg):
            return
        if not 0 <= msg.seq < len(self._raw_mission):
            self._mission_ack(link, msg.get_srcSystem(), msg.get_srcComponent(), self.mod.MAV_MISSION_INVALID_SEQUENCE)
            return
        seq, frame, cmd, auto, p1, p2, p3, p4, x, y, z = self._raw_mission[msg.seq]
        xs = 1e4 if frame in (FRAME_LOCAL_NED, FRAME_LOCAL_OFFSET_NED) else 1e7
        self.send(self._enc.mission_item_int_encode(msg.get_srcSystem(), msg.get_srcComponent(), seq, frame, cmd,
                                                    int(seq == self.vehicle.ms.mission_index), auto, p1, p2, p3, p4,
                                                    _i(x * xs, -2**31, 2**31 - 1), _i(y * xs, -2**31, 2**31 - 1), z),
                  link)

    _on_mission_request = _on_mission_request_int

    def _on_mission_ack(self, link, msg) -> None:
        pass  # the end of a download; nothing to do

    def _on_mission_clear_all(self, link, msg) -> None:
        if not self._for_us(msg):
            return
        self._raw_mission = []
        self._upload = None
        self.vehicle.set_mission([])
        self._mission_ack(link, msg.get_srcSystem(), msg.get_srcComponent(), self.mod.MAV_MISSION_ACCEPTED,
                          getattr(msg, "mission_type", 0))

    def _on_mission_set_current(self, link, msg) -> None:
        if not self._for_us(msg):
            return
        if self.vehicle.set_mission_current(int(msg.seq)).ok:
            self.send_named("MISSION_CURRENT")

    # streams -------------------------------------------------------------------------------------------
    def _on_request_data_stream(self, link, msg) -> None:
        if not self._for_us(msg):
            return
        names = DATA_STREAMS.get(msg.req_stream_id)
        if names is None:
            self.count("ignored")
            return
        for name in names:
            if msg.start_stop == 0 or msg.req_message_rate == 0:
                self.intervals_s[name] = None
            else:
                self.intervals_s[name] = 1.0 / min(max(msg.req_message_rate, 1), 100)
                self._due[name] = self.vehicle.time_s

    # ------------------------------------------------------------------------------------------------ clock
    def _tick(self) -> None:
        if self.duration_s is not None and self.vehicle.time_s >= self.duration_s - 1e-9:
            return
        self.vehicle.step()
        self._ticks += 1
        self._after_step()

    def _after_step(self) -> None:
        self._report_events()
        self._send_due()

    def service(self) -> None:
        """Wall-clock chores: heartbeat while time stands still, mission upload retries."""
        self._wall_heartbeat()
        if self.signing is not None:  # ArduPilot moves its signing timestamp on with GPS / wall time
            self.signing.timestamp = max(self.signing.timestamp, signing_timestamp_now())
        up = self._upload
        if up is not None and time.monotonic() - up.last_wall > 1.0:
            if up.retries >= 5:
                self._upload = None
                self._mission_ack(up.link, up.sysid, up.compid, self.mod.MAV_MISSION_OPERATION_CANCELLED)
            else:
                up.retries += 1
                self._request_next()

    def run(self, duration_s: float | None = None, wall_timeout_s: float | None = None) -> int:
        """Serve until ``duration_s`` of simulated time (None: until :meth:`stop`); return periods stepped.

        ``wall_timeout_s`` bounds the wall-clock time (a safety net for tests and lockstep without a companion).
        """
        self.open()
        self.duration_s = duration_s
        v = self.vehicle
        start_steps = v.steps
        wall0 = time.monotonic()
        self._send_due()
        steps0 = v.steps

        def done() -> bool:
            if self._stop:
                return True
            if duration_s is not None and v.time_s >= duration_s - 1e-9:
                return True
            return wall_timeout_s is not None and time.monotonic() - wall0 > wall_timeout_s

        if self.clock.lockstep:
            while not done():
                self.poll(0.05)
                self.service()
                if self.link_timeout_s is not None and self._ticks > 0 and \
                        time.monotonic() - self._last_rx_wall > self.link_timeout_s:
                    self.link_lost = True
                    self.vehicle.say("Lockstep: companion lost", 2)
                    self._report_events()
                    break
        elif self.clock.speed is None:
            k = 0
            while not done():
                self.poll(0.0)
                v.step()
                self._after_step()
                k += 1
                if k % 10 == 0:
                    self.service()
        else:
            speed = float(self.clock.speed)
            while not done():
                due = wall0 + (v.steps - steps0 + 1) * v.period_s / speed
                while True:
                    wait = due - time.monotonic()
                    if wait <= 0 or self._stop:
                        break
                    self.poll(min(wait, 0.05))
                    self.service()
                self.poll(0.0)
                v.step()
                self._after_step()
        return v.steps - start_steps
