"""The dispatch policies that follow a plan: ``distributed`` (D1, the thesis's LP planned once on the forecast),
:class:`Planned` / :class:`PlannedOnOff` (a clairvoyant plan replayed, the harness's ``optimal`` and
``optimal-engine-off``), ``engine-off`` (the on/off DP re-planned on the forecast from the measured SOC) and
``genset-plan`` (:class:`GensetPlanned`: the battery dispatch and the governor's speed schedule of
:mod:`companion.genset_plan` replayed by time).
"""

from __future__ import annotations

import math

import numpy as np

from companion import genset_plan as gs
from companion import optimal as opt
from companion.dispatch.base import DispatchPolicy, soc_limits_w, soc_on_plan

__all__ = ["Distributed", "Planned", "PlannedOnOff", "EngineOffPlanner", "GensetPlanned"]


class Distributed(DispatchPolicy):
    """Thesis eq. 5.25-5.28 (CAM §5.3): β_k ∈ [0, 1] of the baseline generator output kept by the generator, the
    battery supplying the rest, spending ``e_avail`` (default: the usable energy down to soc_min, the thesis's
    rule). The LP is degenerate (objective = energy constraint); HiGHS returns a vertex, planned once on the
    forecast and replayed. It is a reproduction baseline: its end SOC shows what it substituted."""

    name = "distributed"

    def __init__(self, e_avail_j: float | None = None):
        self.e_avail_j = e_avail_j

    def reset(self, params, soc0, forecast_w=None, forecast_dt_s=1.0, duration_s=None):
        super().reset(params, soc0, forecast_w, forecast_dt_s, duration_s)
        from scipy.optimize import linprog
        f = np.asarray(forecast_w, float)
        bp = params.battery
        e_avail = (soc0 - bp.soc_min) * self.bat.e_per_soc_j * self.bat.eta_dis if self.e_avail_j is None \
            else self.e_avail_j
        dt = forecast_dt_s
        p3 = np.maximum(f, 1e-6)                         # baseline generator output = the load (B1)
        pd_max = self.bat.pd_max_bus_w
        # battery P2 = P4 − β P3 ≤ pd_max  ⇔  β ≥ (P4 − pd_max)/P3
        lo = np.clip((f - pd_max) / p3, 0.0, 1.0)
        res = linprog(c=p3, A_ub=-p3[None, :] * dt, b_ub=[e_avail - float(np.sum(f)) * dt],
                      bounds=np.column_stack([lo, np.ones_like(lo)]), method="highs")
        beta = res.x if res.status == 0 else np.ones_like(f)
        self.plan_bus_w = f - beta * p3

    def dispatch(self, obs):
        k = int(min(max(obs.t_s / self.forecast_dt_s, 0), self.plan_bus_w.size - 1))
        bus = min(float(self.plan_bus_w[k]), obs.load_w)
        return bus / self.params.bus.converter_eff


class Planned(DispatchPolicy):
    """Replay a clairvoyant plan at ``plan_dt_s`` steps as a *generator-power* plan: each period the battery takes
    ``P_L − P_g,plan`` (so the engine sees the planned, smooth power and the battery absorbs what the plan could not
    see inside a step), plus a proportional correction towards the plan's SOC so planning-model error does not
    accumulate."""

    def __init__(self, generator_power_w, soc_plan, plan_dt_s: float = 1.0, name: str = "optimal",
                 k_soc_w: float = 20000.0):
        self.plan_gen = np.asarray(generator_power_w, float)
        self.soc_plan = np.asarray(soc_plan, float)
        self.plan_dt_s = float(plan_dt_s)
        self.name = name
        self.k_soc_w = k_soc_w

    def _k(self, t_s):
        return int(min(max(t_s / self.plan_dt_s, 0), self.plan_gen.size - 1))

    def dispatch(self, obs):
        soc_want = soc_on_plan(self.soc_plan, obs.t_s, self.plan_dt_s)
        # the plan's step means, interpolated between step centres: the engine sees no step at each boundary
        n = self.plan_gen.size
        x = obs.t_s / self.plan_dt_s - 0.5
        i = int(min(max(math.floor(x), 0), n - 1))
        w = min(max(x - i, 0.0), 1.0)
        pg = self.plan_gen[i] + w * (self.plan_gen[min(i + 1, n - 1)] - self.plan_gen[i])
        bus = obs.load_w - pg + self.k_soc_w * (obs.soc - soc_want)
        eta = self.params.bus.converter_eff
        return float(bus / eta if bus >= 0.0 else bus * eta)


class PlannedOnOff(Planned):
    """Replay an engine on/off plan (:func:`companion.optimal.optimal_dispatch_dp_onoff`): the generator-power plan
    while the engine runs, the battery carrying everything while it is stopped."""

    def __init__(self, result: "opt.OnOffResult", plan_dt_s: float = 1.0, name: str = "optimal-engine-off"):
        super().__init__(result.generator_power_w, result.soc, plan_dt_s, name)
        self.engine_on = np.asarray(result.engine_on, bool)

    def dispatch(self, obs):
        if not self.engine_on[self._k(obs.t_s)]:
            return obs.load_w / self.params.bus.converter_eff + 500.0     # battery carries everything
        return super().dispatch(obs)

    def engine_command(self, obs):
        return ("run" if self.engine_on[self._k(obs.t_s)] else "stop"), None


