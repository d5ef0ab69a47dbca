"""companion.genset_plan: the engine-speed schedule, its prediction through the plant's powertrain, the replaying
policy (``genset-plan``) and the bound's supporting-line map."""

from __future__ import annotations

import numpy as np
import pytest

from companion import dispatch as dp
from companion import evaluate as ev
from companion import genset_plan as gs
from companion import optimal as opt
from companion import planner as pl
from sitl.model import missions as ms
from sitl.model import params as P
from sitl.model import powertrain as pt
from sitl.model.params import WindParams


def _straight(length_m=600.0) -> ms.Mission:
    """Climb, out and back at 10 m/s, a hover: the planner's test mission (tests/companion/test_plan.py)."""
    wps = (ms.Waypoint(0.0, 0.0, -10.0, ms.CLIMB_SPEED_M_S, 5.0), ms.Waypoint(length_m, 0.0, -10.0, 10.0, 5.0),
           ms.Waypoint(0.0, 0.0, -10.0, 10.0, 0.0))
    return pl.nominal_mission(ms.Mission("T", 0.0, wps, 10.0, WindParams((0.0, 0.0, 0.0), 0.0), None, 10.0, 0))


def _corrected_l(f, params, lam):
    return opt.corrected_fuel_kg(f.fuel_used_kg, f.soc_start, f.soc_end, params, lam) / params.fuel.density_kg_l


@pytest.fixture(scope="module")
def planned_flight():
    """The variable-speed plan of the short mission, its genset plan on the plan's own 1-s load, that plan's
    prediction and the plan flown by the ``genset-plan`` policy."""
    p = P.variable_speed()
    r = pl.plan(_straight(), p)
    load = np.asarray(r.schedule["load_w"], float)
    g = gs.genset_plan(load, p, 0.8)
    pred = gs.predict(load, g, p, 0.8)
    forecast = ev.forecast_load(r.planned, p)
    flown = ev.fly(r.planned, p, dp.GensetPlanned(plan=g), 0.8, forecast)
    return p, r, g, pred, forecast, flown


def test_the_replayed_schedule_lands_on_its_prediction(planned_flight):
    # the plan flown on the plant (calm air) against its prediction through the powertrain: on the flown 1-s load
    # within 1 % (what is left is the sub-second load the 1-s means smooth); on the planned load within the load
    # model's own error (the flown load energy over the planned one, +1.4 % here: tracking transients) plus that 1 %
    p, r, g, pred, _, flown = planned_flight
    got = _corrected_l(flown, p, g.lam)
    on_flown = gs.predict(flown.trace["load_w"], g, p, 0.8).fuel_corrected_kg / p.fuel.density_kg_l
    assert abs(got / on_flown - 1.0) < 0.01, (got, on_flown)
    want = pred.fuel_corrected_kg / p.fuel.density_kg_l
    load_err = flown.load_energy_j / (float(np.sum(g.load_w)) * g.dt_s) - 1.0
    assert abs(got / want - 1.0) < abs(load_err) + 0.01, (got, want, load_err)
    # the governor followed the plan's set points: the flown 1-s rpm within 150 rpm of them once off idle (the PI
    # tracks the ramps; 150 rpm ≈ 3 % of the speed), on the cruise seconds
    rpm = flown.trace["engine_rpm"][10:len(g.rpm) - 10]
    assert np.median(np.abs(rpm - g.rpm[10:len(g.rpm) - 10])) < 150.0
    # plan.json's prediction is this one (the same functions on the same load)
    assert abs(r.predicted_planned["fuel_corrected_l"] - want) < 1e-9
    assert r.predicted_planned["fuel_corrected_static_l"] < r.predicted_planned["fuel_corrected_l"]


