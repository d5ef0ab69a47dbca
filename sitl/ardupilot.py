"""Real ArduCopter SITL (ArduPilot's own firmware built for this machine), started for the user: ``sitl ardupilot``.

:class:`ArduPilotSITL` runs the binary the user built (``--bin`` or ``ARDUPILOT_SITL``; :func:`find_binary`) as a hexa
(``--model hexa``) with our parameter files (``ardupilot/params/``: the hexa base, the hybrid additions, the
generator's), the battery-setpoint Lua script installed in its ``scripts/``, an optional mission uploaded before any
client talks to it, in a fresh working folder it keeps (``eeprom.bin``, ``logs/*.BIN``: the DataFlash log ArduPilot
wrote, returned by :meth:`ArduPilotSITL.stop`).

Isolation. ArduCopter SITL binds its sockets (SERIALn ``tcp:``, RC input, the simulator ports) on 0.0.0.0. Here it
runs in a network namespace of its own (``unshare -n``, or ``unshare -r -n`` for a user without root), where it has
no network at all; each MAVLink output is a pseudo-terminal instead (``--serialN uart:/dev/pts/K``), which is not
network-namespaced, and this module bridges it to UDP on 127.0.0.1 (``out``): every MAVLink frame of the firmware
becomes one datagram to ``out`` from a socket bound to 127.0.0.1, and what comes back to that socket is written to
the terminal. A client sees what ArduPilot's own ``udpclient:`` output gives it (the vehicle sends first; replies go
back to the sending address). Where no namespace can be made (``unshare`` missing or forbidden), the firmware runs
in the machine's namespace, with the same pseudo-terminal outputs, and a warning says its other sockets are open.

Serial ports: the outputs are SERIAL0, SERIAL1, SERIAL2 in order (ArduCopter's MAVLink ports by default); the
generator and EFI simulations take SERIAL5 / SERIAL6 (``sim:loweheiser``, ``sim:richenpower``, ``sim:megasquirt``).
``instance`` is ArduPilot's ``-I`` (ports + 10·N inside the namespace) and sets SYSID_THISMAV = N + 1 as ArduPilot's
``sim_vehicle.py`` does.

The mission (``mission="M1"``..``"M5"``, :mod:`sitl.model.missions`) is uploaded with the mission protocol over the
first output's terminal, as ground station system 254, before the bridge starts: home (seq 0) at ``home``, a
takeoff, the waypoints in MAV_FRAME_GLOBAL_RELATIVE_ALT_INT (:func:`infra.mavlink.mission.wire_items`, the same wire
form ``sitl run`` gives a download).

Physics. ``physics="builtin"`` (the default) flies ArduPilot's own hexa model (``--model hexa``). ``physics="plant"``
flies our plant instead: ``--model JSON:127.0.0.1`` with :class:`sitl.json_physics.JSONPhysics` answering the
firmware's lockstep frames in this process. The firmware sends its frames to UDP 127.0.0.1:9002 (+ 10·instance) of
ITS network namespace, so the command that enters the namespace is a small launcher (:data:`JSON_LAUNCHER`): it
brings the namespace's loopback up, binds that UDP port there, hands the socket to this process over an inherited
Unix socket (SCM_RIGHTS), and then becomes the firmware (``exec``). The physics thread serves the socket; no port
of the machine's own network is opened. ``ardupilot/params/plant.parm`` is loaded after the generator's file.
With the plant, ``generator="loweheiser"`` is OUR generator: :class:`sitl.loweheiser.LoweheiserDevice` on a
pseudo-terminal as SERIAL5 (in place of ArduPilot's ``sim:loweheiser``, whose numbers are fixed), attached to the
plant, with ``plant_loweheiser.parm`` after ``loweheiser.parm``; ArduPilot's driver then commands our engine.
"""

from __future__ import annotations

import glob
import math
import os
import select
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import tty
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")

__all__ = ["ArduPilotSITL", "ArduPilotError", "find_binary", "GENERATORS", "HOME", "PARAMS_DIR", "SCRIPT",
           "MavlinkFramer", "netns_prefix", "PHYSICS", "JSON_LAUNCHER", "TRUTH_FILE"]

