"""Our generator as a Loweheiser unit on a serial port: the device ArduPilot's own generator driver talks to.

ArduPilot drives a Loweheiser generator over MAVLink 2 on a serial port (``GEN_TYPE 4``, ``EFI_TYPE 4``,
``SERIALn_PROTOCOL 2``): the unit sends ``LOWEHEISER_GOV_EFI`` (generator and EFI telemetry), the driver
(``AP_Generator_Loweheiser``) sends it ``COMMAND_LONG(MAV_CMD_LOWEHEISER_SET_STATE)`` every update and expects a
``COMMAND_ACK`` back. :class:`LoweheiserDevice` is that unit with our plant behind it: each frame of the plant's clock
(:meth:`LoweheiserDevice.on_frame`) it reads the commands waiting on the port, hands them to the plant as an engine
mode (``"run"`` / ``"idle"`` / ``"stop"``), acknowledges them, and, when due, sends the plant's numbers.

What it does, and where each choice comes from (ArduPilot's ``libraries/SITL/SIM_Loweheiser.cpp`` and ``.h``, the
simulated unit the firmware ships; ``libraries/AP_Generator/AP_Generator_Loweheiser.cpp``, the driver; the message
and command definitions in MAVLink's ``loweheiser.xml``; docs/loweheiser.md has the table):

- ids system 17, component 18 (SIM_Loweheiser.h); the driver locks onto the first sender of LOWEHEISER_GOV_EFI.
- LOWEHEISER_GOV_EFI every 0.2 s of plant time (SIM_Loweheiser ``update_send``), a HEARTBEAT every 1 s (the
  simulated unit sends one every 0.1 s; the driver needs none: it keeps the channel its first GOV_EFI came on).
- ``MAV_CMD_LOWEHEISER_SET_STATE``: param2 the engine/EFI power (0 off, 1 on), param3 the governor (0 manual
  throttle, 1 governed), param4 the manual throttle %, param5 the electric starter. On our plant: EFI off → ``stop``;
  EFI on and governed → ``run`` (the plant's own speed schedule); EFI on, manual throttle → a speed setpoint of
  throttle % of the engine's rated speed, as the simulated unit maps 0..100 % to 0..8000 rpm (``update_send``),
  which is ``idle`` at or below the plant's idle speed (the driver's own idle, warm-up and start throttles,
  ``GEN_IDLE_TH`` / ``GEN_IDLE_TH_H``, all land there) and ``run`` at that speed above it (a manual throttle channel,
  ``RCn_OPTION 212``). The starter flag is recorded, not obeyed: the plant's restart (cranking energy from the bus, a
  lump of fuel: ``sitl.model.params.EngineParams``) stands for it, and happens when ``run``/``idle`` meets a stopped
  engine. Acknowledged with MAV_RESULT_ACCEPTED (the driver's EFI is unhealthy without good acks); a state
  other than 0/1 is acknowledged MAV_RESULT_DENIED and changes nothing (the simulated unit aborts on one).
- While the EFI is off (param2 0) the EFI fields are NaN, as the real unit's are (its EFI is unpowered; the driver's
  comments and SIM_Loweheiser), except the engine speed, which is the plant's (a stopped engine coasts down).

The plant's numbers in the message (:class:`GensetTruth`, from :class:`sitl.plant.PlantState`): ``volt_batt`` the bus
voltage, ``curr_batt`` the flight battery's current (> 0 discharging; the simulated unit sends −0.3 A for a
charging battery, the same sign), ``curr_gen`` the generator's current, ``curr_rot`` the load current (load power /
bus voltage: the definition's "sum of curr_gen and curr_batt" on a passive bus), ``throttle`` and ``efi_tps`` the
plant's throttle (engine torque over its wide-open-throttle torque), ``efi_rpm`` the engine speed, ``efi_fuel_flow``
l/h, ``efi_fuel_consumed`` litres burnt, ``fuel_level`` litres left. Constants, with their reasons: ``efi_batt``
12.5 V (the EFI supply; the driver's health window is 11-13.5 V, the simulated unit sends 12.5); the cylinder-head
temperature ``efi_clt`` 85 °C while the EFI is on (the plant has no thermal state and its engine starts warm; 85 °C
is above GEN_RUN_TEMP and below GEN_IDLE_TEMP of ``ardupilot/params/plant_loweheiser.parm``, so the driver's
warm-up / cool-down holds never delay a command: the companion's decisions reach the engine as the plant models
them); NaN for what is not modelled (injector pulse width, manifold pressure and temperature, exhaust, rectifier
and generator temperatures), as the simulated unit sends; ``runtime`` / ``until_maintenance`` "unknown" (the
maximum values: the driver then uses its own counters).

Pacing: :meth:`LoweheiserDevice.on_frame` takes the plant's time; nothing here reads the wall clock, so in a
lockstep run the frames are the clock and the same frames give the same bytes.
"""

