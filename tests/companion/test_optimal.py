"""Clairvoyant dispatch (companion/optimal.py): LP vs DP, constraints, infeasibility, LIMITS regression guard."""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import pytest

from companion import optimal as o
from sitl.model import params as P
from sitl.model import powertrain as pt

SOC0 = 0.80


def hover_turns_load(n: int, seed: int = 0, peak_w: float = 350.0, hi_w: float = 2450.0) -> np.ndarray:
    """1-s bus load: alternating 120-s hover (1.82 kW, CAM §3.2) and cruise (1.48 kW) blocks, a 12-s turn (+peak_w)
    every minute, N(0, 120 W) noise; clipped to [300, hi_w] W."""
    rng = np.random.default_rng(seed)
    t = np.arange(n)
    base = np.where((t // 120) % 3 == 0, 1820.0, 1480.0)
    turns = np.where((t % 60) < 12, peak_w, 0.0)
    return np.clip(base + turns + rng.normal(0.0, 120.0, n), 300.0, hi_w)


def saving_pct(params, load, res) -> float:
    b1 = o.generator_only_fuel_kg(load, 1.0, params)
    return 100.0 * (b1 - res.fuel_kg) / b1


# ----------------------------------------------------------------------------------------------------- fuel map
def test_pwl_is_convex_secant_envelope_of_the_plant_map():
    p = P.default()
    bps, slopes, icpt = o.fuel_map_pwl(p, 8)
    assert bps[0] == 0.0 and bps[-1] == p.generator.rated_power_w and slopes.size == 8
    assert np.all(np.diff(slopes) >= 0.0)
    xs = np.linspace(0.0, p.generator.rated_power_w, 101)
    f = np.array([pt.steady_fuel_power_w(x, p) for x in xs])
    fit = o.pwl_fuel_power_w(xs, (bps, slopes, icpt))
    # secants of a convex map lie on or above it; 1e-9 relative is rounding
    assert np.all(fit >= f * (1.0 - 1e-9))
    fb = np.array([pt.steady_fuel_power_w(x, p) for x in bps])
    np.testing.assert_allclose(o.pwl_fuel_power_w(bps, (bps, slopes, icpt)), fb, rtol=1e-12)
    # affine map (LIMITS T5 a): one slope, 1/e
    _, s_aff, _ = o.fuel_map_pwl(P.affine_map(), 8)
    np.testing.assert_allclose(s_aff, 1.0 / p.engine.willans_e, rtol=1e-9)


def test_nonconvex_map_raises():
    p = P.default()
    with pytest.raises(ValueError, match="not convex"):
        o.fuel_map_pwl(p, 8, fuel_power_w=lambda x: 1800.0 + 5.0 * x - 8e-4 * x * x)


# ----------------------------------------------------------------------------------------------------- LP
def test_affine_map_optimum_saves_nothing():
    """LIMITS regression guard: on map (i)/(a), |OPT saving vs generator-only| ≤ 0.05 %."""
    p = P.affine_map()
    load = hover_turns_load(600, seed=1)
    res = o.optimal_dispatch_lp(load, 1.0, p, SOC0)
    s = saving_pct(p, load, res)
    print(f"affine map, 600 s: saving {s:.4f} %")
    assert abs(s) <= 0.05


@pytest.mark.parametrize("preset", ["default", "variable_speed"])
def test_convex_curved_map_optimum_saves_at_least_zero(preset):
    p = P.PRESETS[preset]()
    load = hover_turns_load(600, seed=2)
    res = o.optimal_dispatch_lp(load, 1.0, p, SOC0)
    s = saving_pct(p, load, res)
    print(f"{preset}: saving {s:.4f} %")
    assert s >= -1e-7           # generator-only is feasible for the LP; 1e-7 % covers HiGHS's tolerances


def test_lp_solution_respects_every_constraint():
    p = P.variable_speed()
    load = hover_turns_load(600, seed=3, peak_w=900.0, hi_w=3200.0)    # peaks above the 2.5 kW rating
    assert load.max() > p.generator.rated_power_w
    res = o.optimal_dispatch_lp(load, 1.0, p, SOC0)
    bp, eta = p.battery, p.bus.converter_eff
    ocv = pt.ocv_v(SOC0, bp)
    p_dis = (ocv - bp.r0_ohm * bp.max_discharge_a) * bp.max_discharge_a
    p_chg = (ocv + bp.r0_ohm * bp.max_charge_a) * bp.max_charge_a
    tol_w = 1e-6               # HiGHS primal feasibility 1e-7 on W-scale rows
    assert res.status == "optimal"
    assert np.all(res.soc >= bp.soc_min - 1e-9) and np.all(res.soc <= bp.soc_max + 1e-9)
    assert res.soc[-1] >= SOC0 - 1e-9
    assert np.all(res.battery_power_w <= p_dis + tol_w) and np.all(res.battery_power_w >= -p_chg - tol_w)
    assert np.all(res.generator_power_w >= -tol_w)
    assert np.all(res.generator_power_w <= p.generator.rated_power_w + tol_w)
    bus = np.where(res.battery_power_w > 0, eta * res.battery_power_w, res.battery_power_w / eta)
    np.testing.assert_allclose(res.generator_power_w + bus, load, atol=1e-5)
    # SOC follows the planning model's energy balance
    e_per = bp.capacity_ah * 3600.0 * ocv
    eta_b = 1.0 - (bp.r0_ohm + bp.r1_ohm) * bp.max_charge_a / ocv
    chem = np.where(bus > 0, bus / (eta * eta_b), bus * eta * eta_b)
    np.testing.assert_allclose(np.diff(res.soc), -chem / e_per, atol=1e-9)
    # the battery really carried the over-rating peaks
    over = load > p.generator.rated_power_w
    assert np.all(res.battery_power_w[over] > 0.0)


def test_ramp_limit_holds_and_costs_little():
    """LIMITS T5 g-h: a 300 W/s generator ramp moves the optimum by ≤ 0.06 pp; here it must hold exactly."""
    p = P.variable_speed()
    load = hover_turns_load(600, seed=10)
    free = o.optimal_dispatch_lp(load, 1.0, p, SOC0)
    ramp = o.optimal_dispatch_lp(load, 1.0, p, SOC0, ramp_w_per_s=100.0)
    assert np.max(np.abs(np.diff(ramp.generator_power_w))) <= 100.0 + 1e-5
    assert np.max(np.abs(np.diff(load))) > 300.0          # the load itself breaks the ramp
    extra = 100.0 * (ramp.fuel_kg - free.fuel_kg) / free.fuel_kg
    print(f"ramp 100 W/s costs {extra:.4f} %")
    assert -1e-7 <= extra <= 0.5     # a restriction cannot save; 0.5 % is a loose sanity cap (LIMITS: ≤ 0.06 pp)


def test_lp_and_dp_agree_within_grid_resolution():
    """Same planning model and PWL map. The DP's plan is feasible for the LP (a restriction: grid controls, SOC band),
    so DP ≥ LP up to solver tolerance; u = 0 is a control, so DP stays near generator-only at worst: the gap lies in
    [0, ~LP saving]. Resolution here: SOC band 0.75-0.85 (the LP moves < 2 % SOC) on 1601 points (6.25e-5 SOC ≈ 53 J
    spacing), 161 controls (Δu ≈ 15 W bus-side). Measured gap 0.001-0.007 % on seeds 4/8/9 (0.04-0.06 % with 2001
    points over the full window and 81 controls): bound 0.02 %, ≈ 3× the worst measured."""
    p = P.variable_speed()
    load = hover_turns_load(300, seed=4)
    lp = o.optimal_dispatch_lp(load, 1.0, p, SOC0)
    span = (0.75, 0.85)
    assert span[0] < lp.soc.min() and lp.soc.max() < span[1]       # the band does not cut the LP optimum
    dp = o.optimal_dispatch_dp(load, 1.0, p, SOC0, soc_grid_n=1601, n_controls=161, soc_span=span)
    gap = 100.0 * (dp.fuel_kg - lp.fuel_kg) / lp.fuel_kg
    lp_saving = saving_pct(p, load, lp)
    print(f"LP {lp.fuel_kg * 1e3:.4f} g, DP {dp.fuel_kg * 1e3:.4f} g, gap {gap:.4f} %, LP saving {lp_saving:.4f} %")
    assert gap >= -1e-6
    assert gap <= 0.02
    assert gap < lp_saving          # the DP found part of the curvature gain, not just generator-only
    assert dp.soc[-1] >= SOC0 - 1e-9
    assert np.all(dp.soc >= span[0] - 1e-12) and np.all(dp.soc <= span[1] + 1e-12)


def test_dp_runs_on_a_nonconvex_map():
    """The plant's own map through fuel_power_curve, plus a restart-like concave kink the LP refuses."""
    p = P.default()
    load = hover_turns_load(120, seed=5)
    curve = o.fuel_power_curve(p)
    kinked = lambda x: curve(x) + 300.0 * np.sqrt(np.maximum(x, 0.0) / 2500.0)  # noqa: E731  (concave add-on)
    dp = o.optimal_dispatch_dp(load, 1.0, p, SOC0, soc_grid_n=1001, n_controls=61, fuel_map=kinked)
    b1 = float(np.sum(kinked(load))) / p.fuel.lhv_j_kg
    assert np.isfinite(dp.fuel_kg) and dp.soc[-1] >= SOC0 - 1e-9
    assert dp.fuel_kg <= b1 * (1.0 + 1e-3)     # u = 0 is a control; 0.1 % allows for cost-to-go interpolation


# ------------------------------------------------------------------------------------------------ infeasibility
def test_battery_too_small_raises():
    p = P.default()
    load = np.full(1800, 3000.0)        # 500 W over the rating for 30 min ≈ 0.94 MJ > the 0.51 MJ above soc_min
    with pytest.raises(ValueError, match="battery too small.*SOC window"):
        o.optimal_dispatch_lp(load, 1.0, p, SOC0)
    with pytest.raises(ValueError, match="battery too small"):
        o.optimal_dispatch_dp(load, 1.0, p, SOC0)


def test_generator_below_load_raises():
    p = replace(P.default(), generator=replace(P.default().generator, rated_power_w=1000.0))
    load = np.full(60, 4000.0)          # > 1000 W rating + ≈ 2.2 kW battery discharge limit
    with pytest.raises(ValueError, match="generator rating"):
        o.optimal_dispatch_lp(load, 1.0, p, SOC0)


def test_unreachable_end_soc_raises():
    p = P.default()
    load = np.full(60, p.generator.rated_power_w)   # no spare generator power to charge with
    with pytest.raises(ValueError, match="charge-sustaining"):
        o.optimal_dispatch_lp(load, 1.0, p, SOC0, soc_end_min=SOC0 + 0.01)


# ----------------------------------------------------------------------------------------------- SOC correction
def test_corrected_fuel_rule():
    p = P.default()
    assert o.corrected_fuel_kg(0.1, 0.8, 0.8, p) == pytest.approx(0.1, rel=1e-12)
    assert o.corrected_fuel_kg(0.1, 0.8, 0.7, p) > 0.1 > o.corrected_fuel_kg(0.1, 0.8, 0.9, p)
    s0 = o.default_equivalence(p)
    assert 4.0 < s0 < 6.0           # CAM §4: s0 ≈ 1/(η_g e η_chg) ≈ 5.2
    # a plan allowed to deplete 1 % SOC, charged back at the optimum's λ, is no better than charge sustaining
    # (convexity of fuel in the end energy); 1e-4 relative covers OCV(SOC) vs the LP's fixed OCV(SOC0)
    load = hover_turns_load(300, seed=6)
    cs = o.optimal_dispatch_lp(load, 1.0, p, SOC0)
    dep = o.optimal_dispatch_lp(load, 1.0, p, SOC0, soc_end_min=SOC0 - 0.01)
    assert dep.fuel_kg < cs.fuel_kg
    assert 4.0 < cs.lam < 6.0
    corr = o.corrected_fuel_kg(dep.fuel_kg, SOC0, dep.soc[-1], p, equivalence=cs.lam)
    assert corr >= cs.fuel_kg * (1.0 - 1e-4)


# ------------------------------------------------------------------------------------------------------- timing
def test_one_hour_one_second_profile_solves():
    load = hover_turns_load(3600, seed=7)
    out = []
    for preset in ("default", "affine_map"):
        p = P.PRESETS[preset]()
        t0 = time.perf_counter()
        res = o.optimal_dispatch_lp(load, 1.0, p, SOC0)
        out.append(f"{preset}: {time.perf_counter() - t0:.2f} s, {res.fuel_kg * 1e3:.1f} g, "
                   f"saving {saving_pct(p, load, res):.4f} %")
        assert res.battery_power_w.size == 3600 and res.soc[-1] >= SOC0 - 1e-9
    print("1-h LP: " + "; ".join(out))


# ------------------------------------------------------------------------- receding-horizon pieces (mpc policy)
def test_variable_steps_equal_the_uniform_lp_when_uniform():
    """An array of equal step lengths is the scalar case: same fuel and plan to solver tolerance."""
    p = P.default()
    load = hover_turns_load(200, seed=2)
    a = o.optimal_dispatch_lp(load, 1.0, p, SOC0)
    b = o.optimal_dispatch_lp(load, np.ones(load.size), p, SOC0)
    assert abs(a.fuel_kg - b.fuel_kg) < 1e-9
    assert np.max(np.abs(a.soc - b.soc)) < 1e-6


def test_coarse_blocks_change_the_fuel_little():
    """Ten 1-s steps merged into one 10-s step of their mean load: the same energy and a coarser plan. The PWL map
    is convex, so merging can only lower the fuel (Jensen); the loss of detail on this profile (N(0, 120 W) noise) is
    bounded by ½F''·Var over the block, well below 0.5 %."""
    p = P.variable_speed()
    load = hover_turns_load(600, seed=3)
    fine = o.optimal_dispatch_lp(load, 1.0, p, SOC0)
    coarse = o.optimal_dispatch_lp(load.reshape(-1, 10).mean(axis=1), 10.0, p, SOC0)
    assert coarse.fuel_kg <= fine.fuel_kg + 1e-9
    assert 100.0 * (fine.fuel_kg - coarse.fuel_kg) / fine.fuel_kg < 0.5


def test_terminal_price_at_lambda_is_the_lagrangian_of_the_charge_sustaining_lp():
    """Pricing the end energy at the dual λ of the charge-sustaining bound is that LP's Lagrangian: by strong
    duality its value (fuel − λ·E_N, in J) equals the bound's (it is degenerate in E_N, so the end SOC itself may
    land anywhere in a flat range). A price above λ ends at or above SOC0 (less a planning-model sliver), below it
    ends lower."""
    p = P.variable_speed()
    load = hover_turns_load(300, seed=5)
    cs = o.optimal_dispatch_lp(load, 1.0, p, SOC0)
    assert cs.lam > 0
    bat = o.planning_battery(p, SOC0, None)
    lhv = p.fuel.lhv_j_kg

    def lagrangian(r):
        return r.fuel_kg * lhv - cs.lam * r.soc[-1] * bat.e_per_soc_j

    pr = o.optimal_dispatch_lp(load, 1.0, p, SOC0, terminal_price=cs.lam)
    assert abs(lagrangian(pr) - lagrangian(cs)) < 1e-6 * abs(lagrangian(cs))
    hi = o.optimal_dispatch_lp(load, 1.0, p, SOC0, terminal_price=1.05 * cs.lam)
    lo = o.optimal_dispatch_lp(load, 1.0, p, SOC0, terminal_price=0.95 * cs.lam)
    assert hi.soc[-1] >= SOC0 - 1e-6
    assert lo.soc[-1] < SOC0 - 0.01          # energy priced low is spent


def test_costate_is_the_end_dual_when_no_bound_binds_inside():
    """With the SOC window slack everywhere, the energy co-state is constant along the plan and equals λ."""
    p = P.default()
    load = hover_turns_load(300, seed=6)
    r = o.optimal_dispatch_lp(load, 1.0, p, SOC0)
    assert r.costate is not None and r.costate.size == load.size
    assert np.allclose(r.costate, r.lam, rtol=1e-6)


def test_ramp_tied_to_the_present_generator_power():
    p = P.default()
    load = np.full(60, 1800.0)
    r = o.optimal_dispatch_lp(load, 1.0, p, SOC0, ramp_w_per_s=100.0, p_gen_prev_w=1000.0)
    assert abs(r.generator_power_w[0] - 1000.0) <= 100.0 + 1e-6
    assert np.all(np.abs(np.diff(r.generator_power_w)) <= 100.0 + 1e-6)


def test_end_energy_prices_bracket_the_dual():
    """Convex value function: deficit price ≥ surplus price, both near F'/η (4-7 fuel J per chemical J)."""
    p = P.default()
    load = hover_turns_load(300, seed=7)
    up, dn = o.end_energy_prices(load, 1.0, p, SOC0)
    assert up >= dn - 1e-9
    assert 4.0 < dn <= up < 7.0


def test_dp_onoff_never_stops_when_restarts_are_ruinous_and_matches_the_engine_on_dp():
    """With a restart costing a tank's worth of fuel the on/off DP keeps the engine on: then it is the engine-on DP
    on the same map and grid (equal to rounding)."""
    p = replace(P.default(), engine=replace(P.default().engine, restart_fuel_j=1e9))
    load = hover_turns_load(120, seed=8)
    curve = o.fuel_power_curve(p)
    on = o.optimal_dispatch_dp(load, 1.0, p, SOC0, soc_grid_n=401, n_controls=41, fuel_map=curve)
    onoff = o.optimal_dispatch_dp_onoff(load, 1.0, p, SOC0, soc_grid_n=401, n_controls=41, fuel_map=curve)
    # it may stop at the very end (no restart is needed then), never mid-way
    first_off = np.argmax(~onoff.engine_on) if not onoff.engine_on.all() else load.size
    assert onoff.engine_on[:first_off].all() and not onoff.engine_on[first_off:].any()
    assert onoff.restarts == 0
    assert onoff.fuel_kg <= on.fuel_kg + 1e-9


def test_dp_onoff_saves_on_a_fixed_speed_engine_and_respects_the_charge_limit():
    """Fixed 8000 rpm: 350 W friction + 40 W no-load burn (390 W)/e ≈ 1.8 kW of fuel power at zero output, so
    stopping pays (LIMITS T5 k: 0.5-1.7 %). The plan ends charge-sustaining and never charges above the 1C
    limit."""
    p = P.default()
    rng = np.random.default_rng(9)
    load = np.clip(1480.0 + rng.normal(0.0, 100.0, 600), 300.0, 2400.0)          # cruise (CAM §3.2)
    lp = o.optimal_dispatch_lp(load, 1.0, p, SOC0)
    r = o.optimal_dispatch_dp_onoff(load, 1.0, p, SOC0, soc_grid_n=1201, n_controls=41)
    assert r.soc[-1] >= SOC0 - 1e-9
    assert (~r.engine_on).sum() > 10
    saving = 100.0 * (lp.fuel_kg - r.fuel_kg) / lp.fuel_kg
    assert 0.1 < saving < 5.0
    bat = o.planning_battery(p, SOC0, None)
    assert np.all(r.battery_power_w >= -bat.pc_max_bus_w - 1e-6)
    assert np.all(r.battery_power_w[~r.engine_on] <= bat.pd_max_bus_w + 1e-6)
