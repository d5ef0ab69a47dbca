"""Our plant as the physics of real ArduCopter SITL: a server for ArduPilot's JSON backend (``--model JSON``).

ArduPilot's ``libraries/SITL/SIM_JSON.cpp`` sends, every physics frame, one UDP datagram of its servo outputs to
port 9002 (+ 10·instance): little-endian ``uint16 magic`` (18458: 16 channels; 29569: 32), ``uint16 frame_rate``
(frames per simulated second it asks for), ``uint32 frame_count``, then the PWMs (``uint16`` µs). It then waits
(lockstep: it resends the same packet after 1 s of silence) for one line of JSON back to the sending address:
``timestamp`` (s, physics time), ``imu.gyro`` (rad/s, body FRD), ``imu.accel_body`` (m/s², body, specific force),
``position`` (m, NED from home), ``velocity`` (m/s, NED), ``quaternion`` ([w, x, y, z], body to NED). Its parser
(``sscanf("[%f, %f, %f]")`` right after ``"key":``) needs compact JSON: no space after a colon.

The flight battery. Newer ArduPilot reads ``battery.voltage`` / ``battery.current`` from this line into SITL's
analog battery sensor (``BATT_MONITOR 4``); the build of record (4.7.0-dev 2598e9d4) does not: its "JSON received"
list on the console has no battery key, and the analog monitor reads SITL's own simulated pack. We send the key
anyway (``battery_in_json``; harmless to a parser without it) and feed the firmware through its scripting battery
backend instead (``BATT_MONITOR 29``): every ``battery_every_s`` of simulated time one text line
``PB,<volts>,<amps>,<mAh drawn>,<remaining %>`` goes to a serial port (a pseudo-terminal, ``SERIAL7_PROTOCOL 28``
"scripting"), where ``ardupilot/scripts/plant_battery.lua`` reads it and hands it to
``battery:handle_scripting``. The values are the plant's battery terminal voltage, current (> 0 discharging), the
charge drawn and the SOC.

Each frame advances, by ``1 / frame_rate``: the wind (:class:`sitl.model.wind.DrydenWind`, one sample held per
0.1 s as the plant's control period; seeded), the rigid body (:class:`sitl.model.rigid.RigidBody`, motors 1..6 =
servo outputs 1..6) at the current mass (dry + payload + fuel), and the powertrain (:class:`sitl.plant.Powertrain`)
with the rotors' electrical load. The frames are the clock; nothing here reads the wall clock but the real-time
factor's report, so a run is deterministic for a seed and the firmware's inputs.

The battery power setpoint comes from the servo output ``hybrid_battery_setpoint.lua`` drives (SERVO10, function
94 Script1, ``HBS_*`` defaults: 1000 µs passive, 1100..1900 µs = −2000..+2000 W) unless a setter overrides it; with
it, the generator power the DC-DC holds from the second output (SERVO11, Script2: 1000 µs none, 1100..1900 µs =
0..4000 W; :attr:`sitl.plant.Command.gen_power_setpoint_w`, the battery then set at every frame); the
engine mode and governor speed from :meth:`JSONPhysics.set_engine` (a generator device plugs in there). Devices
attached with :meth:`JSONPhysics.attach` get ``on_frame(t_s, state)`` every frame with the :class:`FrameState`.
The plant's truth is kept at ``record_every_s`` and written as CSV by :meth:`JSONPhysics.write_truth` (atomic).
"""

from __future__ import annotations

import math
import os
import socket
import struct
import threading
import time
from dataclasses import dataclass

import numpy as np

from sitl.model.params import HybridParams, RPM_TO_RAD_S, WindParams, default
from sitl.model.rigid import RigidBody, RigidParams, euler_from_quat
from sitl.model.wind import DrydenWind
from sitl.plant import Powertrain

__all__ = ["SERVO_MAGIC_16", "SERVO_MAGIC_32", "JSON_PORT", "parse_servo_packet", "servo_packet", "reply_line",
           "FrameState", "JSONPhysics", "TRUTH_COLUMNS", "setpoint_from_pwm", "generator_setpoint_from_pwm"]

