"""The vehicle as the companion sees it: :class:`Telemetry`, the latest of every report in SI units and NED, and
:meth:`Telemetry.take`, which decodes one MAVLink message into it (the wire's scalings undone here and nowhere
else).

What is decoded: HEARTBEAT (mode by ArduCopter's numbers, :data:`infra.mavlink.commands.MODE_NAMES`; armed),
LOCAL_POSITION_NED, ATTITUDE, BATTERY_STATUS (id 0 the flight battery, id 2 the fuel: ArduPilot's BATT3 generator-fuel monitor in the Loweheiser
configuration, and our vehicle's),
GENERATOR_STATUS, EFI_STATUS and WIND. A LOCAL_POSITION_NED or ATTITUDE whose ``time_boot_ms`` is not newer than the
one held (a lossy or reordering link) is dropped and reported as :class:`Stale`, so that the link can count it and
tell a reboot (the clock going back by more than a little) from a late packet. Everything else about the link
(commands, missions, parameters, who sends) is :mod:`companion.link`'s.

GENERATOR_STATUS's currents mean different things on different vehicles (:data:`GENERATOR_FIELDS`, set from the
vehicle's ``GEN_TYPE`` by :func:`generator_fields_for`). MAVLink's definition and our vehicle: ``load_current`` the
load's, ``power_generated`` the generator's. ArduPilot's generator drivers put the generator's own output current
in ``load_current`` (RichenPower: its output current, ``power_generated`` NaN; the Intelligent Energy fuel cells:
their output current; Loweheiser: the unit's ``curr_gen``, and in ``power_generated`` its ``curr_rot`` times the
bus voltage, which is the load's power: docs/loweheiser.md). Read the MAVLink way on ArduCopter with a Loweheiser,
the "load" is the generator's power, and a policy setting the battery from the load feeds its own setpoint back
(measured: genset-plan's battery setpoint alternating by 40 W every 0.1-0.3 s on M1).
:meth:`Telemetry.take` decodes each convention into the same fields: :attr:`load_power_w` the load,
:attr:`gen_power_w` the generator.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from infra.mavlink.commands import MODE_NAMES

__all__ = ["Telemetry", "Stale", "TELEMETRY_MESSAGES", "GENERATOR_FIELDS", "generator_fields_for"]

UINT16_MAX = 65535                # "unknown" in BATTERY_STATUS voltages and GENERATOR_STATUS generator_speed
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_GENERATOR_STATUS_FLAG_OFF = 1
MAV_GENERATOR_STATUS_FLAG_GENERATING = 4
#: the message types :meth:`Telemetry.take` decodes
TELEMETRY_MESSAGES = frozenset({"HEARTBEAT", "LOCAL_POSITION_NED", "ATTITUDE", "BATTERY_STATUS", "GENERATOR_STATUS",
                                "EFI_STATUS", "WIND"})
#: how GENERATOR_STATUS fills its currents (module docstring): ``spec`` (MAVLink's definition, our vehicle),
#: ``output`` (load_current the generator's output current: ArduPilot's RichenPower and IE drivers), ``loweheiser``
#: (ArduPilot's Loweheiser driver: load_current the generator's current, power_generated the load's power)
GENERATOR_FIELDS = ("spec", "output", "loweheiser")
#: ArduPilot's GEN_TYPE values (AP_Generator.h) whose driver puts the generator's output current in load_current
_GEN_TYPE_OUTPUT = (1, 2, 3)            # IE 650/800, IE 2400, RichenPower
_GEN_TYPE_LOWEHEISER = 4


def generator_fields_for(gen_type) -> str:
    """The :data:`GENERATOR_FIELDS` convention of a vehicle whose ``GEN_TYPE`` parameter is ``gen_type`` (None: it
    has none). ArduPilot's Cortex driver (5) and our vehicle (6, no ArduPilot driver) report the MAVLink way."""
    if gen_type is None or not math.isfinite(float(gen_type)):
        return "spec"
    g = int(round(float(gen_type)))
    if g == _GEN_TYPE_LOWEHEISER:
        return "loweheiser"
    return "output" if g in _GEN_TYPE_OUTPUT else "spec"