def test_the_schedule_saves_the_governors_transients(planned_flight):
    # on the same load and battery plan, the governor's own schedule (85 % torque, its set point at once, the
    # generator never capped) burns more through the powertrain than the planned set points with the caps: its
    # enrichment is the transient cost the static map misses
    p, r, g, pred, _, _ = planned_flight
    load = g.load_w
    plain = gs.genset_plan(load, p, 0.8, rule=gs.ScheduleRule(torque_frac=0.85, lead_s=0, ramp_rpm_s=1e9,
                                                              cap_frac=0.0, accel_cap_frac=0.0))
    plain_pred = gs.predict(load, plain, p, 0.8)
    assert plain_pred.enrichment_kg > 2.0 * pred.enrichment_kg
    assert plain_pred.fuel_corrected_kg > pred.fuel_corrected_kg


def test_no_policy_flown_beats_the_bound(planned_flight):
    # the bound (supporting lines of the engine-speed envelope, lossless battery) below the planned genset flown
    # with its schedule and below the online policies on the same flight (the 0.1 % margin)
    p, r, g, _, forecast, flown = planned_flight
    bound = r.bound["fuel_l"]
    assert _corrected_l(flown, p, g.lam) > bound * (1.0 - 0.001)
    f = ev.fly(r.planned, p, dp.make_policy("genset-plan"), 0.8, forecast)     # planned on the forecast itself
    lam, lam_s = opt.end_energy_prices(f.trace["load_w"], 1.0, p, 0.8)
    c = opt.corrected_fuel_kg(f.fuel_used_kg, f.soc_start, f.soc_end, p, lam, lam_s) / p.fuel.density_kg_l
    assert c > bound * (1.0 - 0.001), (c, bound)
    # the DP bound over time × engine speed (companion.genset_bound), beside the LP's: below both flights at its own
    # λ (weak duality, no margin), within 1 % of the LP's (it prices the R0 loss and the flywheel, not the SOC window)
    dp_l = r.bound["dp_fuel_l"]
    rho = p.fuel.density_kg_l
    for fl in (flown, f):
        e = opt.battery_chem_energy_j(fl.soc_end, fl.soc_start, p)
        assert fl.fuel_used_kg / rho + r.bound["dp_lam"] * e / p.fuel.lhv_j_kg / rho > dp_l
    assert abs(dp_l / bound - 1.0) < 0.01, (dp_l, bound)
    assert r.bound["dp_gap_pct"] > 0.0
    # for the flights through the DC-DC (both of these are) the converter's losses priced: at or above the bound for
    # every flight, below both flights at its own λ, and the planner's gap to it smaller
    dcdc = r.bound["dp_dcdc_fuel_l"]
    assert dcdc >= dp_l
    for fl in (flown, f):
        e = opt.battery_chem_energy_j(fl.soc_end, fl.soc_start, p)
        assert fl.fuel_used_kg / rho + r.bound["dp_dcdc_lam"] * e / p.fuel.lhv_j_kg / rho > dcdc
    assert 0.0 < r.bound["dp_dcdc_gap_pct"] < r.bound["dp_gap_pct"]
    # the gaps are taken at the plan's own SOC price λ_f, at which its prediction is corrected: g(λ_f) is below both
    # flights corrected at λ_f too, and the gap is the prediction over it
    lam_f = r.bound["plan_lam"]
    for key in ("dp_fuel_at_plan_lam_l", "dp_dcdc_fuel_at_plan_lam_l"):
        for fl in (flown, f):
            e = opt.battery_chem_energy_j(fl.soc_end, fl.soc_start, p)
            assert fl.fuel_used_kg / rho + lam_f * e / p.fuel.lhv_j_kg / rho > r.bound[key], key
    pred = r.predicted_planned["fuel_corrected_l"]
    assert abs(r.bound["dp_dcdc_gap_pct"] - 100.0 * (pred / r.bound["dp_dcdc_fuel_at_plan_lam_l"] - 1.0)) < 1e-9