REPO = Path(__file__).resolve().parents[1]
PARAMS_DIR = REPO / "ardupilot" / "params"
SCRIPT = REPO / "ardupilot" / "scripts" / "hybrid_battery_setpoint.lua"
PLANT_BATTERY_SCRIPT = REPO / "ardupilot" / "scripts" / "plant_battery.lua"
PLANT_BATTERY_SERIAL = 7      # the plant's battery lines to plant_battery.lua (plant.parm: SERIAL7_PROTOCOL 28)
BINARY_ENV = "ARDUPILOT_SITL"
#: ArduPilot's SITL home of its own autotests (Canberra model flying field): lat, lon, alt MSL m, heading deg
HOME = (-35.363261, 149.165230, 584.0, 353.0)
BASE_PARAMS = ("hexa.parm", "hybrid.parm")
#: generator → (its parameter files, {SERIAL port: the simulated device on it})
GENERATORS = {
    "loweheiser": (("loweheiser.parm",), {5: "sim:loweheiser"}),
    "richenpower": (("richenpower.parm",), {5: "sim:richenpower", 6: "sim:megasquirt"}),
    "none": ((), {}),
}
PHYSICS = ("builtin", "plant")
PLANT_PARAMS = "plant.parm"
PLANT_GENERATOR_PARAMS = {"loweheiser": "plant_loweheiser.parm"}   # our generator device on the plant
TRUTH_FILE = "plant_truth.csv"
OUT_SERIALS = (0, 1, 2)
UART_BAUD = 921600
GCS_SYSTEM = 254          # the launcher's own ids while it uploads the mission
GCS_COMPONENT = 190
START_TIMEOUT_S = 30.0    # wall seconds from start to the firmware's first heartbeat
UPLOAD_ATTEMPTS = 5


#: run as ``python -c JSON_LAUNCHER FD PORT FIRMWARE ARGS...`` inside the firmware's network namespace: loopback up
#: (SIOCGIFFLAGS / SIOCSIFFLAGS with IFF_UP on "lo"), a UDP socket bound to 127.0.0.1:PORT sent back over the Unix
#: socket FD, then exec of the firmware (same process id: the caller's stop signals reach it)
JSON_LAUNCHER = r"""
import fcntl, os, socket, struct, sys
chan = socket.socket(fileno=int(sys.argv[1]))
port = int(sys.argv[2])
udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
try:
    flags = struct.unpack_from("16sH", fcntl.ioctl(udp.fileno(), 0x8913, struct.pack("16sH22x", b"lo", 0)))[1]
    if not flags & 1:
        fcntl.ioctl(udp.fileno(), 0x8914, struct.pack("16sH22x", b"lo", flags | 1))
except OSError as exc:
    sys.stderr.write("json launcher: cannot bring the loopback up: %s\n" % exc)
udp.bind(("127.0.0.1", port))
socket.send_fds(chan, [b"j"], [udp.fileno()])
chan.close()
udp.close()
os.execv(sys.argv[3], sys.argv[3:])
"""


class ArduPilotError(RuntimeError):
    """The binary or the run cannot be used; the message is one line, for the command line."""


def find_binary(path: str | os.PathLike | None = None) -> Path:
    """The ArduCopter SITL binary: ``path``, else ``$ARDUPILOT_SITL``; ArduPilotError if absent or not executable."""
    where = "--bin"
    if path is None:
        path, where = os.environ.get(BINARY_ENV) or None, BINARY_ENV
    if not path:
        raise ArduPilotError(f"no ArduCopter SITL binary: give --bin PATH or set {BINARY_ENV} (build one with "
                             f"ArduPilot's instructions: ./waf configure --board sitl && ./waf copter)")
    p = Path(path)
    if not p.exists():
        raise ArduPilotError(f"{p}: no such file ({where})")
    if not p.is_file() or not os.access(p, os.X_OK):
        raise ArduPilotError(f"{p}: not an executable file ({where})")
    # absolute: the firmware is started in its working folder, where a relative path names nothing
    return p.resolve()