@dataclass(frozen=True)
class Stale:
    """A LOCAL_POSITION_NED or ATTITUDE not newer than the one held, dropped by :meth:`Telemetry.take`.

    counter : the link counter it goes to (``stale_position``, ``duplicate_position``, ``stale_attitude``).
    message : the message type.
    time_boot_s, held_time_boot_s : its ``time_boot_ms`` and the held one's, s.
    """

    counter: str
    message: str
    time_boot_s: float
    held_time_boot_s: float


@dataclass
class Telemetry:
    """The latest of everything the vehicle reported, SI units, NED. NaN = not received yet.

    ``last_seen`` maps a message name to the wall time (``time.monotonic()``) it last arrived; ``counts`` to how many
    were taken (stale and duplicate LOCAL_POSITION_NED / ATTITUDE are not). The link stamps both for every message it
    takes (:meth:`stamp`), decoded here or not.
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
    batt_current_a: float = math.nan              # GENERATOR_STATUS battery_current (float) when given, else cA
    batt_consumed_ah: float = math.nan            # BATTERY_STATUS id 0 current_consumed, mAh on the wire
    batt_remaining: float = math.nan              # BATTERY_STATUS id 0 battery_remaining, 0..1 (1 % steps)
    soc: float = math.nan                         # the loop's estimate (coulomb counting), 0..1
    bus_voltage_v: float = math.nan               # GENERATOR_STATUS
    gen_power_w: float = math.nan
    load_current_a: float = math.nan              # the load's current (whatever field carries it: GENERATOR_FIELDS)
    gen_speed_rpm: float = math.nan
    gen_status_flags: int = 0
    batt_current_setpoint_a: float = math.nan
    engine_rpm: float = math.nan                  # EFI_STATUS
    fuel_used_l: float = math.nan                 # EFI_STATUS fuel_consumed, cm^3 on the wire
    fuel_flow_l_h: float = math.nan
    fuel_frac: float = math.nan                   # BATTERY_STATUS id 2 (the generator-fuel monitor, BAT[2])
    wind_ned_m_s: np.ndarray = field(default_factory=lambda: np.zeros(3))   # WIND if the vehicle sends it
    generator_fields: str = "spec"                # GENERATOR_FIELDS: how this vehicle's GENERATOR_STATUS reads
    _gen_batt_current: bool = field(default=False, repr=False)   # the last GENERATOR_STATUS gave the battery current
    last_seen: dict = field(default_factory=dict)
    counts: dict = field(default_factory=dict)

    @property
    def load_power_w(self) -> float:
        """Power the load draws from the bus, W."""
        return self.load_current_a * self.bus_voltage_v

    @property
    def batt_power_w(self) -> float:
        """Battery terminal power, W (> 0 discharging)."""
        return self.batt_voltage_v * self.batt_current_a

    @property
    def engine_on(self) -> bool:
        """Whether the generator reports itself running (its OFF flag clear)."""
        return not (self.gen_status_flags & MAV_GENERATOR_STATUS_FLAG_OFF)

    @property
    def generating(self) -> bool:
        """Whether the generator reports GENERATING: ArduPilot's Loweheiser driver in its RUN state (governed), its
        RichenPower driver in RUN, CHARGE or BALANCE; our vehicle with the engine running."""
        return bool(self.gen_status_flags & MAV_GENERATOR_STATUS_FLAG_GENERATING)

    def age_s(self, name: str, now: float | None = None) -> float:
        """Wall time since ``name`` last arrived, s; inf if it never did."""
        t = self.last_seen.get(name)
        return math.inf if t is None else (time.monotonic() if now is None else now) - t

    def stamp(self, name: str, now: float) -> None:
        """Record that a message ``name`` was taken at wall time ``now``."""
        self.last_seen[name] = now
        self.counts[name] = self.counts.get(name, 0) + 1

    def take(self, msg, component: int):
        """Decode ``msg`` (one of :data:`TELEMETRY_MESSAGES`) into this view.

        ``component``: the vehicle's component id; another component's HEARTBEAT (a camera, a gimbal) says nothing
        about the vehicle's mode. Returns the name to :meth:`stamp` it under (``BATTERY_STATUS0`` / ``1`` by battery
        id, else the message type), a :class:`Stale` for a dropped position or attitude, or None when the message is
        not about the vehicle.
        """
        t = msg.get_type()
        if t == "HEARTBEAT":
            if msg.get_srcComponent() != component:
                return None
            self.mode = MODE_NAMES.get(msg.custom_mode, str(msg.custom_mode))
            self.armed = bool(msg.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)
        elif t == "LOCAL_POSITION_NED":
            ts = msg.time_boot_ms * 1e-3
            if math.isfinite(self.time_boot_s) and ts <= self.time_boot_s:
                return Stale("stale_position" if ts < self.time_boot_s else "duplicate_position", t, ts,
                             self.time_boot_s)
            self.time_boot_s = ts
            self.pos_ned_m = np.array([msg.x, msg.y, msg.z], float)
            self.vel_ned_m_s = np.array([msg.vx, msg.vy, msg.vz], float)
        elif t == "ATTITUDE":
            ts = msg.time_boot_ms * 1e-3
            if math.isfinite(self.attitude_time_s) and ts <= self.attitude_time_s:
                return Stale("stale_attitude", t, ts, self.attitude_time_s)
            self.attitude_time_s = ts
            self.roll_rad, self.pitch_rad, self.yaw_rad = float(msg.roll), float(msg.pitch), float(msg.yaw)
        elif t == "BATTERY_STATUS":
            if msg.id == 0:
                cells = [v for v in msg.voltages if v != UINT16_MAX]
                self.batt_voltage_v = sum(cells) * 1e-3 if cells else math.nan
                # GENERATOR_STATUS's float current is the better one; the centiamperes while it gives none
                if not self._gen_batt_current and msg.current_battery != -1:
                    self.batt_current_a = msg.current_battery * 1e-2
                # -1 is "not provided"; any other negative count is real: a hybrid's generator charges the pack
                # past what it had drawn (ArduPilot's monitor counts down then, and the wire field is signed). Once a
                # count has come, -1 is that count passing -1 mAh (a monitor does not stop counting mid-flight): read
                # as unknown it froze the real-time SOC of a flight through ArduCopter at its start value
                if msg.current_consumed != -1 or math.isfinite(self.batt_consumed_ah):
                    self.batt_consumed_ah = msg.current_consumed * 1e-3
                self.batt_remaining = msg.battery_remaining * 1e-2 if msg.battery_remaining >= 0 else math.nan
            elif msg.id == 2:
                self.fuel_frac = msg.battery_remaining * 1e-2 if msg.battery_remaining >= 0 else math.nan
            return f"BATTERY_STATUS{msg.id}"
        elif t == "GENERATOR_STATUS":
            self.gen_status_flags = int(msg.status)
            self.gen_speed_rpm = float(msg.generator_speed) if msg.generator_speed != UINT16_MAX else math.nan
            self.bus_voltage_v = v = float(msg.bus_voltage)
            self._gen_batt_current = math.isfinite(msg.battery_current)
            if self._gen_batt_current:
                self.batt_current_a = float(msg.battery_current)
            if self.generator_fields == "loweheiser":
                self.gen_power_w = float(msg.load_current) * v
                self.load_current_a = float(msg.power_generated) / v if v > 1.0 else math.nan
            elif self.generator_fields == "output":
                # the load is the generator's output and what the battery adds (its terminal power: the passive
                # bus's; through a DC-DC the converter's loss on the battery's share is not in it)
                self.gen_power_w = float(msg.load_current) * v
                pb = self.batt_power_w
                self.load_current_a = (self.gen_power_w + (pb if math.isfinite(pb) else 0.0)) / v if v > 1.0 \
                    else math.nan
            else:
                self.load_current_a = float(msg.load_current)
                self.gen_power_w = float(msg.power_generated)
            self.batt_current_setpoint_a = float(msg.bat_current_setpoint)
        elif t == "EFI_STATUS":
            self.engine_rpm = float(msg.rpm)
            self.fuel_used_l = float(msg.fuel_consumed) * 1e-3
            self.fuel_flow_l_h = float(msg.fuel_flow) * 60e-3
        elif t == "WIND":
            # direction the wind comes FROM, deg; speed m/s; speed_z m/s (up positive in ArduPilot)
            d = math.radians(msg.direction)
            self.wind_ned_m_s = np.array([-msg.speed * math.cos(d), -msg.speed * math.sin(d), -msg.speed_z])
        else:
            raise ValueError(f"{t} is not a telemetry message")
        return t