from __future__ import annotations

import math
import os
import tty
from dataclasses import dataclass
from typing import Protocol

os.environ.setdefault("MAVLINK20", "1")

__all__ = ["GensetTruth", "GensetCommand", "GensetPlant", "PlantGenset", "LoweheiserDevice", "open_pty",
           "SYSTEM_ID", "COMPONENT_ID", "GOV_EFI_PERIOD_S", "HEARTBEAT_PERIOD_S", "EFI_SUPPLY_V", "COOLANT_C"]

#: the simulated unit's ids (SIM_Loweheiser.h: system_id 17, component_id 18)
SYSTEM_ID = 17
COMPONENT_ID = 18
#: LOWEHEISER_GOV_EFI period, s of plant time (SIM_Loweheiser.cpp update_send: every 200 ms)
GOV_EFI_PERIOD_S = 0.2
HEARTBEAT_PERIOD_S = 1.0
#: the port is read for commands every this much plant time (the driver commands at its 10 Hz update; at the JSON
#: backend's 1200 frames/s a read per frame would be a system call per frame for nothing)
READ_PERIOD_S = 0.01
#: EFI supply voltage, V: inside the driver's health window 11..13.5 V (LOWEHEISER_EFI_VOLT_MIN/MAX)
EFI_SUPPLY_V = 12.5
#: cylinder-head temperature while the EFI is on, degC: between GEN_RUN_TEMP 60 and GEN_IDLE_TEMP 110 of our .parm
COOLANT_C = 85.0
EFI_INDEX = 1
MAV_CMD_LOWEHEISER_SET_STATE = 10151
_MAV_RESULT_ACCEPTED = 0
_MAV_RESULT_DENIED = 2
_UINT32_MAX = 0xFFFFFFFF
_INT32_MAX = 0x7FFFFFFF
_NAN = float("nan")
_EPS_S = 1e-9          # frame times are sums of 1/rate: a due time is reached within rounding


@dataclass(frozen=True)
class GensetTruth:
    """The plant's generator-side numbers at one instant (SI; currents > 0 out of the source)."""

    time_s: float
    engine_rpm: float
    engine_on: bool
    bus_voltage_v: float
    gen_current_a: float
    batt_current_a: float          # flight battery, > 0 discharging
    load_current_a: float
    throttle_pct: float
    fuel_flow_l_h: float
    fuel_l: float
    fuel_used_l: float

    @classmethod
    def from_plant_state(cls, s) -> "GensetTruth":
        """From a :class:`sitl.plant.PlantState` (the load current is its load power over its bus voltage)."""
        v = float(s.bus_voltage_v)
        load_a = float(s.load_power_w) / v if v > 0.0 else 0.0
        return cls(time_s=float(s.time_s), engine_rpm=float(s.engine_rpm), engine_on=bool(s.engine_on),
                   bus_voltage_v=v, gen_current_a=float(s.gen_current_a), batt_current_a=float(s.batt_current_a),
                   load_current_a=load_a, throttle_pct=float(s.throttle_pct), fuel_flow_l_h=float(s.fuel_flow_l_h),
                   fuel_l=float(s.fuel_l), fuel_used_l=float(s.fuel_used_l))


@dataclass(frozen=True)
class GensetCommand:
    """One MAV_CMD_LOWEHEISER_SET_STATE as received, and what it means for the plant."""

    time_s: float                  # plant time it arrived
    efi_on: bool                   # param2
    governed: bool                 # param3
    throttle_pct: float            # param4 (manual throttle)
    starter: bool                  # param5
    engine: str                    # "run" | "idle" | "stop": sitl.plant.Command.engine
    governor_rpm: float | None = None