SERVO_MAGIC_16 = 18458
SERVO_MAGIC_32 = 29569
JSON_PORT = 9002                        # + 10 × instance (ArduPilot's SITL_cmdline)
_HEAD = struct.Struct("<HHI")
_PWM16 = struct.Struct("<16H")
_PWM32 = struct.Struct("<32H")
WIND_PERIOD_S = 0.1                     # the plant's control period: one Dryden sample held over it
#: the battery setpoint servo (hybrid_battery_setpoint.lua defaults; hybrid.parm: SERVO10_FUNCTION 94)
SETPOINT_SERVO = 10
HBS_PWM_PASS, HBS_PWM_MIN, HBS_PWM_MAX = 1000.0, 1100.0, 1900.0
HBS_PWR_MIN, HBS_PWR_MAX = -2000.0, 2000.0
#: the generator setpoint servo (the same script: HBS_GSRV_FN 95 Script2, hybrid.parm SERVO11_FUNCTION 95; 0 W at
#: HBS_PWM_MIN .. HBS_GEN_MAX at HBS_PWM_MAX, HBS_PWM_PASS none)
GEN_SETPOINT_SERVO = 11
HBS_GEN_MAX = 4000.0


def parse_servo_packet(data: bytes) -> tuple[int, int, tuple[int, ...]]:
    """(frame_rate, frame_count, PWMs) of one servo datagram; ValueError for anything else."""
    if len(data) < _HEAD.size:
        raise ValueError(f"servo packet of {len(data)} bytes")
    magic, rate, count = _HEAD.unpack_from(data)
    if magic == SERVO_MAGIC_16 and len(data) == _HEAD.size + _PWM16.size:
        return rate, count, _PWM16.unpack_from(data, _HEAD.size)
    if magic == SERVO_MAGIC_32 and len(data) == _HEAD.size + _PWM32.size:
        return rate, count, _PWM32.unpack_from(data, _HEAD.size)
    raise ValueError(f"not a servo packet (magic {magic}, {len(data)} bytes)")


def servo_packet(frame_rate: int, frame_count: int, pwm) -> bytes:
    """The datagram ArduPilot sends (16 channels): for tests and the bench."""
    pwm = list(pwm) + [0] * (16 - len(pwm))
    return _HEAD.pack(SERVO_MAGIC_16, frame_rate, frame_count) + _PWM16.pack(*pwm[:16])


def reply_line(t_s, gyro, accel, pos, vel, quat, battery=None) -> bytes:
    """One compact JSON line (newline-terminated) in the form SIM_JSON parses."""
    s = ('{"timestamp":%.6f,"imu":{"gyro":[%.7g,%.7g,%.7g],"accel_body":[%.7g,%.7g,%.7g]},'
         '"position":[%.9g,%.9g,%.9g],"velocity":[%.7g,%.7g,%.7g],"quaternion":[%.9g,%.9g,%.9g,%.9g]'
         % (t_s, *gyro, *accel, *pos, *vel, *quat))
    if battery is not None:
        s += ',"battery":{"voltage":%.5g,"current":%.5g}' % battery
    return (s + "}\n").encode()


def _power_from_pwm(pwm_us: float, p_lo: float, p_hi: float) -> float | None:
    """The script's pulse width back to its power: HBS_PWM_MIN..MAX onto ``p_lo..p_hi`` (clamped); None below the
    middle of HBS_PWM_PASS and HBS_PWM_MIN (the passive / none width, or no output at all)."""
    if pwm_us < 0.5 * (HBS_PWM_PASS + HBS_PWM_MIN):
        return None
    u = (min(max(pwm_us, HBS_PWM_MIN), HBS_PWM_MAX) - HBS_PWM_MIN) / (HBS_PWM_MAX - HBS_PWM_MIN)
    return p_lo + u * (p_hi - p_lo)


def setpoint_from_pwm(pwm_us: float) -> float | None:
    """The battery power setpoint (W, > 0 discharge) of the script's servo output; None = passive."""
    return _power_from_pwm(pwm_us, HBS_PWR_MIN, HBS_PWR_MAX)