_NETNS: list | None = None


def netns_prefix() -> list[str] | None:
    """The command prefix that runs a program in a network namespace of its own (``unshare -n``, or ``unshare -r
    -n`` without root), checked once by running ``true`` under it; None when neither works here."""
    global _NETNS
    if _NETNS is None:
        _NETNS = [None]
        exe = shutil.which("unshare")
        if exe:
            for pre in ([exe, "-n"], [exe, "-r", "-n"]):
                try:
                    ok = subprocess.run(pre + ["true"], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                        stderr=subprocess.DEVNULL, timeout=10).returncode == 0
                except (OSError, subprocess.TimeoutExpired):
                    ok = False
                if ok:
                    _NETNS = [pre]
                    break
    return _NETNS[0]


class MavlinkFramer:
    """Cuts a byte stream into whole MAVLink 1/2 frames (by their start byte and length; bytes that start no frame
    are dropped and counted in ``junk``). The checksum is the receiver's business: a frame is cut by its length."""

    def __init__(self):
        self.buf = bytearray()
        self.junk = 0

    def feed(self, data: bytes) -> list[bytes]:
        buf = self.buf
        buf += data
        out = []
        while buf:
            if buf[0] not in (0xFD, 0xFE):
                k = min((i for i in (buf.find(b"\xfd"), buf.find(b"\xfe")) if i >= 0), default=len(buf))
                self.junk += k
                del buf[:k]
                continue
            if len(buf) < 3:
                break
            if buf[0] == 0xFD:
                n = 12 + buf[1] + (13 if buf[2] & 0x01 else 0)
            else:
                n = 8 + buf[1]
            if len(buf) < n:
                break
            out.append(bytes(buf[:n]))
            del buf[:n]
        return out


