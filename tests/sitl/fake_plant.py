"""A stand-in with the API of ``sitl.plant.Plant``: a point mass with a first-order battery and fuel tank.

Only for the vehicle and MAVLink tests, which need a plant that does what it is told and nothing surprising: the
acceleration command is followed with a first-order lag (time constant ``tau_s``), the ground stops descent, the
bus load is hover power plus a term in the acceleration, and the generator covers what the battery setpoint leaves.
"""

from __future__ import annotations

import math

import numpy as np

from sitl.model.constants import GRAVITY_M_S2
from sitl.plant import Command, PlantState  # noqa: F401  (the same API as the real plant)


class Plant:
    """Point mass, 20 kg, 12 s 4 Ah battery at 48 V nominal, 5 l tank, 0.5 l/kWh generator."""

    mass_kg = 20.0
    hover_power_w = 3000.0
    capacity_ah = 16.0
    tau_s = 0.05
    gen_max_w = 5000.0
    l_per_wh = 0.5e-3

    def __init__(self, params=None, seed=0, wind=None, soc0=0.8, fuel_l0=None):
        self.last_command: Command | None = None
        self.commands = 0
        self._t = 0.0
        self._p = np.zeros(3)
        self._v = np.zeros(3)
        self._a = np.zeros(3)
        self._yaw = 0.0
        self._soc = soc0
        self._ah = 0.0
        self._fuel = 5.0 if fuel_l0 is None else float(fuel_l0)
        self._fuel_used = 0.0
        self._state = self._make(0.0, 0.0, 0.0, 0.0, False, True)

    @property
    def state(self) -> PlantState:
        return self._state

    def step(self, cmd: Command, dt_s: float) -> PlantState:
        self.last_command = cmd
        self.commands += 1
        a_cmd = np.nan_to_num(np.asarray(cmd.accel_ned_m_s2, float))
        self._a += (a_cmd - self._a) * min(1.0, dt_s / self.tau_s)
        self._v += self._a * dt_s
        self._p += self._v * dt_s
        on_ground = bool(self._p[2] >= 0.0)
        if on_ground:  # the ground stops descent and, with skids, sliding
            self._p[2] = 0.0
            self._v[:] = 0.0
            self._a[:] = np.minimum(self._a, 0.0) * np.array([0.0, 0.0, 1.0])
        self._yaw = float(cmd.yaw_rad)
        self._t += dt_s
        flying = not on_ground or a_cmd[2] < 0
        load = self.hover_power_w * (1.0 + 0.1 * float(np.linalg.norm(self._a))) if flying else 50.0
        engine_on = cmd.engine != "stop" and self._fuel > 0
        if cmd.batt_power_setpoint_w is None or not math.isfinite(cmd.batt_power_setpoint_w):
            batt = 0.3 * load
        else:
            batt = float(cmd.batt_power_setpoint_w)
        gen = min(max(load - batt, 0.0), self.gen_max_w if engine_on and cmd.engine == "run" else 0.0)
        batt = load - gen
        volt = 44.0 + 6.0 * self._soc
        amps = batt / volt
        self._ah += amps * dt_s / 3600.0
        self._soc = min(1.0, max(0.0, self._soc - amps * dt_s / 3600.0 / self.capacity_ah))
        flow_l_s = gen * self.l_per_wh / 3600.0
        self._fuel = max(0.0, self._fuel - flow_l_s * dt_s)
        self._fuel_used += flow_l_s * dt_s
        self._state = self._make(load, gen, batt, flow_l_s * 3600.0, engine_on, on_ground)
        return self._state

    def _make(self, load, gen, batt, flow_l_h, engine_on, on_ground) -> PlantState:
        volt = 44.0 + 6.0 * self._soc
        g = GRAVITY_M_S2
        fx, fy, fz = self._a[0], self._a[1], self._a[2] - g
        c, s = math.cos(self._yaw), math.sin(self._yaw)
        fwd, right = c * fx + s * fy, -s * fx + c * fy
        return PlantState(
            time_s=self._t, pos_ned_m=self._p.copy(), vel_ned_m_s=self._v.copy(), accel_ned_m_s2=self._a.copy(),
            roll_rad=math.atan2(right, -fz), pitch_rad=math.atan2(-fwd, -fz), yaw_rad=self._yaw,
            thrust_n=self.mass_kg * math.sqrt(fx * fx + fy * fy + fz * fz), mass_kg=self.mass_kg,
            on_ground=bool(on_ground), load_power_w=load, gen_power_w=gen, batt_power_w=batt, bus_voltage_v=volt,
            batt_voltage_v=volt, batt_current_a=batt / volt, gen_current_a=gen / volt, soc=self._soc,
            batt_consumed_ah=self._ah, engine_rpm=6000.0 if engine_on else 0.0, engine_on=engine_on,
            throttle_pct=100.0 * gen / self.gen_max_w, fuel_l=self._fuel, fuel_used_l=self._fuel_used,
            fuel_flow_l_h=flow_l_h, fuel_capacity_l=5.0, wind_ned_m_s=np.zeros(3), payload_kg=0.0)