def generator_setpoint_from_pwm(pwm_us: float) -> float | None:
    """The generator power setpoint (W at the bus) of the script's second servo output; None = none (the battery
    setpoint rules)."""
    return _power_from_pwm(pwm_us, 0.0, HBS_GEN_MAX)


@dataclass(frozen=True)
class FrameState:
    """The plant after a frame (what a device sees): SI units, NED, battery current > 0 = discharging."""

    time_s: float
    pos_ned_m: tuple
    vel_ned_m_s: tuple
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    thrust_n: float
    mass_kg: float
    on_ground: bool
    load_power_w: float
    gen_power_w: float
    bus_voltage_v: float
    gen_current_a: float
    batt_voltage_v: float
    batt_current_a: float
    soc: float
    fuel_l: float
    fuel_used_l: float
    fuel_flow_l_h: float
    engine_rpm: float
    engine_on: bool
    throttle_pct: float
    batt_setpoint_w: float | None
    engine_mode: str


TRUTH_COLUMNS = ("time_s", "x_m", "y_m", "z_m", "vx_m_s", "vy_m_s", "vz_m_s", "roll_rad", "pitch_rad", "yaw_rad",
                 "thrust_n", "mass_kg", "load_power_w", "gen_power_w", "bus_voltage_v", "gen_current_a",
                 "batt_voltage_v", "batt_current_a", "batt_soc", "fuel_used_l", "fuel_flow_l_h", "engine_rpm",
                 "batt_setpoint_w")


