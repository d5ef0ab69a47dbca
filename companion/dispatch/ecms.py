"""The equivalent-consumption family: :class:`Ecms` minimises fuel plus priced battery energy over a grid of
setpoints each period, and its subclasses change only where the price comes from or what the engine does:
``ecms`` / ``ecms-const`` (adaptive or constant price), :class:`PlannedCostate` (the clairvoyant plan's co-state),
``mpc`` (the co-state of a receding-horizon LP on the forecast) and ``engine-off-rule`` (a mission-end engine-off
window and a thermostat on top).
"""

from __future__ import annotations

import math

import numpy as np

from companion import optimal as opt
from companion.dispatch.base import DispatchPolicy, soc_limits_w, soc_on_plan
from sitl.model import powertrain as pt

__all__ = ["Ecms", "PlannedCostate", "Mpc", "EngineOff"]


class Ecms(DispatchPolicy):
    """ECMS over a 41-point setpoint grid; ``adaptive`` adds the PI correction of the equivalence factor."""

    def __init__(self, adaptive: bool = True, kp: float = 10.0, ki: float = 0.02, soc_ref: float | None = None,
                 n_grid: int = 41, ramp_w_s: float | None | str = "auto"):
        self.adaptive, self.kp, self.ki = adaptive, kp, ki
        self.ramp_setting = ramp_w_s
        self.ramp_w_s = None if ramp_w_s == "auto" else ramp_w_s
        self.soc_ref = soc_ref
        self.n_grid = n_grid
        self.name = "ecms" if adaptive else "ecms-const"

    def reset(self, params, soc0, forecast_w=None, forecast_dt_s=1.0, duration_s=None):
        super().reset(params, soc0, forecast_w, forecast_dt_s, duration_s)
        p_ref = float(np.mean(forecast_w)) if forecast_w is not None and len(forecast_w) else 1500.0
        # s0 = F'(mean load): the middle of the no-arbitrage band [F'·η_dis, F'/η_chg] (fuel J per chemical J),
        # so on an affine map idling is the unique minimiser and only curvature or the SOC error moves the battery
        p_ref = min(max(p_ref, 200.0), params.generator.rated_power_w - 20.0)
        self.s0 = opt.default_equivalence(params, p_ref_w=p_ref, soc_ref=soc0) * self.bat.eta_chg
        self.ref = self.soc0 if self.soc_ref is None else self.soc_ref
        self.integral = 0.0
        bp = params.battery
        self._grid01 = np.linspace(-1.0, 1.0, self.n_grid)
        self._q_j = bp.capacity_ah * 3600.0
        self._r0 = bp.r0_ohm
        self.pg_prev = None
        if self.ramp_setting == "auto":
            # a governed variable-speed engine must change its speed to change its power (slew-limited): 300 W/s
            # (LIMITS "Policies"); a fixed-speed one answers in the throttle lag, and a ramp only makes the battery
            # cycle gusts through the converter (measured on M2: +0.25 % fuel, SOC not sustained)
            self.ramp_w_s = 300.0 if params.engine.speed_mode == "variable" else None

    def equivalence(self, obs) -> float:
        if not self.adaptive:
            return self.s0
        e = self.ref - obs.soc
        self.integral += e * obs.dt_s
        return self.s0 * (1.0 + self.kp * e + self.ki * self.integral)

    def dispatch(self, obs):
        s = self.equivalence(obs)
        p = self.params
        chg_max, dis_max = soc_limits_w(obs.soc, p)
        eta = p.bus.converter_eff
        dis_max = min(dis_max, obs.load_w / eta)                  # the rectifier cannot sink power
        g = self._grid01
        pb = np.where(g >= 0.0, g * dis_max, g * chg_max)
        extra = [0.0]
        if self.ramp_w_s is not None and self.pg_prev is not None:
            step = self.ramp_w_s * obs.dt_s
            for pg_c in (self.pg_prev - step, self.pg_prev, self.pg_prev + step):
                b = obs.load_w - pg_c
                extra.append(min(max(b / eta if b >= 0.0 else b * eta, -chg_max), dis_max))
        pb = np.append(pb, extra)
        bus = np.where(pb >= 0.0, eta * pb, pb / eta)
        pg = obs.load_w - bus
        over = pg > p.generator.rated_power_w
        e_v = pt.ocv_v(obs.soc, p.battery)
        disc = np.maximum(e_v * e_v - 4.0 * self._r0 * pb, 0.0)
        i_b = (e_v - np.sqrt(disc)) / (2.0 * self._r0)
        chem = e_v * i_b                                          # OCV·I: includes the R0 loss (CAM §4)
        h = self.fuel_curve(np.clip(pg, 0.0, None)) + s * chem
        h = np.where(over, h + 1e6 * (pg - p.generator.rated_power_w), h)
        if self.ramp_w_s is not None and self.pg_prev is not None:
            # generator ramp limit (LIMITS: 300 W/s): a governed engine cannot follow step changes for free
            step = self.ramp_w_s * obs.dt_s
            dist = np.maximum(np.abs(pg - self.pg_prev) - step, 0.0)
            h = h + 1e3 * dist
        j = int(np.argmin(h))
        self.pg_prev = float(pg[j])
        return float(pb[j])