class GensetPlant(Protocol):
    """What the device needs of the plant: its truth now, and a place to put the engine command."""

    def truth(self) -> GensetTruth: ...

    def command_engine(self, engine: str, governor_rpm: float | None) -> None: ...


class PlantGenset:
    """Binds the device to a :class:`sitl.plant.Plant` and the :class:`sitl.plant.Command` its stepper holds: the
    truth is ``plant.state``; a command sets ``command.engine`` and ``command.governor_rpm`` (the next step obeys)."""

    def __init__(self, plant, command):
        self.plant = plant
        self.command = command

    @property
    def params(self):
        return self.plant.params

    def truth(self) -> GensetTruth:
        return GensetTruth.from_plant_state(self.plant.state)

    def command_engine(self, engine: str, governor_rpm: float | None) -> None:
        self.command.engine = engine
        self.command.governor_rpm = governor_rpm


def open_pty() -> tuple[int, str]:
    """A raw pseudo-terminal pair: (the master's fd for the device, non-blocking; the slave's path for the firmware's
    ``--serialN uart:PATH:BAUD``). The slave end is opened once and closed again so the path exists until the
    firmware opens it; the caller closes the master."""
    master, slave = os.openpty()
    tty.setraw(master)
    tty.setraw(slave)
    os.set_blocking(master, False)
    path = os.ttyname(slave)
    os.close(slave)
    return master, path


def _f32(x: float) -> float:
    """x as the float32 the wire carries (NaN stays NaN)."""
    import struct
    return struct.unpack("<f", struct.pack("<f", x))[0]


@dataclass
class _Counters:
    frames_sent: int = 0
    gov_efi_sent: int = 0
    heartbeats_sent: int = 0
    write_dropped: int = 0
    commands: int = 0
    commands_denied: int = 0
    not_for_us: int = 0
    bad_data: int = 0


