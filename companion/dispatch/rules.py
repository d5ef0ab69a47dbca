"""The dispatch policies that follow a rule each period, without a plan or a price: ``passive`` (B0),
``gen-only`` (B1) and ``decentralized`` (D2, the aggregator's support request); and ``excitation``, the battery of
an identification flight.
"""

from __future__ import annotations

import math

import numpy as np

from companion.dispatch.base import DispatchPolicy, governor_rpm_for, soc_limits_w

__all__ = ["Passive", "GenOnly", "Decentralized", "Excitation"]


class Passive(DispatchPolicy):
    name = "passive"
    active = False

    def dispatch(self, obs):
        return None


class GenOnly(DispatchPolicy):
    """B1: the battery idles; on a variable-speed genset the governor keeps ``1.1 ×`` the 99th-percentile 1-s load
    rise of the forecast as a torque reserve (LIMITS "Engine and generator")."""

    name = "gen-only"

    def reset(self, params, soc0, forecast_w=None, forecast_dt_s=1.0, duration_s=None):
        super().reset(params, soc0, forecast_w, forecast_dt_s, duration_s)
        self.reserve_w = 0.0
        if forecast_w is not None and len(forecast_w) > 2:
            rises = np.diff(np.asarray(forecast_w, float)) / forecast_dt_s
            self.reserve_w = 1.1 * max(0.0, float(np.percentile(rises, 99)))

    def dispatch(self, obs):
        return 0.0

    def engine_command(self, obs):
        return "run", governor_rpm_for(obs.load_w, self.reserve_w, self.params)


class Decentralized(DispatchPolicy):
    """CAM §5.4 as an online rule: the generator's smooth reference and the support request it publishes; the
    battery grants the request within its limits (the battery LP's unique solution when energy suffices)."""

    name = "decentralized"

    def __init__(self, tau_s: float = 20.0, k_soc_w: float = 3000.0, ramp_w_s: float = 300.0,
                 soc_ref: float | None = None):
        self.tau_s, self.k_soc_w, self.ramp_w_s, self.soc_ref = tau_s, k_soc_w, ramp_w_s, soc_ref

    def reset(self, params, soc0, forecast_w=None, forecast_dt_s=1.0, duration_s=None):
        super().reset(params, soc0, forecast_w, forecast_dt_s, duration_s)
        self.lpf = None
        self.p_ref = None
        self.ref = self.soc0 if self.soc_ref is None else self.soc_ref

    def generator_reference_w(self, obs) -> float:
        a = 1.0 - math.exp(-obs.dt_s / self.tau_s)
        self.lpf = obs.load_w if self.lpf is None else self.lpf + a * (obs.load_w - self.lpf)
        target = self.lpf + self.k_soc_w * (self.ref - obs.soc)
        target = min(max(target, 0.0), self.params.generator.rated_power_w)
        if self.p_ref is not None:
            step = self.ramp_w_s * obs.dt_s
            target = min(max(target, self.p_ref - step), self.p_ref + step)
        self.p_ref = target
        return target

    def support_request_w(self, obs) -> float:
        """P_sup, bus-side W, published by the generator (aggregator)."""
        chg_max, dis_max = soc_limits_w(obs.soc, self.params)
        eta = self.params.bus.converter_eff
        return min(max(obs.load_w - self.generator_reference_w(obs), -chg_max / eta), dis_max * eta)

    def dispatch(self, obs):
        p_sup = self.support_request_w(obs)
        eta = self.params.bus.converter_eff
        return p_sup / eta if p_sup >= 0.0 else p_sup * eta


class Excitation(DispatchPolicy):
    """An identification flight's battery, not a fuel saver: the DC-DC setpoint steps to a new seeded value,
    uniform in ``±amplitude_w``, every ``hold_s``, so that the battery power is an input independent of the load
    (on a passive bus it follows the load, and the fuel map's γ cannot be told from the rotor power's speed
    dependence: docs/logtools.md). Each step's sign is turned toward ``SOC0`` when the SOC has left ``SOC0 ±
    soc_band``, and the setpoint stays within the pack's limits. As the steps of the own-vehicle identification
    test (tests/logtools/test_identify_hybrid.py), so a log of it identifies to the same tolerances."""

    name = "excitation"

    def __init__(self, amplitude_w: float = 500.0, hold_s: float = 15.0, start_s: float = 20.0,
                 soc_band: float = 0.05, seed: int = 1):
        self.amplitude_w, self.hold_s, self.start_s = float(amplitude_w), float(hold_s), float(start_s)
        self.soc_band, self.seed = float(soc_band), int(seed)

    def reset(self, params, soc0, forecast_w=None, forecast_dt_s=1.0, duration_s=None):
        super().reset(params, soc0, forecast_w, forecast_dt_s, duration_s)
        self.rng = np.random.default_rng(self.seed)
        self.k = -1
        self.setpoint_w = 0.0

    def dispatch(self, obs):
        if obs.t_s < self.start_s:
            return 0.0
        k = int((obs.t_s - self.start_s) // self.hold_s)
        while self.k < k:                   # one draw per hold, whatever the control rate
            self.k += 1
            w = float(self.rng.uniform(-self.amplitude_w, self.amplitude_w))
            if obs.soc < self.soc0 - self.soc_band:
                w = -abs(w)                 # low: charge
            elif obs.soc > self.soc0 + self.soc_band:
                w = abs(w)
            self.setpoint_w = w
        charge_max, discharge_max = soc_limits_w(obs.soc, self.params)
        return float(min(max(self.setpoint_w, -charge_max), discharge_max))