class PlannedCostate(Ecms):
    """The clairvoyant optimum applied as Pontryagin's principle says: each period minimise the Hamiltonian with the
    optimum's own co-state ``s(t)`` (the LP's energy-row duals, fuel J per chemical J), corrected by the error to
    the optimum's SOC trajectory. Where no SOC bound binds the co-state is constant and this is ECMS at the exact
    equivalence factor; the move is chosen on the true present load each period, so the sub-second load the 1-s
    plan cannot see is dispatched too (replaying the plan's powers instead costs 0.1 % on M4: the generator then
    takes every sub-second step)."""

    def __init__(self, costate, soc_plan, plan_dt_s: float = 1.0, name: str = "optimal", kp: float = 10.0):
        super().__init__(adaptive=False, kp=kp, ki=0.0)
        self.name = name
        self.costate = np.asarray(costate, float)
        self.soc_plan = np.asarray(soc_plan, float)
        self.plan_dt_s = float(plan_dt_s)

    def equivalence(self, obs) -> float:
        k = int(min(max(math.floor(obs.t_s / self.plan_dt_s), 0), self.costate.size - 1))
        soc_want = soc_on_plan(self.soc_plan, obs.t_s, self.plan_dt_s)
        return float(self.costate[k]) * (1.0 + self.kp * (soc_want - obs.soc))


class Mpc(Ecms):
    """Receding-horizon charge-sustaining LP over the mission-plan forecast (CAM §4 MPC), used for its co-state.

    Every ``resolve_s`` the LP of :func:`companion.optimal.optimal_dispatch_lp` is solved from the present SOC over
    ``fine_s`` of 1-s steps then ``coarse_dt_s`` blocks up to ``horizon_s`` (end energy priced at the adaptive
    co-state when the horizon stops short of the mission end, SOC_N ≥ SOC_ref when it reaches it), with the
    generator's ramp limit tied to its present power. The forecast is the mission plan shifted by the present load
    error (decaying with ``tau_err_s``). The move applied is the ECMS move at the LP's co-state of the next step's
    energy, ``s = ∂fuel/∂E_1``: the LP is degenerate inside each linear piece of the fuel map, so its own
    generator-power vertices jump between breakpoints, while its co-state is well defined (and knows the future:
    a payload drop ahead lowers it)."""

    def __init__(self, horizon_s: float = 1800.0, fine_s: float = 60.0, coarse_dt_s: float = 10.0,
                 resolve_s: float = 2.0, tau_err_s: float = 10.0, kp: float = 10.0):
        super().__init__(adaptive=False)
        self.name = "mpc"
        self.horizon_s, self.fine_s, self.coarse_dt_s = horizon_s, fine_s, coarse_dt_s
        self.resolve_s, self.tau_err_s, self.kp_end = resolve_s, tau_err_s, kp

    def reset(self, params, soc0, forecast_w=None, forecast_dt_s=1.0, duration_s=None):
        super().reset(params, soc0, forecast_w, forecast_dt_s, duration_s)
        if forecast_w is None:
            raise ValueError("mpc: needs the mission-plan load forecast")
        self.pwl = opt.fuel_map_pwl(params, 8)
        self.next_solve = -1.0
        self.s_now = self.s0
        self.solves = 0

    def _solve(self, obs):
        dtf = self.forecast_dt_s
        rest, _ = self.forecast_rest(obs.t_s)
        if rest.size < 2:
            return None
        err = obs.load_w - rest[0]
        n_fine = int(min(self.fine_s / dtf, rest.size))
        fine = rest[:n_fine] + err * np.exp(-np.arange(n_fine) * dtf / self.tau_err_s)
        blk = max(1, int(round(self.coarse_dt_s / dtf)))
        far = rest[n_fine:int(min(rest.size, self.horizon_s / dtf))]
        nb = far.size // blk
        coarse = far[:nb * blk].reshape(nb, blk).mean(axis=1) if nb else np.zeros(0)
        load = np.concatenate([fine, coarse])
        dts = np.concatenate([np.full(fine.size, dtf), np.full(coarse.size, blk * dtf)])
        cap = self.params.generator.rated_power_w + self.bat.pd_max_bus_w - 1.0
        load = np.clip(load, 0.0, cap)
        bp = self.params.battery
        soc = min(max(obs.soc, bp.soc_min + 1e-6), bp.soc_max - 1e-6)
        price = self.s0 * (1.0 + self.kp_end * (self.ref - obs.soc))
        end_min = None
        if self.duration_s is not None and obs.t_s + float(np.sum(dts)) >= self.duration_s - 1.0:
            price, end_min = None, min(max(self.ref, bp.soc_min), bp.soc_max)   # horizon reaches the end
        try:
            r = opt.optimal_dispatch_lp(load, dts, self.params, soc, soc_end_min=end_min, pwl=self.pwl,
                                        terminal_price=price, soc_ocv=self.soc0, ramp_w_per_s=self.ramp_w_s,
                                        p_gen_prev_w=obs.gen_w)
        except ValueError:
            return None
        self.solves += 1
        if r.costate is None or not np.isfinite(r.costate[0]):
            return None
        return float(r.costate[0])

    def equivalence(self, obs) -> float:
        if obs.t_s >= self.next_solve - 1e-9:
            s = self._solve(obs)
            self.next_solve = obs.t_s + self.resolve_s
            if s is not None and s > 0.0:
                self.s_now = s
        return self.s_now