def test_the_set_points_lead_a_load_rise_on_the_ramp():
    p = P.variable_speed()
    gen = np.concatenate([np.full(20, 900.0), np.full(20, 2200.0)])
    rule = gs.ScheduleRule()
    rpm = gs.speed_setpoints_rpm(gen, p, 1.0, rule)
    low, high = rpm[0], rpm[-1]
    assert high > low + 1500.0                                  # 2.2 kW needs well above the floor
    # at the rise the set point is already at the high speed, reached on ≤ 500 rpm/s from lead_s + its ramp before
    assert rpm[20 - rule.lead_s] == pytest.approx(high)
    assert np.all(np.diff(rpm[:20]) <= rule.ramp_rpm_s + 1e-9)
    first = int(np.argmax(rpm > low + 1e-6))
    assert first <= 20 - rule.lead_s - int((high - low) // rule.ramp_rpm_s)
    # at the set point the planned shaft torque is the rule's fraction of WOT (the reserve below the 85 % knee)
    w = high * P.RPM_TO_RAD_S
    assert gs.generator_shaft_w(2200.0, w, p) / w / p.engine.wot_torque_nm == pytest.approx(rule.torque_frac,
                                                                                              abs=1e-3)


def test_the_smoothed_generator_power_keeps_the_battery_in_its_limits_and_saves(planned_flight):
    # the LP's generator power averaged over the rule's window, the battery taking the difference: the load is
    # served (bus balance on the planning battery), the battery within its C-rates and its SOC window, the SOC the
    # planning battery's integral; through the plant's powertrain it burns less than the LP's own second-by-second
    # power (the set point rises earlier and less often: measured on this plan 34.54 against 34.78 mL)
    p, r, g, pred, _, _ = planned_flight
    load = g.load_w
    lp = opt.optimal_dispatch_lp(load, 1.0, p, 0.8)
    gs_w, batt_w, soc = gs.smooth_generator(load, lp.generator_power_w, p, 0.8, 1.0, gs.ScheduleRule().smooth_s)
    bat = opt.planning_battery(p, 0.8)
    bus = np.where(batt_w >= 0.0, batt_w * bat.eta_conv, batt_w / bat.eta_conv)
    assert np.allclose(gs_w + bus, load)
    assert np.all(bus <= bat.pd_max_bus_w + 1e-9) and np.all(-bus <= bat.pc_max_bus_w + 1e-9)
    assert p.battery.soc_min <= soc.min() and soc.max() <= p.battery.soc_max
    assert np.array_equal(g.generator_w, gs_w) and np.array_equal(g.soc, soc)        # the plan flies the smoothed one
    unsmoothed = gs.genset_plan(load, p, 0.8, rule=gs.ScheduleRule(smooth_s=0.0))
    assert np.array_equal(unsmoothed.generator_w, lp.generator_power_w)
    assert pred.fuel_corrected_kg < gs.predict(load, unsmoothed, p, 0.8).fuel_corrected_kg
    assert gs.smooth_generator(load, lp.generator_power_w, p, 0.8, 1.0, 1.0) is None          # a window of one step


@pytest.mark.parametrize("preset", ["default", "affine_map"])
def test_a_fixed_speed_genset_is_unaffected(preset):
    # no set points (the governor holds its rated speed), the policy commands none, the plan's prediction stays the
    # static one and its schedule's rpm is the rated speed
    p = P.PRESETS[preset]()
    assert gs.speed_setpoints_rpm(np.full(5, 1500.0), p) is None
    load = np.full(30, 1800.0)
    g = gs.genset_plan(load, p, 0.8)
    assert g.rpm is None
    pol = dp.GensetPlanned(plan=g)
    pol.reset(p, 0.8, load)
    obs = dp.Observation(3.0, 0.1, 1800.0, 1800.0, 0.0, 0.8, 48.0, 48.0, 8000.0, True, 1.0, 20.0)
    assert pol.engine_command(obs) == ("run", None) and pol.generator_setpoint(obs) is None
    sched = pl.genset_schedule(pl.Profile(np.arange(30.0), load, np.zeros(30), np.full(30, 20.0), 0.0), p, 0.8)
    assert "fuel_dynamic_corrected_kg" not in sched
    assert np.allclose(sched["engine_rpm"], p.engine.rated_rpm)


@pytest.mark.parametrize("preset", ["variable_speed", "default"])
def test_the_bound_map_lies_under_the_plant_and_hugs_the_envelope(preset):
    # the supporting lines never exceed the steady fuel power at any speed the genset runs at (checked on the
    # plant's own scheduled map and on the envelope's hull); 8 of them (the LP's size as before) sit within 25 W of
    # the hull everywhere and 5 W on average at cruise power, 0.9-2.3 kW (the old 8 secants, shifted by their
    # largest excess, sat ~39 W under it there on the variable-speed genset: 0.4 % of the fuel)
    p = P.PRESETS[preset]()
    bps, slopes, intercepts = gs.lower_envelope_pwl(p)
    assert slopes.size == 8
    assert np.all(np.diff(slopes) > 0.0) and bps[0] == 0.0 and bps[-1] == p.generator.rated_power_w
    xs, hull = gs.envelope_samples(p)
    f = opt.pwl_fuel_power_w(xs, (bps, slopes, intercepts))
    assert np.all(f <= hull + 1e-6)
    steady = np.array([pt.steady_fuel_power_w(float(x), p) for x in xs])
    assert np.all(f <= steady + 1e-6)
    cruise = (xs > 900.0) & (xs < 2300.0)
    assert float(np.max(hull - f)) < 25.0 and float(np.mean((hull - f)[cruise])) < 5.0
    # the LP's filling form (breakpoint values joined) is the same curve as the lines' maximum
    fb = np.interp(xs, bps, np.concatenate([slopes * bps[:-1] + intercepts, [slopes[-1] * bps[-1] + intercepts[-1]]]))
    assert np.allclose(fb, f, atol=1e-6)


def test_the_fuel_terms_add_up_to_the_predicted_flight():
    # fuel_terms flies predict's flight one sub-step at a time: the same fuel (the plant's own code), and its terms
    # add up to it exactly; the 82 %-torque reserve runs the engine faster than the static optimum (speed term > 0)
    p = P.variable_speed()
    load = np.concatenate([np.full(15, 1400.0), np.full(10, 2200.0), np.full(15, 1000.0), np.full(10, 1600.0)])
    g = gs.genset_plan(load, p, 0.8)
    pred = gs.predict(load, g, p, 0.8)
    ft = gs.fuel_terms(load, g, p, 0.8)
    assert ft.fuel_kg == pytest.approx(pred.fuel_kg, rel=1e-9)
    assert ft.static_kg + ft.speed_kg + ft.kinetic_kg + ft.enrichment_kg + ft.closed_kg == pytest.approx(ft.fuel_kg,
                                                                                                         rel=1e-9)
    assert ft.speed_kg > 0.002 * ft.fuel_kg and ft.enrichment_kg >= 0.0 and ft.closed_kg <= 1e-12
    assert abs(ft.kinetic_kg) < 0.002 * ft.fuel_kg      # the engine ends near where it started: ½Jω² ≈ 0.4 kJ


def test_the_converter_holding_the_generator_power_keeps_the_load_steps_off_the_engine(planned_flight):
    # a load that steps every 0.1 s about the planned 1-s load (185 W RMS, M2's replayed gusts' size; seeded), flown
    # through the powertrain with the plan's commands: with the battery setpoint held per period every step reaches
    # the governor, with the converter holding the generator's power (the default on this genset) the battery takes
    # it; the enrichment falls by more than half and the corrected fuel falls (measured 0.11 against 0.96 mL of
    # enrichment, 34.43 against 35.41 mL corrected)
    p, r, g, _, _, _ = planned_flight
    load = g.load_w
    rng = np.random.default_rng(7)
    steps = rng.normal(0.0, 185.0, load.size * 10)
    fine = np.repeat(load, 100) + np.repeat(steps, 10)
    held = gs.genset_plan(load, p, 0.8, rule=gs.ScheduleRule(regulate_generator=False))
    assert g.rule.regulate_generator and np.array_equal(held.generator_w, g.generator_w)
    on = gs.predict(load, g, p, 0.8, fine)
    off = gs.predict(load, held, p, 0.8, fine)
    assert on.enrichment_kg < 0.5 * off.enrichment_kg
    assert on.fuel_corrected_kg < off.fuel_corrected_kg
    # the acceleration cap: without it the governor's spin-up in these steps is paid in enrichment
    free = gs.predict(load, g._replace(rule=g.rule._replace(accel_cap_frac=0.0)), p, 0.8, fine)
    assert on.enrichment_kg < free.enrichment_kg
    obs = dp.Observation(30.0, 0.1, 1800.0, 1800.0, 0.0, 0.8, 48.0, 48.0, 5000.0, True, 1.0, 20.0)
    pol = dp.GensetPlanned(plan=g)
    pol.reset(p, 0.8, load)
    batt, rpm, gen = gs.replay_command(g, 30.0, 1800.0, 0.8, p)
    assert pol.generator_setpoint(obs) == gen and pol.dispatch(obs) == batt
    # the battery setpoint a battery-only link flies is the same command: the load less that generator power
    eta = p.bus.converter_eff
    assert gen == pytest.approx(1800.0 - (batt * eta if batt >= 0.0 else batt / eta))
    # an engine below its set point is asked no more than the rule's share of WOT torque at its present speed (the
    # battery takes the rest; the governor then brings it up out of the enrichment)
    # (within accel_band_rpm of the set point cap_frac; further below, while the governor accelerates it, the
    # smaller accel_cap_frac: its acceleration torque comes on top of the load's)
    wot = p.engine.wot_torque_nm
    slow = 4200.0
    w = slow * P.RPM_TO_RAD_S
    b_slow, _, capped = gs.replay_command(g, 30.0, 1800.0, 0.8, p, slow)
    assert rpm - slow > g.rule.accel_band_rpm and capped < gen
    assert gs.generator_shaft_w(capped, w, p) == pytest.approx(g.rule.accel_cap_frac * wot * w, rel=1e-3)
    # the battery setpoint (a link without the set point, whose engine follows the load it sees) is not capped
    assert b_slow == batt
    # inside the band: cap_frac only (above the acceleration cap's power at that speed)
    near = rpm - 0.5 * g.rule.accel_band_rpm
    w = near * P.RPM_TO_RAD_S
    _, _, capped = gs.replay_command(g, 30.0, 1800.0, 0.8, p, near)
    shaft = gs.generator_shaft_w(capped, w, p)
    assert g.rule.accel_cap_frac * wot * w * 1.001 < shaft <= g.rule.cap_frac * wot * w * 1.001


def test_without_a_speed_set_point_the_plan_flies_on_the_engines_own_schedule(planned_flight):
    # a link that carries run / idle / stop only (ArduPilot's generator aux function): genset-plan sends no set point
    # and does not cap the generator at the present speed (the governor's schedule sets the speed from what the
    # generator is asked, at 85 % of WOT; a cap at 84 % would walk both down to the floor); plan.json holds the
    # prediction for that flight beside the scheduled one
    p, r, g, pred, _, _ = planned_flight
    batt, rpm, gen = gs.replay_command(g, 30.0, 1800.0, 0.8, p, 4200.0)
    b_own, rpm_own, gen_own = gs.replay_command(g, 30.0, 1800.0, 0.8, p, 4200.0, speed_commanded=False)
    assert rpm is not None and rpm_own is None
    assert gen_own > gen and b_own == batt                   # no cap; the battery setpoint is the same command
    pol = dp.GensetPlanned(plan=g)
    pol.reset(p, 0.8, g.load_w)
    pol.speed_commanded = False
    obs = dp.Observation(30.0, 0.1, 1800.0, 1800.0, 0.0, 0.8, 48.0, 48.0, 4200.0, True, 1.0, 20.0)
    assert pol.engine_command(obs) == ("run", None) and pol.generator_setpoint(obs) == gen_own
    own = gs.predict(g.load_w, g, p, 0.8, speed_commanded=False)
    # the schedule's set points and the generator's caps save its enrichment: the own governor's flight burns more
    # (by less than 2 % on this plan)
    assert pred.fuel_corrected_kg < own.fuel_corrected_kg < 1.02 * pred.fuel_corrected_kg
    planned = r.predicted_planned
    rho = p.fuel.density_kg_l
    assert planned["fuel_corrected_own_governor_l"] == pytest.approx(
        planned["fuel_corrected_l"] + (own.fuel_corrected_kg - pred.fuel_corrected_kg) / rho, abs=1e-9)


def test_companion_run_compares_with_the_prediction_for_the_engine_it_flew():
    from companion.summary import _plan_keys
    plan = {"predicted": {"planned": {"fuel_corrected_l": 0.1246, "fuel_corrected_own_governor_l": 0.1249,
                                      "path_time_s": 470.7}}, "time_rule": {"kind": "free"}}
    sched = _plan_keys(plan, 0.1234, speed_commanded=True)
    own = _plan_keys(plan, 0.1234, speed_commanded=False)
    assert sched["plan_prediction"] == "scheduled" and sched["plan_predicted_fuel_corrected_l"] == 0.1246
    assert own["plan_prediction"] == "own-governor" and own["plan_predicted_fuel_corrected_l"] == 0.1249
    assert own["plan_flown_vs_predicted_pct"] == pytest.approx(100.0 * (0.1234 - 0.1249) / 0.1249)
    # a fixed-speed plan has no own-governor prediction: the one prediction stands
    del plan["predicted"]["planned"]["fuel_corrected_own_governor_l"]
    assert _plan_keys(plan, 0.1234, speed_commanded=False)["plan_prediction"] == "scheduled"


def test_companion_run_compares_with_the_prediction_for_the_lateral_law_it_flew():
    from companion.summary import _plan_keys
    planned = {"fuel_corrected_l": 1.2753, "fuel_corrected_lqr_aware_l": 1.2474,
               "fuel_corrected_own_governor_l": 1.2900, "fuel_corrected_own_governor_lqr_aware_l": 1.2621}
    plan = {"predicted": {"planned": planned}, "time_rule": {"kind": "free"}}
    law = _plan_keys(plan, 1.2402, lateral="lqr-aware")
    assert (law["plan_prediction_lateral"], law["plan_predicted_fuel_corrected_l"]) == ("lqr-aware", 1.2474)
    own = _plan_keys(plan, 1.2402, speed_commanded=False, lateral="lqr-aware")
    assert (own["plan_prediction"], own["plan_predicted_fuel_corrected_l"]) == ("own-governor", 1.2621)
    # the vehicle's own position controller: the cascade's prediction (as companion evaluate flies the plan)
    veh = _plan_keys(plan, 1.2645, lateral="vehicle")
    assert (veh["plan_prediction_lateral"], veh["plan_predicted_fuel_corrected_l"]) == ("cascade", 1.2753)
    # a law the plan does not predict, or a plan written before it predicted one: the cascade's, and it says so
    assert _plan_keys(plan, 1.2402, lateral="lqr-blind")["plan_prediction_lateral"] == "cascade"
    del planned["fuel_corrected_lqr_aware_l"]
    old = _plan_keys(plan, 1.2402, lateral="lqr-aware")
    assert (old["plan_prediction_lateral"], old["plan_predicted_fuel_corrected_l"]) == ("cascade", 1.2753)