class EngineOffPlanner(DispatchPolicy):
    """Online engine-off by planning: the engine on/off DP of :func:`companion.optimal.optimal_dispatch_dp_onoff`
    solved on the *mission-plan forecast* (no knowledge of the real gusts) from the measured SOC, re-planned every
    ``replan_s`` over the rest of the mission, and followed as a generator-power / engine-state plan with SOC
    tracking (as :class:`Planned`). Stops are planned against the charge acceptance, the pack's discharge and
    undervoltage limits and the restart cost; a load the pack cannot carry restarts the engine (burst rating)."""

    name = "engine-off"

    def __init__(self, replan_s: float = 300.0, soc_grid_n: int = 1201, n_controls: int = 41,
                 k_soc_w: float = 20000.0):
        self.replan_s, self.soc_grid_n, self.n_controls, self.k_soc_w = replan_s, soc_grid_n, n_controls, k_soc_w

    def reset(self, params, soc0, forecast_w=None, forecast_dt_s=1.0, duration_s=None):
        super().reset(params, soc0, forecast_w, forecast_dt_s, duration_s)
        if forecast_w is None:
            raise ValueError("engine-off: needs the mission-plan load forecast")
        self.plan = None
        self.plan_t0 = 0.0
        self.next_plan = 0.0
        self.engine_running = True
        self.over_s = 0.0
        self.solves = 0

    def _replan(self, obs) -> None:
        dt = self.forecast_dt_s
        rest, k0 = self.forecast_rest(obs.t_s)
        if rest.size < 2:
            return
        bp = self.params.battery
        soc = min(max(obs.soc, bp.soc_min + 1e-3), bp.soc_max - 1e-3)
        cap = self.params.generator.rated_power_w + self.bat.pd_max_bus_w - 1.0
        try:
            r = opt.optimal_dispatch_dp_onoff(np.clip(rest, 0.0, cap), dt, self.params, soc,
                                              soc_end_min=min(max(self.soc0, bp.soc_min), bp.soc_max),
                                              soc_grid_n=self.soc_grid_n, n_controls=self.n_controls,
                                              engine_on0=self.engine_running)
        except ValueError:
            return
        self.solves += 1
        self.plan, self.plan_t0 = r, k0 * dt

    def _k(self, t_s: float) -> int:
        return int(min(max((t_s - self.plan_t0) / self.forecast_dt_s, 0), self.plan.engine_on.size - 1))

    def engine_command(self, obs):
        if obs.t_s >= self.next_plan - 1e-9:
            self._replan(obs)
            self.next_plan = obs.t_s + self.replan_s
        if self.plan is None:
            self.engine_running = True
            return "run", None
        want_on = bool(self.plan.engine_on[self._k(obs.t_s)])
        overloaded = self.pack_overloaded(obs)
        if not want_on and (overloaded or obs.soc <= self.params.battery.soc_min + 0.02):
            want_on = True
            self.next_plan = obs.t_s                   # the plan broke: re-plan from here next period
        self.engine_running = want_on
        return ("run" if want_on else "stop"), None

    def dispatch(self, obs):
        eta = self.params.bus.converter_eff
        if not self.engine_running:
            return obs.load_w / eta + 500.0
        if self.plan is None:
            return 0.0
        k = self._k(obs.t_s)
        soc_want = soc_on_plan(self.plan.soc, obs.t_s, self.forecast_dt_s, self.plan_t0)
        pg = float(self.plan.generator_power_w[k]) if self.plan.engine_on[k] else 0.0
        bus = obs.load_w - pg + self.k_soc_w * (obs.soc - soc_want)
        chg_max, dis_max = soc_limits_w(obs.soc, self.params)
        return float(min(max(bus / eta if bus >= 0.0 else bus * eta, -chg_max), dis_max))


class GensetPlanned(DispatchPolicy):
    """``genset-plan``: the genset plan of :func:`companion.genset_plan.genset_plan` replayed by time through
    :func:`companion.genset_plan.replay_command` (the function its prediction flies): the battery takes the load
    beyond the planned generator power (with a pull to the plan's SOC), the governor gets the plan's speed set point
    (``Command.governor_rpm``; None on a fixed-speed genset, where it is the plain generator-power replay, and with
    :attr:`speed_commanded` False, where the engine's own governor sets the speed). Given no
    plan, it makes one at :meth:`reset` on the mission-plan forecast (the harness's, or ``companion run``'s)."""

    name = "genset-plan"

    def __init__(self, plan: "gs.GensetPlan | None" = None, rule: "gs.ScheduleRule | None" = None):
        self.given = plan
        self.rule = gs.ScheduleRule() if rule is None else rule
        self._last = None

    def reset(self, params, soc0, forecast_w=None, forecast_dt_s=1.0, duration_s=None):
        super().reset(params, soc0, forecast_w, forecast_dt_s, duration_s)
        self._last = None
        if self.given is not None:
            self.plan = self.given
            return
        if forecast_w is None:
            raise ValueError("genset-plan: needs the mission-plan load forecast (or a plan)")
        f = np.asarray(forecast_w, float)
        if duration_s is not None:
            f = f[:max(1, int(math.ceil(duration_s / forecast_dt_s)))]
        cap = params.generator.rated_power_w + self.bat.pd_max_bus_w - 1.0
        self.plan = gs.genset_plan(np.clip(f, 0.0, cap), params, soc0, forecast_dt_s, self.rule)

    def _command(self, obs):
        """The period's (battery setpoint, governor rpm), computed once: the loop asks for the engine command and
        the dispatch of the same observation."""
        key = (obs.t_s, obs.load_w, obs.soc, obs.engine_rpm)
        if self._last is None or self._last[0] != key:
            self._last = (key, gs.replay_command(self.plan, obs.t_s, obs.load_w, obs.soc, self.params,
                                                 obs.engine_rpm if obs.engine_on else None, self.speed_commanded))
        return self._last[1]

    def engine_command(self, obs):
        return "run", self._command(obs)[1]

    def dispatch(self, obs):
        return self._command(obs)[0]

    def generator_setpoint(self, obs):
        return self._command(obs)[2]
