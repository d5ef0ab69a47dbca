"""What every dispatch policy shares: :class:`Observation` (what a policy sees each period), :class:`DispatchPolicy`
(the interface and its helpers over the mission-plan forecast) and the pack and governor arithmetic the policies and
the companion's limits use (:func:`soc_limits_w`, :func:`governor_rpm_for`, :func:`soc_on_plan`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion import optimal as opt
from sitl.model import powertrain as pt
from sitl.model.params import HybridParams, RPM_TO_RAD_S

__all__ = ["Observation", "DispatchPolicy", "soc_on_plan", "soc_limits_w", "governor_rpm_for"]


@dataclass(frozen=True)
class Observation:
    """What a dispatch policy sees each control period (all from the vehicle's own telemetry)."""

    t_s: float
    dt_s: float
    load_w: float           # bus load, mean over the last period
    gen_w: float
    batt_w: float           # battery terminal power, > 0 discharging
    soc: float
    batt_voltage_v: float
    bus_voltage_v: float
    engine_rpm: float
    engine_on: bool
    fuel_kg: float
    mass_kg: float


class DispatchPolicy:
    """Base: a policy is reset once per mission with the plant parameters and the mission-plan forecast."""

    name = "base"
    active = True            # False: the passive bus (dispatch returns None)
    #: False when the engine keeps its own governor's schedule whatever the policy asks (``companion run`` over a
    #: link that carries run / idle / stop only: ArduPilot's generator aux function); a policy that plans the speed
    #: then plans without it (genset-plan)
    speed_commanded = True

    def reset(self, params: HybridParams, soc0: float, forecast_w: np.ndarray | None = None,
              forecast_dt_s: float = 1.0, duration_s: float | None = None) -> None:
        self.params = params
        self.soc0 = float(soc0)
        self.forecast_w = None if forecast_w is None else np.asarray(forecast_w, float)
        self.forecast_dt_s = float(forecast_dt_s)
        self.duration_s = duration_s
        self.bat = opt.planning_battery(params, soc0, None)
        self.fuel_curve = opt.fuel_power_curve(params)

    def dispatch(self, obs: Observation) -> float | None:
        raise NotImplementedError

    def engine_command(self, obs: Observation) -> tuple[str, float | None]:
        return "run", None

    def generator_setpoint(self, obs: Observation) -> float | None:
        """The generator power (W) the DC-DC regulates to this period, the battery taking the rest of the load at
        every sub-step (:attr:`sitl.plant.Command.gen_power_setpoint_w`), or None: the battery follows
        :meth:`dispatch`'s setpoint. ``companion run`` sends both (the generator's as NAMED_VALUE_FLOAT
        ``HBS_GEN``); a vehicle without a generator setpoint input flies :meth:`dispatch`'s."""
        return None

    # helpers -----------------------------------------------------------------------------------------------
    def forecast_rest(self, t_s: float) -> tuple[np.ndarray, int]:
        """The forecast from the step holding ``t_s`` to the mission's end, and that step's index."""
        f, dt = self.forecast_w, self.forecast_dt_s
        k0 = int(t_s / dt)
        end = f.size if self.duration_s is None else min(f.size, int(math.ceil(self.duration_s / dt)))
        return f[k0:end], k0

    def pack_overloaded(self, obs) -> bool:
        """With the engine stopped, can the pack no longer carry the load? Beyond 0.9 of its continuous rating for
        2 s, or beyond 0.9 of its burst rating (burst_discharge_c, CAM §3.4) at once: a gust is ridden through."""
        bp = self.params.battery
        _, dis_max = soc_limits_w(obs.soc, self.params)
        eta = self.params.bus.converter_eff
        self.over_s = self.over_s + obs.dt_s if obs.load_w > 0.9 * dis_max * eta else 0.0
        burst_w = 0.9 * bp.burst_discharge_c * bp.capacity_ah * obs.batt_voltage_v * eta
        return self.over_s > 2.0 or obs.load_w > burst_w

    def forecast_at(self, t_s: float) -> float:
        f = self.forecast_w
        if f is None or f.size == 0:
            return float("nan")
        k = int(min(max(t_s / self.forecast_dt_s, 0), f.size - 1))
        return float(f[k])


def soc_on_plan(soc_plan: np.ndarray, t_s: float, dt_s: float, t0_s: float = 0.0) -> float:
    """A plan's SOC (given at step boundaries) at ``t_s``, linear inside the step."""
    x = (t_s - t0_s) / dt_s
    k = int(min(max(math.floor(x), 0), soc_plan.size - 2))
    w = min(max(x - k, 0.0), 1.0)
    return float(soc_plan[k] + w * (soc_plan[k + 1] - soc_plan[k]))


def soc_limits_w(soc: float, params: HybridParams) -> tuple[float, float]:
    """(max charge, max discharge) battery terminal power at ``soc``, W, both ≥ 0 (as the converter clamps them)."""
    e = pt.ocv_v(soc, params.battery)
    return (-pt.clamp_battery_power_w(-1e9, soc, e, params.battery), pt.clamp_battery_power_w(1e9, soc, e,
                                                                                             params.battery))


def governor_rpm_for(p_gen_w: float, reserve_w: float, params: HybridParams) -> float | None:
    """Generator operating point as a decision: the lowest governed speed that makes ``p_gen_w`` at the schedule's
    torque *and* can add ``reserve_w`` at wide-open throttle, rpm; ``None`` on a fixed-speed genset (nothing to
    choose). The plant's own schedule is the zero-reserve case."""
    ep, gp = params.engine, params.generator
    if ep.speed_mode == "fixed":
        return None
    p_mech = max(p_gen_w, 0.0) + gp.no_load_loss_w
    w = pt.speed_schedule_rad_s(p_mech, ep)
    if reserve_w > 0.0:
        w = max(w, (p_mech + reserve_w) / ep.wot_torque_nm)
    return min(w, ep.rated_rad_s) / RPM_TO_RAD_S
