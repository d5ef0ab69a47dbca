"""The simulated vehicle's MAVLink endpoint: its sockets, its clock, and :class:`MavlinkVehicle`, which ties the
vehicle to the message builders (:mod:`~sitl.mavlink_vehicle.streams`), the command handler
(:mod:`~sitl.mavlink_vehicle.commands`) and the protocol servers (:mod:`~sitl.mavlink_vehicle.servers`).

Links are UDP "outs" as ArduPilot SITL and MAVProxy make them (``--out udp:HOST:PORT``): the vehicle sends to a
listening GCS or companion from its own socket and takes the replies arriving on that socket. Each out has its own
parser. Messages are encoded and decoded with the ``hybrid_uav`` dialect (ardupilotmega plus
``HYBRID_BATTERY_SETPOINT``, see :mod:`infra.mavlink.dialect`), MAVLink 2.

Clocking (:class:`Clock`): real time × ``speed``, as fast as possible (``speed=None``), or lockstep: the vehicle
stands still until a SET_POSITION_TARGET_LOCAL_NED addressed to it arrives, applies it and advances exactly one
control period, then sends what is due (in lockstep LOCAL_POSITION_NED, ATTITUDE, BATTERY_STATUS and
GENERATOR_STATUS are due every period, so the companion sees every step). A target whose type mask ignores
everything is a pure clock tick. While the clock stands still HEARTBEAT is still sent once per wall-clock second.
A companion that has started the clock and then sends nothing for ``link_timeout_s`` (10 s wall) is taken as lost:
:meth:`MavlinkVehicle.run` returns with ``link_lost`` set.

Hostile input never raises out of the endpoint: undecodable bytes (bad CRC, unknown message ids) are counted in
``counters['bad_data']``; messages for another system are ignored (``counters['other_system']``); an exception in a
handler is counted (``handler_error``) and reported in a STATUSTEXT.

Signing (MAVLink 2, as ArduPilot with a key set) is :func:`infra.mavlink.signing.enable_signing`, one signing state
for the encoder and every link's parser: given a 32-byte ``signing_key`` the vehicle signs everything it sends (link
id 0, timestamp in 10 µs units since 2015-01-01, kept at least at wall-clock time and never behind the newest
timestamp accepted) and drops every incoming packet that is not validly signed with that key, except RADIO_STATUS,
which ArduPilot also takes unsigned (from radios that cannot sign). The dropped ones are counted:
``counters['unsigned']`` (no signature, MAVLink 1 included), ``counters['bad_signature']`` (wrong key or mangled) and
``counters['bad_timestamp']`` (a correct signature whose timestamp is not newer than the last one accepted from that
(link id, system, component) stream, i.e. a replay, or a new stream more than 60 s behind the vehicle's clock). As in
ArduPilot's C library (and unlike pymavlink's own check) the signature is checked before the timestamp, so a
packet with a wrong signature cannot move a stream's timestamp forward and lock out the real sender.
SETUP_SIGNING is not acted on (the key comes only from the command line or the constructor).
"""

from __future__ import annotations

import math
import os
import select
import socket
import time
from dataclasses import dataclass

from infra.mavlink import dialect
from infra.mavlink.commands import LOCKSTEP_WAITING_TEXT
from infra.mavlink.frames import HOME
from infra.mavlink.signing import (UNSIGNED_ACCEPTED_IDS, check_signing_key, enable_signing, has_signature,
                                   signature_matches, signing_timestamp_now)
from sitl.mavlink_vehicle.commands import CommandHandler
from sitl.mavlink_vehicle.servers import MissionServer, ParamServer
from sitl.mavlink_vehicle.streams import (BATTERY_IDS, DATA_STREAMS, DEFAULT_INTERVALS_S, LOCKSTEP_EVERY_PERIOD,
                                         OFF_UNTIL_ASKED, MessageBuilder)
from sitl.vehicle import Vehicle

os.environ.setdefault("MAVLINK20", "1")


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