class LoweheiserDevice:
    """The Loweheiser unit with our plant behind it (module docstring).

    Parameters
    ----------
    fd_or_path : an open file descriptor (e.g. the master of :func:`open_pty`; the device does not close it) or the
        path of a serial device / terminal, opened by :meth:`open` (or the first :meth:`on_frame`), closed by
        :meth:`close`.
    plant_source : where the truth comes from and the engine command goes: a :class:`GensetPlant` (``truth()``,
        ``command_engine(mode, rpm)``; e.g. :class:`PlantGenset`), or anything with a ``state`` (a
        :class:`sitl.plant.PlantState`-like record) and ``set_engine(mode, rpm)``, as
        :class:`sitl.json_physics.JSONPhysics` has (attach the device to it: it calls :meth:`on_frame` every frame
        with its state); or None when every :meth:`on_frame` is given the state and the commands are only read
        back from :attr:`last_command`.
    system_id, component_id : the unit's MAVLink ids.
    keep_history : keep every sent GOV_EFI (as decoded floats) and every command in :attr:`sent` / :attr:`received`.
    engine_params : the engine's :class:`sitl.model.params.EngineParams` (rated and idle speed for a manual
        throttle); default the source's ``params.engine``, else the default plant's.
    """

    def __init__(self, fd_or_path, plant_source: GensetPlant | None = None, system_id: int = SYSTEM_ID,
                 component_id: int = COMPONENT_ID, keep_history: bool = True, engine_params=None):
        self._target = fd_or_path
        self.source = plant_source
        self.system_id, self.component_id = int(system_id), int(component_id)
        self.keep_history = bool(keep_history)
        if engine_params is None:
            params = getattr(plant_source, "params", None)
            if params is None:
                from sitl.model.params import default
                params = default()
            engine_params = params.engine
        self.rated_rpm = float(engine_params.rated_rpm)
        self.idle_rpm = float(engine_params.idle_rpm)
        self.fd: int | None = fd_or_path if isinstance(fd_or_path, int) else None
        self._owns_fd = False
        self._mav = None
        self._mod = None
        self.next_gov_efi_s: float | None = None
        self.next_read_s: float | None = None
        self.next_heartbeat_s: float | None = None
        self.efi_on = True                       # until told otherwise: the plant starts with its engine running
        self.last_command: GensetCommand | None = None
        self.sent: list[dict] = []
        self.received: list[GensetCommand] = []
        self.counters = _Counters()

    # --------------------------------------------------------------------------------------------- the port
    def open(self) -> "LoweheiserDevice":
        """Open the port (a path given to the constructor) and the MAVLink codec; idempotent."""
        if self._mav is None:
            from infra.mavlink import dialect
            self._mod = dialect.load()
            self._mav = self._mod.MAVLink(None, srcSystem=self.system_id, srcComponent=self.component_id)
            self._mav.robust_parsing = True
        if self.fd is None:
            fd = os.open(os.fspath(self._target), os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
            try:
                tty.setraw(fd)
            except Exception:                    # not a terminal (a FIFO, a socket pair): raw bytes anyway
                pass
            self.fd, self._owns_fd = fd, True
        return self

    def close(self) -> None:
        if self._owns_fd and self.fd is not None:
            try:
                os.close(self.fd)
            except OSError:
                pass
            self.fd = None
            self._owns_fd = False

    def __enter__(self):
        return self.open()

    def __exit__(self, *exc):
        self.close()

    def _write(self, msg) -> None:
        buf = msg.pack(self._mav)
        try:
            n = os.write(self.fd, buf)
            if n != len(buf):
                self.counters.write_dropped += 1
            else:
                self.counters.frames_sent += 1
        except (BlockingIOError, InterruptedError, OSError):
            # the firmware is not reading (not started yet, or stopped): a unit on a wire would lose it too
            self.counters.write_dropped += 1

    def _read(self) -> list:
        out = []
        while True:
            try:
                data = os.read(self.fd, 4096)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:                      # EIO: nobody holds the terminal's other end (yet)
                break
            if not data:
                break
            for m in self._mav.parse_buffer(data) or []:
                if m.get_type() == "BAD_DATA":
                    self.counters.bad_data += 1
                else:
                    out.append(m)
        return out

    # ------------------------------------------------------------------------------------------ each frame
    def on_frame(self, t_s: float, plant_state=None) -> GensetCommand | None:
        """One frame of the plant's clock at ``t_s`` (s): obey the commands waiting on the port, then send what is due
        (GOV_EFI every :data:`GOV_EFI_PERIOD_S`, HEARTBEAT every :data:`HEARTBEAT_PERIOD_S`) from ``plant_state``
        (a :class:`sitl.plant.PlantState` or :class:`GensetTruth`; default the source's truth). The port is read
        every :data:`READ_PERIOD_S`. Returns the latest command (None before the first)."""
        self.open()
        t_s = float(t_s)
        if self.next_read_s is None or t_s >= self.next_read_s - _EPS_S:
            for m in self._read():
                self._handle(t_s, m)
            self.next_read_s = _next(self.next_read_s, t_s, READ_PERIOD_S)
        if self.next_heartbeat_s is None or t_s >= self.next_heartbeat_s - _EPS_S:
            self._write(self._mav.heartbeat_encode(self._mod.MAV_TYPE_GCS, self._mod.MAV_AUTOPILOT_INVALID, 0, 0, 0))
            self.counters.heartbeats_sent += 1
            self.next_heartbeat_s = _next(self.next_heartbeat_s, t_s, HEARTBEAT_PERIOD_S)
        if self.next_gov_efi_s is None or t_s >= self.next_gov_efi_s - _EPS_S:
            truth = self._truth(plant_state)
            if truth is not None:
                self._send_gov_efi(t_s, truth)
            self.next_gov_efi_s = _next(self.next_gov_efi_s, t_s, GOV_EFI_PERIOD_S)
        return self.last_command

    poll = on_frame

    def _truth(self, plant_state) -> GensetTruth | None:
        if plant_state is None:
            src = self.source
            if src is None:
                return None
            if hasattr(src, "truth"):
                return src.truth()
            plant_state = src.state
        if isinstance(plant_state, GensetTruth):
            return plant_state
        return GensetTruth.from_plant_state(plant_state)

    def gov_efi_fields(self, truth: GensetTruth) -> dict:
        """The LOWEHEISER_GOV_EFI fields (wire names, SI as the message defines them) for ``truth``."""
        on = self.efi_on
        return dict(
            volt_batt=truth.bus_voltage_v, curr_batt=truth.batt_current_a, curr_gen=truth.gen_current_a,
            curr_rot=truth.load_current_a, fuel_level=truth.fuel_l, throttle=truth.throttle_pct,
            runtime=_UINT32_MAX, until_maintenance=_INT32_MAX, rectifier_temp=_NAN, generator_temp=_NAN,
            efi_batt=EFI_SUPPLY_V if on else _NAN, efi_rpm=truth.engine_rpm, efi_pw=_NAN,
            efi_fuel_flow=truth.fuel_flow_l_h if on else _NAN, efi_fuel_consumed=truth.fuel_used_l if on else _NAN,
            efi_baro=_NAN, efi_mat=_NAN, efi_clt=COOLANT_C if on else _NAN,
            efi_tps=truth.throttle_pct if on else _NAN, efi_exhaust_gas_temperature=_NAN, efi_index=EFI_INDEX,
            generator_status=0, efi_status=0)

    def _send_gov_efi(self, t_s: float, truth: GensetTruth) -> None:
        f = self.gov_efi_fields(truth)
        self._write(self._mav.loweheiser_gov_efi_encode(**f))
        self.counters.gov_efi_sent += 1
        if self.keep_history:
            rec = {k: (_f32(v) if isinstance(v, float) else v) for k, v in f.items()}
            rec["time_s"] = t_s
            self.sent.append(rec)

    def _handle(self, t_s: float, m) -> None:
        if m.get_type() != "COMMAND_LONG":
            return
        if m.target_system != self.system_id or m.target_component != self.component_id:
            self.counters.not_for_us += 1
            return
        if m.command != MAV_CMD_LOWEHEISER_SET_STATE:
            return                                     # as the simulated unit: other commands are not answered
        p2, p3, p5 = (m.param2, m.param3, m.param5)
        ok = all(_is_flag(p) for p in (p2, p3, p5)) and math.isfinite(m.param4)
        result = _MAV_RESULT_ACCEPTED if ok else _MAV_RESULT_DENIED
        self._write(self._mav.command_ack_encode(MAV_CMD_LOWEHEISER_SET_STATE, result, 0, 0,
                                                 m.get_srcSystem(), m.get_srcComponent()))
        if not ok:
            self.counters.commands_denied += 1
            return
        self.counters.commands += 1
        efi_on, governed, starter = int(p2) == 1, int(p3) == 1, int(p5) == 1
        throttle = float(m.param4)
        engine, rpm = self.engine_mode(efi_on, governed, throttle)
        cmd = GensetCommand(time_s=t_s, efi_on=efi_on, governed=governed, throttle_pct=throttle,
                            starter=starter, engine=engine, governor_rpm=rpm)
        self.efi_on = efi_on
        if self.keep_history and (self.last_command is None or _changed(self.last_command, cmd)):
            self.received.append(cmd)
        self.last_command = cmd
        src = self.source
        if src is not None:
            if hasattr(src, "command_engine"):
                src.command_engine(cmd.engine, cmd.governor_rpm)
            else:
                src.set_engine(cmd.engine, cmd.governor_rpm)


    def engine_mode(self, efi_on: bool, governed: bool, throttle_pct: float) -> tuple[str, float | None]:
        """The plant's engine mode and speed setpoint (rpm, None = its schedule) for one SET_STATE (module
        docstring): manual throttle is a speed of throttle % of the rated speed, idle at or below idle speed."""
        if not efi_on:
            return "stop", None
        if governed:
            return "run", None
        rpm = min(max(throttle_pct, 0.0), 100.0) / 100.0 * self.rated_rpm
        if rpm <= self.idle_rpm:
            return "idle", None
        return "run", rpm


def _is_flag(x: float) -> bool:
    return x == 0.0 or x == 1.0


def _changed(a: GensetCommand, b: GensetCommand) -> bool:
    return (a.efi_on, a.governed, a.throttle_pct, a.starter) != (b.efi_on, b.governed, b.throttle_pct, b.starter)


def _next(prev: float | None, t_s: float, period_s: float) -> float:
    """The next due time: one period after the last due time, or after now when the clock jumped past it."""
    if prev is None or t_s - prev >= period_s - _EPS_S:
        return t_s + period_s
    return prev + period_s