class _Bridge:
    """One MAVLink output: a pseudo-terminal's master end ↔ a UDP socket on 127.0.0.1 sending to ``out``."""

    def __init__(self, host: str, port: int):
        self.master, self.slave = os.openpty()
        tty.setraw(self.master)
        tty.setraw(self.slave)
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self.slave)
        self.dest = (host, port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.framer = MavlinkFramer()
        self.counters = {"to_udp": 0, "to_vehicle": 0, "dropped_to_vehicle": 0, "udp_error": 0}

    def from_vehicle(self) -> None:
        try:
            data = os.read(self.master, 65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:            # the firmware closed its end (it stopped)
            return
        for frame in self.framer.feed(data):
            try:
                self.sock.sendto(frame, self.dest)
                self.counters["to_udp"] += 1
            except OSError:        # nobody listens yet (ICMP unreachable), or the buffer is full: as a radio would
                self.counters["udp_error"] += 1

    def to_vehicle(self) -> None:
        while True:
            try:
                data, _ = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                self.counters["udp_error"] += 1
                return
            try:
                os.write(self.master, data)
                self.counters["to_vehicle"] += 1
            except (BlockingIOError, OSError):
                self.counters["dropped_to_vehicle"] += 1

    def close(self) -> None:
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass
        self.sock.close()


def _parse_out(spec: str) -> tuple[str, int]:
    kind, sep, rest = str(spec).partition(":")
    host, sep2, port = rest.rpartition(":")
    if kind not in ("udp", "udpout") or not sep or not sep2 or not port.isdigit() or not 0 < int(port) < 65536:
        raise ArduPilotError(f"bad --out {spec!r}: expected udp:HOST:PORT")
    if host not in ("127.0.0.1", "localhost"):
        raise ArduPilotError(f"--out {spec}: only 127.0.0.1 is served (the firmware stays on this machine)")
    return "127.0.0.1", int(port)


class ArduPilotSITL:
    """One run of ArduCopter SITL (see the module docstring).

    Parameters
    ----------
    binary : the SITL binary (:func:`find_binary` checks it).
    out : ``udp:127.0.0.1:PORT`` or a list of them (SERIAL0, SERIAL1, SERIAL2).
    generator : "loweheiser", "richenpower" or "none".
    mission : None, a mission name (M1..M5, ID) or a QGC WPL 110 file to upload before the bridge starts; ``seed``
        the named mission's wind seed.
    speedup : ArduPilot's ``--speedup`` (simulated seconds per wall second, when the machine keeps up).
    workdir : the working folder (made; must be empty if it exists); default a new folder under the system's temp.
    params : ``{NAME: value}`` loaded last (after ``params_files``); params_files : more ``.parm`` files.
    instance : ArduPilot's ``-I N``; SYSID_THISMAV = N + 1.
    isolate : "auto" (a network namespace when one can be made), "netns" (required) or "none".
    serial_devices : ``{SERIAL port: device}`` replacing or adding to the generator's simulated devices, e.g.
        ``{5: "uart:/dev/pts/7:115200"}`` for a device of ours on a pseudo-terminal in place of ``sim:loweheiser``.
    physics : "builtin" (ArduPilot's hexa) or "plant" (ours through the JSON backend; module docstring).
    rate_hz : ArduPilot's ``--rate`` (physics frames per simulated second); None = ArduPilot's default (1200 for
        JSON). With the plant the default is 800: the firmware's pre-arm check wants the gyro (one sample per
        frame) at 1.8x its 400 Hz loop.
    plant : the :class:`sitl.json_physics.JSONPhysics` to serve (physics "plant"; default one built from ``seed``,
        the mission's wind and ``plant_params``). Devices attach to it before :meth:`start`.
    plant_params : the plant's :class:`sitl.model.params.HybridParams` for that default (None: the default plant).
    """

    def __init__(self, binary, out="udp:127.0.0.1:14550", generator: str = "loweheiser", mission: str | None = None,
                 seed: int = 0, speedup: float = 1.0, workdir=None, params: dict | None = None, params_files=(),
                 instance: int = 0, home=HOME, isolate: str = "auto", serial_devices: dict | None = None,
                 physics: str = "builtin", rate_hz: int | None = None, plant=None, plant_params=None):
        self.binary = find_binary(binary)
        outs = [out] if isinstance(out, str) else list(out)
        if not outs or len(outs) > len(OUT_SERIALS):
            raise ArduPilotError(f"give 1 to {len(OUT_SERIALS)} --out (SERIAL0..2), got {len(outs)}")
        self.outs = [_parse_out(o) for o in outs]
        if generator not in GENERATORS:
            raise ArduPilotError(f"--generator {generator!r}: expected one of {', '.join(GENERATORS)}")
        self.generator = generator
        self.mission_name, self.seed = mission, int(seed)
        self.mission = None
        self.mission_wire = None         # a QGC WPL 110 file's items, uploaded as they are
        if mission is not None and Path(mission).is_file():
            from infra.mavlink.mission import read_wpl
            try:
                self.mission_wire = read_wpl(mission)
            except OSError as exc:
                raise ArduPilotError(f"--mission {mission}: {exc.strerror}") from None
            except ValueError as exc:
                raise ArduPilotError(f"--mission {mission}: {exc}") from None
        elif mission is not None:
            from sitl.model.missions import get_mission
            try:
                self.mission = get_mission(mission, self.seed)
            except (KeyError, ValueError) as exc:
                raise ArduPilotError(f"--mission {mission}: {exc}") from None
        if not (float(speedup) > 0):
            raise ArduPilotError(f"--speedup must be > 0, got {speedup}")
        self.speedup = float(speedup)
        self.params = dict(params or {})
        self.params_files = [Path(p) for p in params_files]
        for p in self.params_files:
            if not p.is_file():
                raise ArduPilotError(f"{p}: no such parameter file (--params)")
        if not 0 <= int(instance) <= 250:
            raise ArduPilotError(f"--instance must be 0..250, got {instance}")
        self.instance = int(instance)
        self.home = tuple(float(x) for x in home)
        if isolate not in ("auto", "netns", "none"):
            raise ArduPilotError(f"isolate must be auto, netns or none, got {isolate!r}")
        self.isolate = isolate
        self.serial_devices = dict(GENERATORS[generator][1])
        for k, dev in (serial_devices or {}).items():
            if int(k) in OUT_SERIALS[:len(self.outs)]:
                raise ArduPilotError(f"SERIAL{k} is a MAVLink output here; give the device another port")
            self.serial_devices[int(k)] = str(dev)
        if physics not in PHYSICS:
            raise ArduPilotError(f"--physics {physics!r}: expected one of {', '.join(PHYSICS)}")
        self.physics = physics
        if rate_hz is None and physics == "plant":
            rate_hz = 800
        if rate_hz is not None and not (isinstance(rate_hz, (int, float)) and math.isfinite(rate_hz)
                                        and 50 <= rate_hz <= 10000 and float(rate_hz).is_integer()):
            raise ArduPilotError(f"--rate must be a whole number of frames per second in 50..10000, got {rate_hz}")
        self.rate_hz = None if rate_hz is None else int(rate_hz)
        self.plant = plant
        if physics == "plant" and plant is None:
            from sitl.json_physics import JSONPhysics, standing_yaw_rad
            wind = getattr(self.mission, "wind", None)
            self.plant = JSONPhysics(params=plant_params, seed=self.seed, wind=wind,
                                     yaw_rad=standing_yaw_rad(self.home[3]))
        self._physics_stop = threading.Event()
        self._physics_thread: threading.Thread | None = None
        self._json_sock: socket.socket | None = None
        self._battery_pty: tuple | None = None      # (master fd, slave path, slave fd)
        # our generator device on the plant (generator "loweheiser" unless SERIAL5 was given another device)
        self.own_generator = (physics == "plant" and generator in PLANT_GENERATOR_PARAMS
                              and 5 not in (serial_devices or {}))
        self.generator_device = None
        self._generator_fd: int | None = None
        if physics == "plant" and PLANT_BATTERY_SERIAL in self.serial_devices:
            raise ArduPilotError(f"SERIAL{PLANT_BATTERY_SERIAL} carries the plant's battery with --physics plant; "
                                 f"give the device another port")
        self.truth_path: Path | None = None
        self.workdir = None if workdir is None else Path(workdir)
        self.proc: subprocess.Popen | None = None
        self.bridges: list[_Bridge] = []
        self.isolated = False
        self.warnings: list[str] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.log_path: Path | None = None
        self.started_wall = None
        self.mission_items = 0           # items uploaded (home included), once start() has uploaded a mission

    # ----------------------------------------------------------------------------------------------- set-up
    def _prepare_workdir(self) -> Path:
        if self.workdir is None:
            self.workdir = Path(tempfile.mkdtemp(prefix="hybrid-uav-ardupilot-"))
        else:
            if self.workdir.exists() and (not self.workdir.is_dir() or any(self.workdir.iterdir())):
                raise ArduPilotError(f"{self.workdir}: the working folder must be new or empty (--workdir)")
            self.workdir.mkdir(parents=True, exist_ok=True)
        scripts = self.workdir / "scripts"
        scripts.mkdir()
        shutil.copy2(SCRIPT, scripts / SCRIPT.name)
        if self.physics == "plant":
            shutil.copy2(PLANT_BATTERY_SCRIPT, scripts / PLANT_BATTERY_SCRIPT.name)
        extra = dict(self.params)
        if "SYSID_THISMAV" not in extra and "MAV_SYSID" not in extra:
            extra["MAV_SYSID"] = self.instance + 1        # 4.7's name (SYSID_THISMAV before)
            extra["SYSID_THISMAV"] = self.instance + 1
        with open(self.workdir / "run.parm", "w", encoding="utf-8") as f:
            f.write("# written by sitl ardupilot for this run: loaded last\n")
            for k, v in extra.items():
                f.write(f"{k} {float(v):.9g}\n")
        return self.workdir

    def command(self) -> list[str]:
        """The firmware's command line (the pseudo-terminals must exist: after :meth:`start` made them)."""
        files, _ = GENERATORS[self.generator]
        if self.own_generator:
            files = files + (PLANT_GENERATOR_PARAMS[self.generator],)
        if self.physics == "plant":
            files = files + (PLANT_PARAMS,)
        defaults = [PARAMS_DIR / f for f in BASE_PARAMS + files] + self.params_files + [self.workdir / "run.parm"]
        lat, lon, alt, hdg = self.home
        model = "JSON:127.0.0.1" if self.physics == "plant" else "hexa"
        cmd = [str(self.binary), "--model", model, "--speedup", f"{self.speedup:g}", "-I", str(self.instance),
               "-w", "--home", f"{lat:.7f},{lon:.7f},{alt:g},{hdg:g}",
               "--defaults", ",".join(str(p) for p in defaults)]
        if self.rate_hz is not None:
            cmd += ["--rate", str(self.rate_hz)]
        for k, b in zip(OUT_SERIALS, self.bridges):
            cmd += [f"--serial{k}", f"uart:{b.path}:{UART_BAUD}"]
        for k, dev in sorted(self.serial_devices.items()):
            cmd += [f"--serial{k}", dev]
        if self._battery_pty is not None:
            cmd += [f"--serial{PLANT_BATTERY_SERIAL}", f"uart:{self._battery_pty[1]}:115200"]
        return cmd

    def start(self, timeout_s: float = START_TIMEOUT_S) -> "ArduPilotSITL":
        """Start the firmware, wait for its first heartbeat, upload the mission, start the bridges."""
        self._prepare_workdir()
        self.bridges = [_Bridge(h, p) for h, p in self.outs]
        prefix = None
        if self.isolate != "none":
            prefix = netns_prefix()
            if prefix is None and self.isolate == "netns":
                raise ArduPilotError("no network namespace can be made here (unshare -n / unshare -r -n failed)")
        if prefix is None:
            self.warnings.append("no network namespace here: the firmware's own sockets (RC input, unused "
                                 "serial ports) are open on this machine's network")
        self.isolated = prefix is not None
        out = open(self.workdir / "arducopter.out", "wb")
        if self.physics == "plant":
            master, slave = os.openpty()
            tty.setraw(master)
            tty.setraw(slave)
            os.set_blocking(master, False)
            self._battery_pty = (master, os.ttyname(slave), slave)
            self.plant.battery_fd = master
        if self.own_generator and self.generator_device is None:
            from sitl.loweheiser import LoweheiserDevice, open_pty
            self._generator_fd, path = open_pty()
            self.generator_device = LoweheiserDevice(self._generator_fd, plant_source=self.plant)
            self.plant.attach(self.generator_device)
            self.serial_devices[5] = f"uart:{path}:115200"
        command, pass_fds, chan = self.command(), (), None
        if self.physics == "plant":
            chan, child = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
            command = [sys.executable, "-c", JSON_LAUNCHER, str(child.fileno()), str(9002 + 10 * self.instance)] \
                + command
            pass_fds = (child.fileno(),)
        try:
            self.proc = subprocess.Popen((prefix or []) + command, cwd=self.workdir, stdin=subprocess.DEVNULL,
                                         stdout=out, stderr=subprocess.STDOUT, start_new_session=True,
                                         pass_fds=pass_fds)
        except OSError as exc:
            self._close_bridges()
            raise ArduPilotError(f"{self.binary}: cannot start: {exc.strerror}") from None
        finally:
            out.close()
            if chan is not None:
                child.close()
        self.started_wall = time.monotonic()
        try:
            if chan is not None:
                self._start_physics(chan, timeout_s)
            self._first_heartbeat(timeout_s)
            if self.mission is not None or self.mission_wire is not None:
                self._upload_mission(timeout_s)
        except BaseException:
            self.stop()
            raise
        self._thread = threading.Thread(target=self._relay, name="ardupilot-bridge", daemon=True)
        self._thread.start()
        return self

    def _start_physics(self, chan: socket.socket, timeout_s: float) -> None:
        """Receive the firmware namespace's UDP socket from the launcher and serve the plant on it."""
        chan.settimeout(timeout_s)
        try:
            _, fds, _, _ = socket.recv_fds(chan, 16, 1)
        except (OSError, socket.timeout):
            fds = []
        finally:
            chan.close()
        if not fds:
            raise ArduPilotError(f"the JSON launcher sent no socket (see {self.workdir / 'arducopter.out'})")
        self._json_sock = socket.socket(fileno=fds[0])
        self._physics_thread = threading.Thread(target=self.plant.serve, args=(self._json_sock, self._physics_stop),
                                                name="ardupilot-json-physics", daemon=True)
        self._physics_thread.start()

    def _mav(self):
        from infra.mavlink import dialect
        mod = dialect.load()
        mav = mod.MAVLink(None, srcSystem=GCS_SYSTEM, srcComponent=GCS_COMPONENT)
        mav.robust_parsing = True
        return mod, mav

    def _exchange(self, mav, until, timeout_s: float, send=None, every_s: float = 0.5, quiet_timeout: bool = False):
        """Read the first output's terminal until ``until(msg)`` is true (then return msg), sending ``send()`` every
        ``every_s``; ArduPilotError when the firmware exits or the wall time runs out."""
        b = self.bridges[0]
        end = time.monotonic() + timeout_s
        next_send = 0.0
        while True:
            now = time.monotonic()
            if self.proc.poll() is not None:
                raise ArduPilotError(f"{self.binary}: exited with code {self.proc.returncode} during start-up "
                                     f"(see {self.workdir / 'arducopter.out'})")
            if now > end:
                if quiet_timeout:
                    return None
                raise ArduPilotError(f"{self.binary}: no answer within {timeout_s:g} s of wall time "
                                     f"(see {self.workdir / 'arducopter.out'})")
            if send is not None and now >= next_send:
                for frame in send():
                    os.write(b.master, frame)
                next_send = now + every_s
            r, _, _ = select.select([b.master], [], [], 0.05)
            if not r:
                continue
            try:
                data = os.read(b.master, 65536)
            except (BlockingIOError, OSError):
                continue
            for msg in mav.parse_buffer(data) or []:
                if msg.get_type() != "BAD_DATA" and until(msg):
                    return msg

    def _first_heartbeat(self, timeout_s: float) -> None:
        mod, mav = self._mav()
        self._exchange(mav, lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1, timeout_s)

    def _upload_mission(self, timeout_s: float) -> None:
        """MISSION_COUNT, then each MISSION_ITEM_INT the firmware asks for, until its MISSION_ACK."""
        from infra.mavlink.mission import mission_items_from_waypoints, wire_items
        m = self.mission
        items = self.mission_wire if m is None else wire_items(
            mission_items_from_waypoints(m.waypoints, getattr(m, "altitude_m", None),
                                         getattr(m, "payload_drop", None)), self.home[:3])
        mod, mav = self._mav()
        target = int(self.params.get("MAV_SYSID", self.params.get("SYSID_THISMAV", self.instance + 1)))
        master = self.bridges[0].master
        last = {"request": time.monotonic(), "count_sent": 0.0}

        def send():
            frames = [mav.heartbeat_encode(6, 8, 0, 0, 0).pack(mav)]        # a ground station's heartbeat
            now = time.monotonic()
            # MISSION_COUNT once, and again only after 2 s without a request (a resend restarts the transfer)
            if now - max(last["request"], last["count_sent"]) > 2.0 or not last["count_sent"]:
                frames.append(mav.mission_count_encode(target, 1, len(items), 0).pack(mav))
                last["count_sent"] = now
            return frames

        def take(msg):
            t = msg.get_type()
            if t in ("MISSION_REQUEST_INT", "MISSION_REQUEST") and msg.target_system == GCS_SYSTEM:
                last["request"] = time.monotonic()
                if 0 <= int(msg.seq) < len(items):
                    it = items[int(msg.seq)]
                    x, y = it.wire_xy()
                    os.write(master, mav.mission_item_int_encode(
                        target, 1, it.seq, it.frame, it.command, 0, it.autocontinue, it.param1, it.param2,
                        it.param3, it.param4, x, y, it.z, 0).pack(mav))
                return False
            return t == "MISSION_ACK" and msg.target_system == GCS_SYSTEM

        # just after boot the firmware may refuse (no space before its mission store is up, or a cancelled
        # transfer): the upload is retried a second later, up to UPLOAD_ATTEMPTS times
        for attempt in range(UPLOAD_ATTEMPTS):
            last.update(request=time.monotonic(), count_sent=0.0)
            ack = self._exchange(mav, take, timeout_s, send=send, every_s=0.5)
            if int(ack.type) == 0:
                break
            self._exchange(mav, lambda m: False, 1.0, send=lambda: [mav.heartbeat_encode(6, 8, 0, 0, 0).pack(mav)],
                           quiet_timeout=True)
        else:
            raise ArduPilotError(f"the firmware refused the mission {self.mission_name} {UPLOAD_ATTEMPTS} times "
                                 f"(MAV_MISSION_RESULT {int(ack.type)})")
        self.mission_items = len(items)

    # -------------------------------------------------------------------------------------------------- run
    def _relay(self) -> None:
        by_fd = {}
        for b in self.bridges:
            by_fd[b.master] = b.from_vehicle
            by_fd[b.sock.fileno()] = b.to_vehicle
        fds = list(by_fd)
        while not self._stop.is_set():
            try:
                r, _, _ = select.select(fds, [], [], 0.2)
            except (OSError, ValueError):
                return
            for fd in r:
                by_fd[fd]()

    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def counters(self) -> dict:
        """The bridges' counts (frames to UDP, datagrams to the vehicle, drops), summed."""
        out: dict[str, int] = {}
        for b in self.bridges:
            for k, v in b.counters.items():
                out[k] = out.get(k, 0) + v
        out["junk_bytes"] = sum(b.framer.junk for b in self.bridges)
        return out

    def kill(self, sig: int = signal.SIGKILL) -> None:
        """Send ``sig`` to the firmware's process group (a test's crash; :meth:`stop` still collects the log)."""
        if self.running():
            try:
                os.killpg(self.proc.pid, sig)
            except ProcessLookupError:
                pass

    def stop(self, timeout_s: float = 10.0) -> Path | None:
        """Stop the firmware (SIGTERM to its process group, SIGKILL after ``timeout_s``), the bridges, and return
        the DataFlash log it wrote (the newest ``logs/*.BIN``), or None."""
        self._stop.set()
        if self.proc is not None:
            if self.proc.poll() is None:
                self.kill(signal.SIGTERM)
                try:
                    self.proc.wait(timeout_s)
                except subprocess.TimeoutExpired:
                    self.kill(signal.SIGKILL)
                    self.proc.wait(timeout_s)
        if self._thread is not None:
            self._thread.join(2.0)
        self._physics_stop.set()
        if self._physics_thread is not None:
            self._physics_thread.join(2.0)
            self._physics_thread = None
        if self._json_sock is not None:
            self._json_sock.close()
            self._json_sock = None
        if self.plant is not None and self.workdir is not None and self.plant.frames:
            self.truth_path = self.workdir / TRUTH_FILE
            self.plant.write_truth(self.truth_path)
        self._close_bridges()
        logs = sorted(glob.glob(str(self.workdir / "logs" / "*.BIN"))) if self.workdir is not None else []
        self.log_path = Path(logs[-1]) if logs else None
        return self.log_path

    def _close_bridges(self) -> None:
        for b in self.bridges:
            b.close()
        if self._battery_pty is not None:
            if self.plant is not None:
                self.plant.battery_fd = None
            for fd in (self._battery_pty[0], self._battery_pty[2]):
                try:
                    os.close(fd)
                except OSError:
                    pass
            self._battery_pty = None
        if self._generator_fd is not None:
            try:
                os.close(self._generator_fd)
            except OSError:
                pass
            self._generator_fd = None

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()