class JSONPhysics:
    """The physics server (module docstring). ``frame(pwm, frame_rate, frame_count)`` is one lockstep frame and
    returns the reply; :meth:`serve` answers a UDP socket until stopped.

    Parameters
    ----------
    params : the plant's parameters (default :func:`sitl.model.params.default`).
    rigid : the rigid body's (:class:`sitl.model.rigid.RigidParams`).
    seed : the wind's seed; wind : the wind (default ``params.wind``).
    soc0, fuel_l0 : the battery's start SOC, the fuel in the tank (L; default full).
    yaw_rad : the heading the vehicle stands at on the ground.
    record_every_s : the truth record's period (simulated seconds).
    battery_every_s : the battery line's period (simulated seconds), once :attr:`battery_fd` is set (a file
        descriptor the lines are written to, non-blocking; :class:`sitl.ardupilot.ArduPilotSITL` sets it).
    battery_in_json : send ``battery`` {voltage, current} in the JSON reply too.
    """

    def __init__(self, params: HybridParams | None = None, rigid: RigidParams | None = None, seed: int = 0,
                 wind: WindParams | None = None, soc0: float = 0.8, fuel_l0: float | None = None,
                 yaw_rad: float = 0.0, record_every_s: float = 0.1, battery_every_s: float = 0.02,
                 battery_in_json: bool = True):
        self.params = default() if params is None else params
        p = self.params
        self.body = RigidBody(p.airframe, rigid, yaw_rad=yaw_rad)
        self.powertrain = Powertrain(p, soc0, fuel_l0)
        self.wind_params = p.wind if wind is None else wind
        self._wind = DrydenWind(self.wind_params, np.random.default_rng(seed))
        self.wind_ned = tuple(float(v) for v in self._wind.mean)
        self.payload_kg = p.airframe.payload_kg
        self.t = 0.0
        self._next_wind_t = 0.0
        self.frames = 0
        self.last_count: int | None = None
        self._last_reply = b""
        self.engine_mode = "run"
        self.governor_rpm: float | None = None
        self._setpoint_override = False
        self._setpoint_w: float | None = None
        self.batt_setpoint_w: float | None = None
        self.gen_setpoint_w: float | None = None
        self.devices: list = []
        self.record_every_s = float(record_every_s)
        self._next_record_t = 0.0
        self._rows: list[tuple] = []
        self.battery_every_s = float(battery_every_s)
        self.battery_in_json = bool(battery_in_json)
        self.battery_fd: int | None = None
        self._next_battery_t = 0.0
        self.battery_lines = 0
        self.bad_packets = 0
        self.resends = 0
        self.wall_s = 0.0                # wall time spent between the first and the last frame
        self._wall0: float | None = None
        self._sim0 = 0.0
        self._state = self._frame_state()
        self._state_frame = 0

    @property
    def state(self) -> FrameState:
        """The plant after the last frame."""
        if self._state_frame != self.frames:
            self._state, self._state_frame = self._frame_state(), self.frames
        return self._state

    # ------------------------------------------------------------------------------------------- the hooks
    def attach(self, device) -> None:
        """A device with ``on_frame(t_s, state: FrameState)``, called after every frame (e.g. a generator that
        talks to the firmware and calls :meth:`set_engine`)."""
        self.devices.append(device)

    def set_engine(self, mode: str, governor_rpm: float | None = None) -> None:
        """Engine ``"run"`` | ``"idle"`` | ``"stop"``, and the governor's speed setpoint (rpm; None = its
        schedule)."""
        if mode not in ("run", "idle", "stop"):
            raise ValueError(f"engine mode must be run, idle or stop, not {mode!r}")
        self.engine_mode = mode
        self.governor_rpm = None if governor_rpm is None else float(governor_rpm)

    def set_battery_setpoint(self, power_w: float | None) -> None:
        """Override the servo: the DC-DC battery power (W, > 0 discharge), None = passive bus."""
        self._setpoint_override = True
        self._setpoint_w = None if power_w is None else float(power_w)

    def battery_setpoint_from_servo(self) -> None:
        """Back to the Lua script's servo output (the default)."""
        self._setpoint_override = False

    @property
    def mass_kg(self) -> float:
        return self.params.airframe.dry_mass_kg + self.payload_kg + self.powertrain.fuel_kg

    # ---------------------------------------------------------------------------------------------- frames
    def frame(self, pwm, frame_rate: int, frame_count: int | None = None) -> bytes:
        """Advance one frame of ``1 / frame_rate`` s holding the servo outputs ``pwm`` (µs); the JSON reply. A
        repeated ``frame_count`` (ArduPilot resending after a lost reply) gets the last reply again, unstepped."""
        if frame_count is not None and frame_count == self.last_count and self._last_reply:
            self.resends += 1
            return self._last_reply
        self.last_count = frame_count
        h = 1.0 / float(frame_rate if frame_rate > 0 else 400)
        body, w = self.body, self.powertrain
        if self.t >= self._next_wind_t - 1e-9:
            vn, ve, vd = body.vel
            wn, we, wd = self.wind_ned
            air = math.sqrt((vn - wn) ** 2 + (ve - we) ** 2 + (vd - wd) ** 2)
            self.wind_ned = tuple(float(v) for v in self._wind.step(WIND_PERIOD_S, air, -body.pos[2]))
            self._next_wind_t += WIND_PERIOD_S
        if self._setpoint_override:
            sp = self._setpoint_w
        else:
            sp = setpoint_from_pwm(pwm[SETPOINT_SERVO - 1]) if len(pwm) >= SETPOINT_SERVO else None
        self.batt_setpoint_w = sp
        gen = None
        if sp is not None and not self._setpoint_override and len(pwm) >= GEN_SETPOINT_SERVO:
            gen = generator_setpoint_from_pwm(pwm[GEN_SETPOINT_SERVO - 1])
        self.gen_setpoint_w = gen
        body.step(pwm, h, self.mass_kg, self.wind_ned)
        out = w.step(body.electrical_power_w, h, sp, self.engine_mode, self.governor_rpm, gen)
        self.t += h
        self.frames += 1
        self._last_reply = reply_line(self.t, body.gyro_body, body.specific_force_body, body.pos, body.vel, body.q,
                                      (out.batt_voltage_v, out.batt_current_a) if self.battery_in_json else None)
        if self.battery_fd is not None and self.t >= self._next_battery_t - 1e-9:
            self._next_battery_t += self.battery_every_s
            self._send_battery(out)
        if self.devices or self.t >= self._next_record_t - 1e-9:
            s = self.state
            for d in self.devices:
                d.on_frame(self.t, s)
            if self.t >= self._next_record_t - 1e-9:
                self._record(s)
                self._next_record_t += self.record_every_s
        return self._last_reply

    def battery_line(self, out=None) -> bytes:
        """The scripting battery backend's line (module docstring) for the powertrain output ``out``."""
        out = self.powertrain.last if out is None else out
        w = self.powertrain
        return b"PB,%.4f,%.4f,%.2f,%.2f\n" % (out.batt_voltage_v, out.batt_current_a, 1000.0 * w.ah,
                                               100.0 * min(max(w.soc, 0.0), 1.0))

    def _send_battery(self, out) -> None:
        try:
            os.write(self.battery_fd, self.battery_line(out))
            self.battery_lines += 1
        except (BlockingIOError, InterruptedError):
            pass                  # the firmware is not reading (yet): the next line carries the news
        except OSError:
            self.battery_fd = None

    def _frame_state(self) -> FrameState:
        body, w = self.body, self.powertrain
        out = w.last
        fp = self.params.fuel
        roll, pitch, yaw = euler_from_quat(body.q)
        return FrameState(self.t, tuple(body.pos), tuple(body.vel), roll, pitch, yaw, body.thrust_n, self.mass_kg,
                          body.on_ground, out.load_power_w, out.gen_power_w, out.bus_voltage_v, out.gen_current_a,
                          out.batt_voltage_v, out.batt_current_a, w.soc, w.fuel_kg / fp.density_kg_l,
                          w.fuel_used_kg / fp.density_kg_l, out.fuel_power_w / fp.lhv_j_kg / fp.density_kg_l * 3600.0,
                          w.omega / RPM_TO_RAD_S, w.engine_on, w.throttle_pct, self.batt_setpoint_w,
                          self.engine_mode)

    def _record(self, s: FrameState) -> None:
        sp = float("nan") if s.batt_setpoint_w is None else s.batt_setpoint_w
        self._rows.append((s.time_s, *s.pos_ned_m, *s.vel_ned_m_s, s.roll_rad, s.pitch_rad, s.yaw_rad, s.thrust_n,
                           s.mass_kg, s.load_power_w, s.gen_power_w, s.bus_voltage_v, s.gen_current_a,
                           s.batt_voltage_v, s.batt_current_a, s.soc, s.fuel_used_l, s.fuel_flow_l_h, s.engine_rpm,
                           sp))

    def truth(self) -> np.ndarray:
        """The truth record so far, (rows, len(TRUTH_COLUMNS))."""
        return np.array(self._rows, float).reshape(-1, len(TRUTH_COLUMNS))

    def write_truth(self, path) -> None:
        """The truth record as CSV (header TRUTH_COLUMNS), written atomically."""
        from infra.files import replacing
        with replacing(path) as tmp:
            np.savetxt(tmp, self.truth(), delimiter=",", header=",".join(TRUTH_COLUMNS), comments="", fmt="%.9g")

    # -------------------------------------------------------------------------------------------- the wire
    def real_time_factor(self) -> float:
        """Simulated seconds per wall second between the first and the last frame served (NaN before two)."""
        return (self.t - self._sim0) / self.wall_s if self.wall_s > 0.0 else float("nan")

    def serve(self, sock: socket.socket, stop: threading.Event) -> None:
        """Answer ArduPilot's servo datagrams on ``sock`` until ``stop`` is set (checked every 0.2 s of silence)."""
        sock.settimeout(0.2)
        recv, send, parse, frame = sock.recvfrom, sock.sendto, parse_servo_packet, self.frame
        clock = time.perf_counter
        while not stop.is_set():
            try:
                data, addr = recv(256)
            except socket.timeout:
                continue
            except OSError:
                return
            try:
                rate, count, pwm = parse(data)
            except ValueError:
                self.bad_packets += 1
                continue
            if self._wall0 is None:
                self._wall0, self._sim0 = clock(), self.t
            reply = frame(pwm, rate, count)
            try:
                send(reply, addr)
            except OSError:
                return
            self.wall_s = clock() - self._wall0


def standing_yaw_rad(heading_deg: float) -> float:
    """ArduPilot's --home heading (deg) as a yaw, rad, wrapped to (−π, π]."""
    return math.remainder(math.radians(heading_deg), 2.0 * math.pi)

