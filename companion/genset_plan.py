"""The genset plan of a variable-speed engine: the battery dispatch, the governor's engine-speed schedule that goes
with it, and the plan's fuel predicted through the plant's own powertrain (its governor transients included).

Pure functions (numpy/scipy, no I/O). Every equation is :mod:`sitl.model.powertrain`'s, the sub-steps
:class:`sitl.plant.Powertrain`'s; nothing is re-derived here.

**Why a schedule.** Left to itself, the variable-speed governor sets its speed from the shaft load it sees
(:func:`sitl.model.powertrain.speed_schedule_rad_s`: the lowest speed at 85 % of the WOT torque, where the
full-load enrichment starts). That point is the cheapest steady one (the lower envelope of fuel over every speed
sits on it below the rating), but it leaves no torque reserve: every rise of the load first pulls the speed down,
the PI governor opens the throttle past 85 % and the enrichment (+25 % fuel at WOT) pays for the transient. Measured
on the planned M1 (seed 0, ``--plant-params variable_speed``) with the clairvoyant generator-power plan replayed:
6.3 mL of enrichment on 130.8 mL flown, 229 s of 471 s above 85 % torque, nearly all of it with the engine below
its set point (M2 seed 0: 17.2 of 153.7 mL). The schedule here commands the set point instead
(``Command.governor_rpm``): per second of the plan, the lowest speed making the planned generator power at
``torque_frac`` of the WOT torque (a reserve below the enrichment knee for what the 0.1-s load does inside the
plan's second), raised ``lead_s`` ahead of a load rise and reached on a ramp of at most ``ramp_rpm_s`` (below the
set point's 2000 rpm/s slew, so the acceleration torque J ω dω/dt stays inside the reserve and the PI tracks the
ramp: the set point leads, the speed is there when the load comes). The battery replays the plan as a
generator-power plan (it takes what the load asks beyond the planned generator power, with a proportional pull
to the plan's SOC), so the engine sees the planned, smooth power.

**The converter holds the generator's power.** A battery setpoint held for the 0.1-s control period leaves every
change of the load inside it to the engine: a gust's step (185 W RMS of 0.1-s steps on M2) reaches the governor
before the next command, which pays for it in enrichment and reserve. On a variable-speed genset the plan therefore
asks the DC-DC to regulate the generator's delivered power (``ScheduleRule.regulate_generator``,
:attr:`sitl.plant.Command.gen_power_setpoint_w`): the battery's setpoint is recomputed at every 0.01-s sub-step
(:func:`sitl.model.powertrain.battery_setpoint_for_generator_w`), the converter's losses paid on what it moves.
Predicted through the powertrain with the rule of 0.82 of WOT, 10-s smoothing: M1 125.31 → 125.22 mL, M2 seed 0 in
its own gusts 143.50 → 140.13 mL (enrichment 4.4 → 1.2 mL). With it the best rule moved: 0.84 of WOT (less reserve:
the load's steps no longer need it), the generator smoothed over 20 s, the SOC pull 5000 W per unit SOC (the battery
now absorbs the gusts' energy; a stiffer pull passes it back to the engine): M1 124.65, M2 seed 0 139.66 mL
(a sweep of 0.80-0.86, 10-30 s, 2000-20000 W on both; 0.85 was best calm, 0.82 in gusts). What enrichment was left
came where the engine had fallen below its set point (500-800 rpm in M2's gusts) and the PI opened to WOT while the
generator kept its power; so an engine below its set point is asked no more than ``cap_frac`` (0.84) of WOT torque
at its present speed, the battery taking the rest while it comes up: M2 seed 0 139.66 → 138.88 mL, enrichment
1.81 → 0.92 mL, M1 124.65 → 124.64 (a cap of 0.82 or 0.80 left M2 the same and cost M1; holding the set point
within 50-100 rpm of the speed cost both). What was left of it came from the governor's own acceleration: the
cap leaves the engine at 84 % on the load, and bringing it up (a set point that rises with the SOC pull's power, or
on the 250 rpm/s ramp while the planned power rises) needs J ω dω/dt ≈ 2-4 % of WOT more. So an engine more than
``accel_band_rpm`` (60) below its set point is asked at most ``accel_cap_frac`` (0.78): predicted in each seed's own
gusts, M2 seeds 0-4 −0.41 to −0.56 mL (−0.3 to −0.4 %; enrichment 0.85-0.92 → 0.13-0.17 mL), M3 1163.80 →
1162.30 mL, M1 −0.04, M4 −0.01, M5 −0.04 mL (a sweep of 0.78-0.82 × 10-100 rpm on M2 seeds 0 and 3 and M1: at 10-20
rpm the battery drained for half of what it saved; 0.78-0.80 at 40-60 rpm were within 0.1 mL of this one). With it
the 2-s lead no longer paid (:class:`ScheduleRule`). A link that carries only a battery setpoint (``companion run``
over MAVLink) flies :func:`replay_command`'s battery setpoint instead, uncapped.

**The prediction.** :func:`predict` runs :class:`sitl.plant.Powertrain` (the plant's sub-step code: bus, governor
with its slew, throttle lag and anti-windup, engine inertia, enrichment, battery ECM) on the plan's 1-s load with
the commands :func:`replay_command` gives every control period (the same function the dispatch policy
``genset-plan`` flies, :class:`companion.dispatch.plans.GensetPlanned`), and SOC-corrects its fuel at the LP's λ.
It is a prediction on the planned load: what the flown load adds inside the second (turbulence, tracking) it does
not see.

**Measured** before :func:`smooth_generator` (which took 0.3-1 % more off; docs/planning.md has the figures after
it) (seed 0, ``companion plan --mission Mk --plant-params variable_speed`` then ``companion evaluate
--missions Mk --params variable_speed --plan plan.json --policies ...,genset-plan``): flown by ``genset-plan``
against this prediction, M1 127.0 / 126.1 mL (+0.7 %), M3 +1.2 %, M5 +0.5 %; in M2's gusts +4.8 % on the 1-s
load (a gust's 0.1-s load step reaches the engine before the battery's next command, and its enrichment is not in
the 1-s load; ``flown_w``, the replayed load of :func:`companion.planner.gust_replay_load`, brings it to +0.2 %), on M4
+0.3 % (it was +3.2 % while the speed DP let the planned speed alternate second by second after the drop). Every
other policy flown on the same planned flights burns more on M1, M2, M3 and M5 (M2: 151.2 mL at best, against
144.2). The plan's gap to the bound is 1.9-3.2 % (static prediction: 0.4-0.7 %): the bound charges neither the
reserve's friction nor the governor's transients on the planned load, which no schedule tried here avoids (a sweep's
floor: +1.2 % over the static fuel on M1).

**The bound** (:func:`companion.planner.bound_fuel_kg`): the LP on the lower envelope of fuel over speed, lossless
battery; its secants are :func:`lower_envelope_pwl`'s supporting lines, on or below the envelope's convex hull. Its
envelope holds the enrichment at steady torque; in a transient a decelerating engine gives the generator more than
its brake power, so that argument alone does not cover the flywheel. :mod:`companion.genset_bound` proves the bound
with the transients (a DP over time × engine speed on the Lagrangian dual of the end SOC): it lands within 0.3 % of
this one (the flywheel's ≈ 0.2 % is all it finds: the engine crosses its band in 0.3 s), and :func:`fuel_terms`
splits a predicted flight's fuel against it.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from companion import optimal as opt
from sitl.model import powertrain as pt
from sitl.model.params import HybridParams, RPM_TO_RAD_S

__all__ = ["GensetPlan", "ScheduleRule", "generator_shaft_w", "speed_setpoints_rpm", "smooth_generator", "genset_plan",
           "replay_command",
           "predict", "Prediction", "FuelTerms", "fuel_terms", "envelope_samples", "lower_envelope_pwl"]

CONTROL_DT_S = 0.1          # the dispatch period the plan is replayed at (companion.evaluate's)
SUB_DT_S = 0.01             # the plant's sub-step (sitl.plant.Plant.internal_dt_s)


class ScheduleRule(NamedTuple):
    """How the speed set point is laid along the planned generator power. Defaults: with the battery setpoint held
    per period, the best flown of a sweep of torque 0.80-0.85, lead 0-3 s and ramp 250-1000 rpm/s on the planned M1
    and M2 (seed 0) was 0.82, 2 s, 250 rpm/s (less reserve saved friction on the calm M1 and cost enrichment in M2's
    gusts, no lead cost 1-2 % on both); with the generator's power regulated (module docstring) the best of torque
    0.80-0.86, smoothing 10-30 s and pull 2000-20000 W is 0.84, 20 s, 5000 W; with the acceleration cap
    (``accel_cap_frac``, module docstring) the battery covers the spin-up and a lead no longer pays: lead 0-2 s ×
    ramp 250 rpm/s or none × torque 0.84-0.85, on M1, M2 seeds 0 and 3 and M4, put no lead first on every one (M1
    124.60 → 124.53 mL, M2 seed 0 138.33 → 138.30)."""

    torque_frac: float = 0.84        # planned shaft torque / WOT torque at the set point
    lead_s: int = 0                  # the set point for the next lead_s seconds' highest power
    ramp_rpm_s: float = 250.0        # the set point rises no faster than this (≤ the plant's 2000 rpm/s slew)
    k_soc_w: float = 5000.0          # W per unit SOC pulling the battery back to the plan's SOC
    start_ramp_w_s: float = 1000.0   # from the start at idle the generator's share rises no faster (the battery
                                     # covers what the engine cannot yet give while it spins up)
    smooth_s: float = 20.0           # the LP's generator power averaged over this centred window, the battery taking
                                     # the difference (:func:`smooth_generator`; 0: the LP's own)
    regulate_generator: bool = True  # variable speed: the DC-DC holds the generator's power inside the period, the
                                     # battery taking the load's changes (:func:`replay_command`)
    cap_frac: float = 0.84           # variable speed: the generator asked at most this share of WOT torque at the
                                     # engine's present speed (0: no cap; at the set point the plan's power is there)
    accel_cap_frac: float = 0.78     # ... and at most this share while the engine is more than accel_band_rpm below
    accel_band_rpm: float = 60.0     # its set point (the governor's acceleration torque comes on top; 0: off)


class GensetPlan(NamedTuple):
    dt_s: float
    load_w: np.ndarray           # per step, the load planned on
    generator_w: np.ndarray      # per step, the planned generator electrical power
    battery_w: np.ndarray        # per step, battery terminal power (> 0 discharging) on the planned load
    soc: np.ndarray              # n + 1 step boundaries
    rpm: np.ndarray | None       # per step, the governor set point; None on a fixed-speed genset
    lam: float                   # the LP's end-energy price, fuel J per chemical J
    fuel_lp_kg: float            # the LP's fuel on its PWL map (static)
    rule: ScheduleRule


def generator_shaft_w(p_gen_w: float, omega: float, params: HybridParams) -> float:
    """Shaft power the generator needs to deliver ``p_gen_w`` at ``omega`` (droop generator, P_0g ∝ ω)."""
    ep, gp = params.engine, params.generator
    if p_gen_w <= 0.0:
        return pt.generator_loss_w(0.0, omega, ep, gp)
    _, i = pt.steady_generator(p_gen_w, pt.generator_emf_v(omega, ep, gp), gp)
    return p_gen_w + pt.generator_loss_w(i, omega, ep, gp)


def _steady_speed_rad_s(p_gen_w: float, params: HybridParams, torque_frac: float) -> float:
    """The lowest speed (floor..rated) at which the shaft power for ``p_gen_w`` is ``torque_frac`` × WOT torque."""
    ep = params.engine
    lo, hi = ep.speed_floor_rpm * RPM_TO_RAD_S, ep.rated_rad_s
    w = hi
    for _ in range(4):            # P_0g ∝ ω: a fixed point, as steady_fuel_power_w's
        w = min(max(generator_shaft_w(p_gen_w, w, params) / (torque_frac * ep.wot_torque_nm), lo), hi)
    return w


def speed_setpoints_rpm(generator_w, params: HybridParams, dt_s: float = 1.0,
                        rule: ScheduleRule = ScheduleRule()) -> np.ndarray | None:
    """The governor set point per step along the planned generator power, rpm (module docstring); None on a
    fixed-speed genset (its governor holds the rated speed: nothing to schedule)."""
    if params.engine.speed_mode == "fixed":
        return None
    g = np.asarray(generator_w, float)
    n = g.size
    w = np.array([_steady_speed_rad_s(float(p), params, rule.torque_frac) for p in g])
    lead = max(int(round(rule.lead_s / dt_s)), 0)
    if lead:
        w = np.array([w[k:min(n, k + lead + 1)].max() for k in range(n)])
    drop = rule.ramp_rpm_s * RPM_TO_RAD_S * dt_s
    for k in range(n - 2, -1, -1):          # reach a rise on the ramp: start early enough
        w[k] = max(w[k], w[k + 1] - drop)
    return w / RPM_TO_RAD_S


def smooth_generator(load_w, generator_w, params: HybridParams, soc0: float, dt_s: float, window_s: float):
    """The generator power averaged over a centred window of ``window_s`` (its ends held), the battery taking the
    difference on the planning battery (:func:`companion.optimal.planning_battery`) within its C-rates:
    ``(generator_w, battery_w, soc)``, or None when the window is shorter than two steps or the SOC leaves its
    window. Why: the static LP follows the load second by second (its map has no cost for a change), but on a
    variable-speed genset every rise of the generator power is a rise of the set point the governor must follow,
    paid for in reserve and lead; averaged the set point rises earlier and less often. Predicted through the
    plant's powertrain (:func:`predict`), 10-s window, torque 0.82 of WOT, battery setpoint per period: M1 125.78 →
    125.31 mL, M4 91.99 → 91.93, M5 105.77 → 104.36, M2 seed 0 in its own gusts 144.12 → 143.50; flown by
    ``genset-plan`` M1 126.66 → 126.36, M2 seed 0 144.39 → 143.90, M5 106.28 → 105.23 mL. With the generator's
    power regulated, 20 s beat 10 s (M1 at 0.85 of WOT: 124.58 against 124.88 mL; 30 s 124.53, M2 about the same)."""
    w = int(round(window_s / dt_s))
    load, g = np.asarray(load_w, float), np.asarray(generator_w, float)
    if w < 2 or g.size < w:
        return None
    gs = np.convolve(np.pad(g, (w // 2, w - 1 - w // 2), mode="edge"), np.ones(w) / w, mode="valid")
    bat = opt.planning_battery(params, soc0)
    gs = np.clip(gs, load - bat.pd_max_bus_w, load + bat.pc_max_bus_w)       # within the battery's C-rates
    bus = load - gs
    chem = np.where(bus >= 0.0, bus / bat.eta_dis, bus * bat.eta_chg)
    soc = soc0 - np.concatenate([[0.0], np.cumsum(chem * dt_s)]) / bat.e_per_soc_j
    bp = params.battery
    if soc.min() < bp.soc_min or soc.max() > bp.soc_max:
        return None
    terminal = np.where(bus >= 0.0, bus / bat.eta_conv, bus * bat.eta_conv)
    return gs, terminal, soc


def genset_plan(load_w, params: HybridParams, soc0: float, dt_s: float = 1.0,
                rule: ScheduleRule = ScheduleRule()) -> GensetPlan:
    """On a planned load (W per step): the clairvoyant LP's generator and battery power and SOC
    (:func:`companion.optimal.optimal_dispatch_lp`, charge sustaining), on a variable-speed genset smoothed
    (:func:`smooth_generator`), and the speed set points along its generator power. ValueError (the LP's) if the load
    cannot be served."""
    load = np.asarray(load_w, float)
    lp = opt.optimal_dispatch_lp(load, dt_s, params, soc0)
    lam = lp.lam if math.isfinite(lp.lam) else opt.default_equivalence(params, soc_ref=soc0)
    g, b, soc = (np.asarray(lp.generator_power_w, float), np.asarray(lp.battery_power_w, float),
                 np.asarray(lp.soc, float))
    if params.engine.speed_mode != "fixed":
        smooth = smooth_generator(load, g, params, soc0, dt_s, rule.smooth_s)
        if smooth is not None:
            g, b, soc = smooth
    return GensetPlan(float(dt_s), load, g, b, soc, speed_setpoints_rpm(g, params, dt_s, rule),
                      float(lam), float(lp.fuel_kg), rule)


def _generator_w_at_shaft(shaft_w: float, omega: float, params: HybridParams) -> float:
    """The generator's electrical output whose shaft power (:func:`generator_shaft_w`) is ``shaft_w`` at ``omega``,
    W (≥ 0; the copper loss's current by a fixed point, as :func:`_steady_speed_rad_s`)."""
    ep, gp = params.engine, params.generator
    p = shaft_w - pt.generator_loss_w(0.0, omega, ep, gp)
    if p <= 0.0:
        return 0.0
    emf = pt.generator_emf_v(omega, ep, gp)
    q = p
    for _ in range(3):
        _, i = pt.steady_generator(q, emf, gp)
        q = p - gp.r_loss_ohm * i * i
    return max(q, 0.0)


def replay_command(plan: GensetPlan, t_s: float, load_w: float, soc: float, params: HybridParams,
                   rpm_now: float | None = None,
                   speed_commanded: bool = True) -> tuple[float, float | None, float | None]:
    """(battery terminal power setpoint W, governor rpm or None, generator setpoint W or None) at ``t_s``: the
    battery takes the load beyond the planned generator power (its step means interpolated between step centres, so
    the engine sees no step at a boundary; from the start at idle no faster than ``start_ramp_w_s``) plus
    ``k_soc_w`` × (SOC − the plan's SOC);
    the set point is the plan's for the step, or the one for the generator's planned power plus that pull when the
    battery is below its plan (the generator then makes more than planned and needs the speed for it). ``load_w`` is
    the last period's mean load; in the first step, before the take-off load has been seen, the planned one if
    larger. On a variable-speed genset with ``rule.regulate_generator`` the generator setpoint is that planned power
    plus the pull, for the DC-DC to hold inside the period (:attr:`sitl.plant.Command.gen_power_setpoint_w`); the
    battery setpoint is that command for a link that carries only a battery setpoint (it leaves the load's changes
    inside the period to the engine). ``rpm_now``, the engine's speed now (variable speed): the generator setpoint
    is no more than the generator makes at ``rule.cap_frac`` of the WOT torque at that speed, at ``rule.accel_cap_frac``
    while the engine is more than ``rule.accel_band_rpm`` below its set point (the governor's acceleration torque,
    J ω dω/dt ≈ 2-4 % of WOT at a 250-500 rpm/s ramp, comes on top of the load's), the battery taking the rest, so
    that an engine below its set point is not loaded into the enrichment while the governor brings it up. The
    battery setpoint is not capped: over a link that carries no set point (``companion run`` on a vehicle whose
    engine follows its own schedule from the load it sees) a cap would keep the engine slow, and measured on our
    vehicle over MAVLink it drained the battery from 0.80 to 0.67 SOC on M1. ``speed_commanded`` False: the engine
    keeps its own governor's schedule (a link that cannot carry a set point: ArduPilot's generator drivers take
    run / idle / stop only): no set point, and no cap (the schedule sets the speed from the power the generator is
    asked, at 85 % of WOT torque; a cap at 84 % of the present speed's would walk both down to the speed floor)."""
    n = plan.generator_w.size
    dt = plan.dt_s
    x = t_s / dt - 0.5
    i = int(min(max(math.floor(x), 0), n - 1))
    w = min(max(x - i, 0.0), 1.0)
    pg = plan.generator_w[i] + w * (plan.generator_w[min(i + 1, n - 1)] - plan.generator_w[i])
    pg = min(pg, plan.rule.start_ramp_w_s * t_s)
    if t_s < dt:
        load_w = max(load_w, float(plan.load_w[0]))
    xs = t_s / dt
    k = int(min(max(math.floor(xs), 0), n - 1))
    f = min(max(xs - k, 0.0), 1.0)
    soc_want = plan.soc[k] + f * (plan.soc[k + 1] - plan.soc[k])
    pull = plan.rule.k_soc_w * (soc_want - soc)          # > 0: the generator makes up a battery below its plan
    want = pg + pull
    rpm = None
    if plan.rpm is not None and speed_commanded:
        rpm = float(plan.rpm[k])
        if pull > 0.0:                                    # the set point for what the generator is now asked
            rpm = max(rpm, _steady_speed_rad_s(want, params, plan.rule.torque_frac) / RPM_TO_RAD_S)
    gen = None
    if plan.rpm is not None and plan.rule.regulate_generator:
        gen = want
        if speed_commanded and rpm_now is not None and math.isfinite(rpm_now) and plan.rule.cap_frac > 0.0:
            w_now = rpm_now * RPM_TO_RAD_S
            frac = plan.rule.cap_frac
            if rpm is not None and plan.rule.accel_cap_frac > 0.0 and rpm_now < rpm - plan.rule.accel_band_rpm:
                frac = min(frac, plan.rule.accel_cap_frac)
            gen = min(gen, _generator_w_at_shaft(frac * params.engine.wot_torque_nm * w_now, w_now, params))
        gen = max(gen, 0.0)
    return float(pt.battery_setpoint_for_generator_w(load_w, want, params.bus)), rpm, gen


class Prediction(NamedTuple):
    fuel_kg: float               # raw fuel burnt
    soc_end: float
    fuel_corrected_kg: float     # SOC-corrected at the plan's λ
    rpm: np.ndarray              # per step means
    torque_frac: np.ndarray      # per step means, brake torque / WOT torque
    enrichment_kg: float         # the fuel the full-load enrichment added


def _period(plan: GensetPlan, load, centres, i: int, seen_w: float, soc: float, params: HybridParams, subs: int,
            h: float, flown=None, rpm_now: float | None = None, speed_commanded: bool = True):
    """Control period ``i`` of a replayed flight: its time, the commands :func:`replay_command` gives from the last
    period's mean load and the SOC, and the load at its sub-steps: the planned one interpolated between step
    centres, or ``flown``'s (one value per sub-step; its last value held past its end)."""
    t = i * CONTROL_DT_S
    batt, gov, gen = replay_command(plan, t, seen_w, soc, params, rpm_now, speed_commanded)
    if flown is not None:
        j = min(i * subs, flown.size - subs)
        return t, batt, gov, gen, flown[j:j + subs]
    return t, batt, gov, gen, np.interp(t + (np.arange(subs) + 0.5) * h, centres, load)


def predict(load_w, plan: GensetPlan, params: HybridParams, soc0: float, flown_w=None,
            speed_commanded: bool = True) -> Prediction:
    """The plan flown by :class:`sitl.plant.Powertrain` on the planned load (the step means interpolated between
    step centres at every 0.01-s sub-step: a flown load has no steps),
    the commands of :func:`replay_command` every 0.1 s (from the last period's mean load and the SOC, as a policy
    sees them), the engine started at idle as the plant does. ``flown_w``: the load per 0.01-s sub-step instead
    (:func:`companion.planner.gust_replay_load`: what the load does inside the plan's second). ``speed_commanded``
    False: the engine on its own governor's schedule (:func:`replay_command`)."""
    from sitl.plant import Powertrain
    load = np.asarray(load_w, float)
    flown = None if flown_w is None else np.asarray(flown_w, float)
    ep = params.engine
    trn = Powertrain(params, soc0)
    per = int(round(plan.dt_s / CONTROL_DT_S))
    subs = int(round(CONTROL_DT_S / SUB_DT_S))
    h = CONTROL_DT_S / subs
    n = load.size
    rpm = np.zeros(n)
    tq = np.zeros(n)
    enr = 0.0
    lhv = params.fuel.lhv_j_kg
    seen = 0.0
    centres = (np.arange(n) + 0.5) * plan.dt_s
    for k in range(n):
        for j in range(per):
            t, batt, gov, gen, fine = _period(plan, load, centres, k * per + j, seen, trn.soc, params, subs, h, flown,
                                              trn.omega / RPM_TO_RAD_S, speed_commanded)
            co = trn.substeps(batt, "run", gov, h, gen)
            next(co)
            for i in range(subs):
                co.send(float(fine[i]))
                tf = trn.gov.torque_nm / ep.wot_torque_nm
                f_w = pt.engine_fuel_power_w(trn.gov.torque_nm, trn.omega, ep)
                enr += f_w * (1.0 - 1.0 / pt.enrichment_factor(tf, ep)) * h / lhv
            try:
                co.send(None)
            except StopIteration:
                pass
            seen = trn.last.load_power_w
            rpm[k] += trn.omega / RPM_TO_RAD_S / per
            tq[k] += trn.throttle_pct / 100.0 / per
    corr = opt.corrected_fuel_kg(trn.fuel_used_kg, soc0, trn.soc, params, plan.lam)
    return Prediction(float(trn.fuel_used_kg), float(trn.soc), float(corr), rpm, tq, float(enr))


class FuelTerms(NamedTuple):
    """The fuel of :func:`fuel_terms`' flight split by where it goes, kg (they add up to ``fuel_kg``)."""

    fuel_kg: float
    static_kg: float        # the Willans line at the static optimum's speed for each sub-step's generator output
    speed_kg: float         # friction and P_0g from running at another speed than that optimum (the reserve, the lead)
    kinetic_kg: float       # J ω dω/dt: spinning the engine up (≈ its end minus start kinetic energy / e)
    enrichment_kg: float    # the full-load enrichment
    closed_kg: float        # closed throttle: the Willans line's negative part not burnt (≤ 0)
    corrected_kg: float     # fuel_kg SOC-corrected at the plan's λ


def fuel_terms(load_w, plan: GensetPlan, params: HybridParams, soc0: float, flown_w=None) -> FuelTerms:
    """The flight of :func:`predict` (same load, commands and plant code), one :meth:`sitl.plant.Powertrain.step`
    per 0.01-s sub-step so that every sub-step's torque, speed and generator output are seen, its fuel split into
    :class:`FuelTerms`. The static optimum: for the sub-step's generator output ``G = P_el + R_g I²``, the speed
    ``clip(G / (s T_max − P_0g,n/ω_n), floor, rated)`` (the enrichment knee, :func:`sitl.model.powertrain.
    speed_schedule_rad_s`'s point; the lower envelope of fuel over speed sits on it) and its Willans line.
    ``flown_w``: as :func:`predict`'s."""
    from sitl.plant import Powertrain
    load = np.asarray(load_w, float)
    flown = None if flown_w is None else np.asarray(flown_w, float)
    ep, gp = params.engine, params.generator
    trn = Powertrain(params, soc0)
    per = int(round(plan.dt_s / CONTROL_DT_S))
    subs = int(round(CONTROL_DT_S / SUB_DT_S))
    h = CONTROL_DT_S / subs
    n = load.size
    lhv, e = params.fuel.lhv_j_kg, ep.willans_e
    a = gp.no_load_loss_w / ep.rated_rad_s
    lo, hi = ep.speed_floor_rpm * RPM_TO_RAD_S, ep.rated_rad_s
    knee = ep.enrichment_start_frac * ep.wot_torque_nm - a
    tot = np.zeros(5)                          # static, speed, kinetic, enrichment, closed (J of fuel)
    seen = 0.0
    centres = (np.arange(n) + 0.5) * plan.dt_s
    for k in range(n):
        for j in range(per):
            t, batt, gov, gen, fine = _period(plan, load, centres, k * per + j, seen, trn.soc, params, subs, h, flown,
                                              trn.omega / RPM_TO_RAD_S)
            acc = 0.0
            for i in range(subs):
                w = trn.omega
                out = trn.step(float(fine[i]), h, batt, "run", gov, gen)
                acc += out.load_power_w
                if not trn.engine_on:
                    continue
                torque = trn.gov.torque_nm
                f = pt.engine_fuel_power_w(torque, w, ep)
                g = out.gen_power_w + gp.r_loss_ohm * out.gen_current_a ** 2
                shaft = g + pt.generator_loss_w(0.0, w, ep, gp)
                ws = min(max(g / knee, lo), hi)
                static = (g + a * ws + pt.engine_friction_w(ws, ep)) / e
                speed = (a * (w - ws) + pt.engine_friction_w(w, ep) - pt.engine_friction_w(ws, ep)) / e
                kinetic = (torque * w - shaft) / e
                willans = f / pt.enrichment_factor(torque / ep.wot_torque_nm, ep)
                tot += h * np.array([static, speed, kinetic, f - willans, willans - static - speed - kinetic])
            seen = acc / subs
    corr = opt.corrected_fuel_kg(trn.fuel_used_kg, soc0, trn.soc, params, plan.lam)
    parts = tot / lhv
    return FuelTerms(float(trn.fuel_used_kg), *map(float, parts), float(corr))


# ------------------------------------------------------------------------------------------------ the bound's map
def envelope_samples(params: HybridParams, n_points: int = 401, n_speeds: int = 121) -> tuple[np.ndarray, np.ndarray]:
    """The lower envelope over speed of the engine's fuel power, W, at ``n_points`` generator powers 0..rating, and
    its lower convex hull: :func:`sitl.model.powertrain.engine_fuel_power_w` at the shaft power the generator needs
    (droop generator, P_0g ∝ ω) at every speed the genset can run at (fixed: rated only; variable: ``n_speeds``
    floor..rated) and at the governor's scheduled speed, torque ≤ WOT. Returns ``(powers, hull)``. ValueError if
    some power cannot be made at any speed."""
    ep, gp = params.engine, params.generator
    xs = np.linspace(0.0, gp.rated_power_w, n_points)
    if ep.speed_mode == "fixed":
        omegas = np.array([ep.rated_rad_s])
    else:
        omegas = np.linspace(ep.speed_floor_rpm * RPM_TO_RAD_S, ep.rated_rad_s, n_speeds)
    env = np.full(n_points, np.inf)
    for w in omegas:
        emf = pt.generator_emf_v(float(w), ep, gp)
        for j, p in enumerate(xs):
            if emf * emf < 4.0 * gp.r_droop_ohm * p:
                continue                          # the generator cannot make it at this speed
            t = generator_shaft_w(float(p), float(w), params) / float(w)
            if t > ep.wot_torque_nm:
                continue
            env[j] = min(env[j], pt.engine_fuel_power_w(t, float(w), ep))
    # the governor's own point (85 % torque: the enrichment knee, where the minimum over speed sits) falls between
    # the grid's speeds; up to ≈ 4 W of fuel below them near the rating
    for j, p in enumerate(xs):
        env[j] = min(env[j], pt.steady_fuel_power_w(float(p), params))
    if not np.all(np.isfinite(env)):
        raise ValueError("lower fuel map: some generator power up to the rating cannot be made at any speed")
    return xs, _lower_hull(xs, env)


def _lower_hull(xs, ys):
    pts = []
    for x, y in zip(xs, ys):
        while len(pts) >= 2 and ((pts[-1][1] - pts[-2][1]) * (x - pts[-2][0])
                                 >= (y - pts[-2][1]) * (pts[-1][0] - pts[-2][0])):
            pts.pop()
        pts.append((x, y))
    hx, hy = zip(*pts)
    return np.interp(xs, hx, hy)


def lower_envelope_pwl(params: HybridParams, n_lines: int = 8, n_points: int = 401, n_speeds: int = 121):
    """A convex piecewise-linear curve on or below the engine's fuel power at every speed it can run at, W per W
    of generator electrical power, in the LP's filling form ``(breakpoints, slopes, intercepts)``: ``n_lines`` of
    the supporting lines of :func:`envelope_samples`' hull, chosen greedily where the curve so far lies furthest
    below the hull. A supporting line of a convex curve lies on or below it everywhere: no shift is needed."""
    xs, hull = envelope_samples(params, n_points, n_speeds)
    seg_a = np.diff(hull) / np.diff(xs)
    seg_b = hull[:-1] - seg_a * xs[:-1]
    chosen = {0, seg_a.size - 1}
    while len(chosen) < n_lines:
        s = np.array(sorted(chosen))
        gap = hull - np.max(xs[:, None] * seg_a[None, s] + seg_b[None, s], axis=1)
        j = int(np.argmax(gap))
        if gap[j] <= 1e-9:
            break
        chosen.add(min(j, seg_a.size - 1))
    s = np.array(sorted(chosen))
    a, b = seg_a[s], seg_b[s]
    ka, kb = [a[0]], [b[0]]                    # slopes rise with the index (convex hull); merge equal slopes
    for ai, bi in zip(a[1:], b[1:]):
        if ai <= ka[-1] + 1e-12:
            kb[-1] = max(kb[-1], bi)
            continue
        ka.append(ai)
        kb.append(bi)
    ka, kb = np.array(ka), np.array(kb)
    # breakpoints where consecutive lines cross; a line whose crossings are out of order never attains the max
    while ka.size > 1:
        cross = (kb[:-1] - kb[1:]) / (ka[1:] - ka[:-1])
        bad = np.nonzero(np.diff(cross) <= 0.0)[0]
        if bad.size == 0:
            break
        ka, kb = np.delete(ka, bad[0] + 1), np.delete(kb, bad[0] + 1)
    cross = (kb[:-1] - kb[1:]) / (ka[1:] - ka[:-1])
    # lines crossing outside [0, rating] never attain the max inside it: drop them
    first = int(np.sum(cross <= xs[0]))
    last = ka.size - int(np.sum(cross >= xs[-1]))
    ka, kb = ka[first:last], kb[first:last]
    cross = cross[first:last - 1] if last - 1 > first else np.array([])
    bps = np.concatenate([[xs[0]], cross, [xs[-1]]])
    return bps, ka, kb