class EngineOff(Ecms):
    """Online engine-off (LIMITS E3, with the mission-end plan the DP uses).

    At reset the forecast gives the *landing window*: the longest final stretch ``T`` whose energy the pack can hold
    above SOC0 and the charger can put in before it at ``charge_share`` of the charge-acceptance limit. While the
    engine runs, ECMS tracks an SOC reference rising from SOC0 to SOC0 + that energy by the window's start; the
    engine stops once the pack can carry the forecast rest of the mission down to ``soc_land`` (default SOC0, so
    the flight stays charge-sustaining) with a ``margin``, and lands on the battery without a restart (what the DP
    does on 10-minute missions: LIMITS finding 5). On long missions (``duration > midflight_min_s``) a thermostat
    also stops the engine at ``soc_high`` and restarts it at ``soc_low`` when the forecast leaves time to put the
    energy back (minimum on / off times ``min_on_s`` / ``min_off_s``). The engine restarts whenever the load exceeds
    what the pack may give.
    """

    def __init__(self, soc_high: float = 0.9, soc_low: float = 0.55, soc_land: float | None = None,
                 min_on_s: float = 30.0, min_off_s: float = 20.0, margin: float = 1.05, midflight: bool = True,
                 midflight_min_s: float = 1800.0, charge_share: float = 0.7, light_load_percentile: float = 50.0):
        super().__init__(adaptive=True)
        self.name = "engine-off"
        self.soc_high, self.soc_low, self.soc_land = soc_high, soc_low, soc_land
        self.min_on_s, self.min_off_s, self.margin = min_on_s, min_off_s, margin
        self.midflight_opt, self.midflight_min_s, self.charge_share = midflight, midflight_min_s, charge_share
        self.light_load_percentile = light_load_percentile

    def reset(self, params, soc0, forecast_w=None, forecast_dt_s=1.0, duration_s=None):
        super().reset(params, soc0, forecast_w, forecast_dt_s, duration_s)
        if forecast_w is None or duration_s is None:
            raise ValueError("engine-off: needs the mission-plan load forecast and the mission duration")
        f = np.asarray(forecast_w, float)
        dt = forecast_dt_s
        # energy (bus side, J) the rest of the mission needs from each forecast step on
        self.rest_j = np.concatenate([np.cumsum(f[::-1])[::-1], [0.0]]) * dt
        self.engine_running = True
        self.since_switch = 1e9
        self.over_s = 0.0
        self.landing = False
        self.land_soc = soc0 if self.soc_land is None else self.soc_land
        self.midflight = self.midflight_opt and duration_s > self.midflight_min_s
        # the landing window: largest final stretch the pack can hold and the charger can fill beforehand
        chg_max, _ = soc_limits_w(soc0, params)
        room_j = max(params.battery.soc_max - 0.01 - self.land_soc, 0.0) * self.bat.e_per_soc_j * self.bat.eta_dis
        n = f.size
        t_start = np.arange(n + 1) * dt                              # window starting at step k
        fill_j = self.charge_share * chg_max * self.bat.eta_chg * self.bat.eta_dis * t_start
        need = self.margin * self.rest_j
        # and no forecast load inside the window the pack could not carry alone (the restart rule below)
        _, dis_max = soc_limits_w(soc0, params)
        thr = 0.9 * dis_max * params.bus.converter_eff
        self.forecast_thr_w = thr
        # thermostat stops go where the load is light: every off second saves the same idle fuel, while the
        # battery path's converter and R·I² losses grow with the load carried
        self.light_load_w = float(np.percentile(f, self.light_load_percentile))
        suffix_max = np.concatenate([np.maximum.accumulate(f[::-1])[::-1], [0.0]])
        ok = (need <= fill_j) & (need <= room_j) & (suffix_max <= thr)
        k_win = int(np.argmax(ok)) if ok.any() else n
        self.window_start_s = k_win * dt
        self.window_soc = self.land_soc + need[k_win] / (self.bat.e_per_soc_j * self.bat.eta_dis)
        # pre-charging for the window starts when the charge share needs it to; the thermostat hands over to the
        # landing plan before that
        fill_rate = max(self.charge_share * chg_max * self.bat.eta_chg, 1.0) / self.bat.e_per_soc_j
        self.fill_start_s = self.window_start_s - (self.window_soc - self.soc0) / fill_rate
        self.thermostat_until_s = self.fill_start_s - self.min_on_s

    def soc_reference(self, t_s: float) -> float:
        if self.window_start_s <= 0.0:
            return self.window_soc
        return self.soc0 + (self.window_soc - self.soc0) * min(t_s / self.window_start_s, 1.0)

    def _forecast_mean(self, t_s: float, span_s: float) -> float:
        f = self.forecast_w
        k0 = int(max(t_s / self.forecast_dt_s, 0))
        seg = f[min(k0, f.size - 1):min(k0 + int(span_s / self.forecast_dt_s) + 1, f.size)]
        return float(seg.mean()) if seg.size else 0.0

    def _forecast_max(self, t_s: float, span_s: float) -> float:
        f = self.forecast_w
        k0 = int(max(t_s / self.forecast_dt_s, 0))
        k1 = int(math.ceil((t_s + span_s) / self.forecast_dt_s)) + 1
        seg = f[min(k0, f.size - 1):min(k1, f.size)]
        return float(seg.max()) if seg.size else 0.0

    def _recharge_s(self, obs) -> float:
        """Time to put a thermostat cycle's energy back at the charge-acceptance limit, s."""
        chg_max, _ = soc_limits_w(obs.soc, self.params)
        return (self.soc_high - self.soc_low) * self.bat.e_per_soc_j / max(chg_max * self.bat.eta_chg, 1.0)

    def _usable_j(self, soc: float, floor: float) -> float:
        return max(soc - floor, 0.0) * self.bat.e_per_soc_j * self.bat.eta_dis

    def engine_command(self, obs):
        self.since_switch += obs.dt_s
        k = int(min(max(obs.t_s / self.forecast_dt_s, 0), self.rest_j.size - 1))
        rest = self.rest_j[k]
        bp = self.params.battery
        too_much = self.pack_overloaded(obs)
        if self.engine_running:
            if self.since_switch >= self.min_on_s and not too_much:
                if (obs.t_s >= self.window_start_s - 1e-9 and self._usable_j(obs.soc, self.land_soc)
                        >= self.margin * rest):
                    self.landing = True
                elif (self.midflight and obs.soc >= self.soc_high
                      and self.thermostat_until_s - obs.t_s > self._recharge_s(obs) + self.min_off_s
                      and self._forecast_max(obs.t_s, self.min_off_s + 5.0) <= self.forecast_thr_w
                      and self._forecast_mean(obs.t_s, 120.0) <= self.light_load_w):
                    self.landing = False
                else:
                    return "run", None
                self.engine_running, self.since_switch = False, 0.0
                return "stop", None
            return "run", None
        # engine stopped: restart at the floor, on a load the pack cannot carry, or 3 s before the forecast says one
        # is coming (cranking and spooling up take that long)
        floor = self.land_soc - 0.02 if self.landing else self.soc_low
        ahead = not self.landing and self._forecast_max(obs.t_s, 3.0) > self.forecast_thr_w
        if ((self.since_switch >= self.min_off_s and obs.soc <= floor) or too_much or ahead
                or obs.soc <= bp.soc_min + 0.02):
            self.engine_running, self.since_switch, self.landing = True, 0.0, False
            return "run", None
        return "stop", None

    def dispatch(self, obs):
        if not self.engine_running:
            return obs.load_w / self.params.bus.converter_eff + 500.0
        # engine on: fill the pack at the charge-acceptance limit (within the generator rating) when a stop is
        # coming (the thermostat's top on long missions, the landing window's pre-charge near the end): on a
        # Willans engine the marginal fuel of charging is the same at any rate, and fast filling makes the next
        # stop longer (what the DP does); otherwise ECMS around SOC0
        thermo = self.midflight and obs.t_s < self.thermostat_until_s
        target = self.soc_high if thermo else (self.window_soc if obs.t_s >= self.fill_start_s else self.soc0)
        self.ref = target
        if (thermo or obs.t_s >= self.fill_start_s) and obs.soc < target - 0.002:
            chg_max, _ = soc_limits_w(obs.soc, self.params)
            eta = self.params.bus.converter_eff
            room_bus = max(self.params.generator.rated_power_w - obs.load_w, 0.0)
            return -min(chg_max, room_bus * eta)
        return super().dispatch(obs)