class MavlinkVehicle:
    """Serve a :class:`~sitl.vehicle.Vehicle` over MAVLink UDP outs.

    Parameters
    ----------
    vehicle : the vehicle.
    outs : ``[(host, port), ...]`` or ``["udp:HOST:PORT", ...]``.
    clock : :class:`Clock`; default real time.
    home : (lat deg, lon deg, alt m MSL) of the local origin; ArduPilot SITL's CMAC by default.
    sysid, compid : the vehicle's MAVLink ids.
    signing_key : 32-byte MAVLink 2 secret key (see :func:`infra.mavlink.signing.load_signing_key`); None (default)
        = no signing.

    Nothing is opened until :meth:`open` (or :meth:`run`).
    """

    def __init__(self, vehicle: Vehicle, outs, clock: Clock | None = None, home=HOME, sysid: int = 1,
                 compid: int = 1, signing_key: bytes | None = None):
        self.vehicle = vehicle
        self.signing_key = None if signing_key is None else check_signing_key(signing_key)
        self.signing = None   # the MAVLinkSigning state shared by the encoder and every link's parser, once open
        self.clock = clock or Clock()
        self.home = tuple(home)
        self.sysid, self.compid = int(sysid), int(compid)
        self._outs = [parse_out(o) if isinstance(o, str) else (str(o[0]), int(o[1])) for o in outs]
        self.links: list[_Link] = []
        self.mod = None       # the dialect module, once open
        self.enc = None       # the encoder (this vehicle's ids and signing), once open
        self.counters: dict[str, int] = {}
        self.intervals_s = self.default_intervals()
        self._due: dict[str, float] = {}
        #: set by a PREFLIGHT_REBOOT_SHUTDOWN the handler accepted: :meth:`reboot` once its ack is sent
        self.reboot_after_ack = False
        self.reboots = 0
        self._last_hb_wall = -math.inf
        self.builder: MessageBuilder | None = None   # once open
        self.command_handler = CommandHandler(self)
        self.param_server = ParamServer(self)
        self.mission_server = MissionServer(self)
        self._handlers = {"HEARTBEAT": self._on_heartbeat, "TIMESYNC": self._on_timesync,
                          "REQUEST_DATA_STREAM": self._on_request_data_stream}
        for server in (self.command_handler, self.param_server, self.mission_server):
            self._handlers.update(server.handlers())
        self._ticks = 0
        self._stop = False
        self.duration_s: float | None = None
        self.sent = 0
        self.received = 0
        #: lockstep only: wall seconds without any message from the companion, once it has started the clock,
        #: after which :meth:`run` gives up and sets ``link_lost`` (the CLI exits 3)
        self.link_timeout_s: float | None = 10.0
        #: one-line notices for the operator (the CLI prints them on stderr), each said once; see :meth:`notice`
        self.notices: list[str] = []
        self.on_notice = None
        self.link_lost = False
        self._last_rx_wall = -math.inf

    # --------------------------------------------------------------------------------------------- lifecycle
    def open(self) -> "MavlinkVehicle":
        """Load the dialect, set up signing and bind one UDP socket per out (once; later calls do nothing)."""
        if self.mod is not None:
            return self
        self.mod = dialect.load()
        self.enc = self.mod.MAVLink(None, srcSystem=self.sysid, srcComponent=self.compid)
        self.enc.robust_parsing = True
        self.builder = MessageBuilder(self.mod, self.enc, self.vehicle, self.home)
        if self.signing_key is not None:
            # One signing state for sending and for every link's parser, as ArduPilot keeps one timestamp and one
            # table of streams: what we send is never timestamped behind what we have accepted.
            self.signing = enable_signing(self.enc, self.signing_key, link_id=0,
                                          accept_unsigned_ids=UNSIGNED_ACCEPTED_IDS)
        self.intervals_s = self.default_intervals()
        for host, port in self._outs:
            mav = self.mod.MAVLink(None, srcSystem=self.sysid, srcComponent=self.compid)
            mav.robust_parsing = True
            if self.signing is not None:
                enable_signing(mav, self.signing_key, signing=self.signing)
            link = _Link(host, port, mav)
            fam = socket.AF_INET6 if ":" in host else socket.AF_INET
            s = socket.socket(fam, socket.SOCK_DGRAM)
            local = host in ("127.0.0.1", "localhost", "::1")
            s.bind(((host if local else ("::" if fam == socket.AF_INET6 else "0.0.0.0")), 0))
            s.setblocking(False)
            link.sock = s
            self.links.append(link)
        return self

    def default_intervals(self) -> dict[str, float | None]:
        """The stream intervals at boot: :data:`~sitl.mavlink_vehicle.streams.DEFAULT_INTERVALS_S`, the ones off
        until asked, and in lockstep :data:`~sitl.mavlink_vehicle.streams.LOCKSTEP_EVERY_PERIOD` every period."""
        out: dict[str, float | None] = dict(DEFAULT_INTERVALS_S)
        out.update({name: None for name in OFF_UNTIL_ASKED})
        if self.clock.lockstep:
            for name in LOCKSTEP_EVERY_PERIOD:
                out[name] = min(out[name], self.vehicle.period_s)
        return out

    def reboot(self) -> None:
        """What MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN does (accepted only disarmed): the autopilot restarts, the
        aircraft does not. The boot clock (every ``time_boot_ms``) starts again from 0, which a client sees as a
        reboot; the streams go back to their boot intervals and the mode to STABILIZE, an upload in progress is
        dropped; parameters and the mission stay, as ArduPilot keeps them in its storage. The plant goes on where
        it is (position, fuel, charge: a reboot refills nothing), and so does the flight log, one file (ArduPilot
        would start a new one). ArduCopter is silent for a second or two while it boots; this vehicle is not."""
        self.reboot_after_ack = False
        self.reboots += 1
        v = self.vehicle
        self.builder.boot_s = v.time_s
        self.intervals_s = self.default_intervals()
        self._due = {}
        self.mission_server.upload = None
        v.set_mode("STABILIZE")
        v.say("ArduCopter V4.6.2 (hybrid-uav sitl)", 6)
        v.say("Frame: HEXA/X", 6)
        self._report_events()
        self.send_named("HEARTBEAT")
        self.send_named("GPS_GLOBAL_ORIGIN")
        self.send_named("HOME_POSITION")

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

    def notice(self, text: str, statustext: str) -> None:
        """Tell the operator once (``on_notice(text)``, the CLI's stderr line), and the GCS (``statustext``)."""
        if text in self.notices:
            return
        self.notices.append(text)
        if self.on_notice is not None:
            self.on_notice(text)
        self.statustext(statustext[:50], 4)

    # ---------------------------------------------------------------------------------------------- sending
    def send(self, msg, link: _Link | None = None) -> None:
        buf = msg.pack(self.enc)
        self.enc.seq = (self.enc.seq + 1) % 256
        for ln in ([link] if link is not None else self.links):
            try:
                ln.sock.sendto(buf, ln.addr)
                self.sent += 1
            except OSError:  # nobody listening yet (ECONNREFUSED from an earlier ICMP) or a full buffer
                self.count("send_error")

    def send_named(self, name: str, link: _Link | None = None) -> bool:
        if name == "BATTERY_STATUS":
            for instance in BATTERY_IDS:
                self.send(self.builder.build(name, instance), link)
            return True
        msg = self.builder.build(name)
        if msg is None:
            return False
        self.send(msg, link)
        return True

    def statustext(self, text: str, severity: int = 6) -> None:
        self.send(self.enc.statustext_encode(severity, text.encode("ascii", "replace")[:50]))

    def set_stream_interval(self, name: str, interval_s: float | None, start_now: bool = False) -> None:
        """Send stream ``name`` every ``interval_s`` of simulated time (None: not at all); ``start_now``: the next one
        is due at once rather than at the next multiple of the interval."""
        self.intervals_s[name] = interval_s
        if start_now:
            self._due[name] = self.vehicle.time_s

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
            if self.clock.lockstep and self._ticks == 0:
                # what a companion without --lockstep needs to be told: nothing moves until it ticks the clock
                self.statustext(LOCKSTEP_WAITING_TEXT, 6)

    def _report_events(self) -> None:
        v = self.vehicle
        for sev, text in v.messages:
            self.statustext(text, sev)
        v.messages.clear()
        for kind, arg in v.events:
            if kind == "reached":
                self.send(self.enc.mission_item_reached_encode(int(arg)))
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
            if not has_signature(self.mod, data):
                self.count("unsigned")
            elif signature_matches(self.signing_key, data):
                self.count("bad_timestamp")   # right key: a replay, or a new stream too far behind
            else:
                self.count("bad_signature")
            return False
        if getattr(msg, "_signed", False):
            return True
        if t.startswith("UNKNOWN_"):
            # pymavlink returns unknown ids before it looks at the signature; nothing acts on them anyway
            if has_signature(self.mod, bytes(getattr(msg, "data", b"") or b"")):
                return True   # counted as ignored by handle()
            self.count("unsigned")
            return False
        if msg.get_msgId() in UNSIGNED_ACCEPTED_IDS:
            return True
        self.count("unsigned")   # not reached with pymavlink 2.4.50: belt and braces
        return False

    def for_us(self, msg) -> bool:
        """Whether ``msg`` is addressed to this vehicle (or to everyone); counts ``other_system`` when not."""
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
        h = self._handlers.get(t)
        if h is None:
            self.count("ignored")
            return
        h(link, msg)

    def _on_heartbeat(self, link, msg) -> None:
        link.peer = (msg.get_srcSystem(), msg.get_srcComponent())

    def _on_timesync(self, link, msg) -> None:
        if msg.tc1 == 0:
            self.send(self.enc.timesync_encode(int(self.builder.boot_time_s() * 1e9), msg.ts1), link)

    def _on_request_data_stream(self, link, msg) -> None:
        if not self.for_us(msg):
            return
        names = DATA_STREAMS.get(msg.req_stream_id)
        if names is None:
            self.count("ignored")
            return
        for name in names:
            if msg.start_stop == 0 or msg.req_message_rate == 0:
                self.set_stream_interval(name, None)
            else:
                self.set_stream_interval(name, 1.0 / min(max(msg.req_message_rate, 1), 100), start_now=True)

    # ------------------------------------------------------------------------------------------------ clock
    def tick(self) -> None:
        """Lockstep: advance one control period (unless the run's duration is reached) and send what is due."""
        if self.duration_s is not None and self.vehicle.time_s >= self.duration_s - 1e-9:
            return
        self.vehicle.step()
        self._ticks += 1
        self._after_step()

    def _after_step(self) -> None:
        if self.vehicle.state.engine_on:
            self.builder.engine_runtime_s += self.vehicle.period_s
        self._report_events()
        self._send_due()

    def service(self) -> None:
        """Wall-clock chores: heartbeat while time stands still, mission upload retries."""
        self._wall_heartbeat()
        if self.signing is not None:  # ArduPilot moves its signing timestamp on with GPS / wall time
            self.signing.timestamp = max(self.signing.timestamp, signing_timestamp_now())
        self.mission_server.service()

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
        self.send_named("GPS_GLOBAL_ORIGIN")   # ArduPilot sends it once the EKF has its origin (ours: at once)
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
