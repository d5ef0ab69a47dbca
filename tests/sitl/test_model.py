"""sitl.model: closed forms from CONTROL_AND_MODEL §3, invariants (bus power balance), Jacobians vs finite
differences, trims, parameter files, missions and Dryden statistics."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, seed, settings
from hypothesis import strategies as st

from sitl.model import hybrid, missions, params, powertrain as pt, rotor, thesis, wind
from sitl.model.airframe import drag_axis_derivative, drag_axis_n
from sitl.model.constants import GRAVITY_M_S2
from sitl.model.state import HYBRID, LABELS, PLANT, THESIS
from tests.logpaths import REPO

P = params.default()


# ----------------------------------------------------------------------------------------------- rotor power
def test_hover_power_matches_reference():
    # CAM §3.2 quotes 1.82 / 1.40 / 2.60 kW (rounded to 10 W), so ±15 W is the reference's own rounding
    assert 1600.0 <= rotor.hover_electrical_power_w(18.0, P.airframe) <= 2100.0
    for mass, ref_w in ((18.0, 1820.0), (15.0, 1400.0), (23.0, 2600.0)):
        assert rotor.hover_electrical_power_w(mass, P.airframe) == pytest.approx(ref_w, abs=15.0)
    # ideal induced power at 18 kg: 971 W (CAM §3.2)
    assert rotor.hover_ideal_power_w(18.0 * GRAVITY_M_S2, P.airframe) == pytest.approx(971.0, abs=2.0)


def test_forward_flight_inflow_and_power():
    a = P.airframe
    v_h = rotor.hover_induced_velocity_m_s(18.0 * GRAVITY_M_S2, a)
    assert v_h == pytest.approx(5.5, abs=0.05)                     # CAM §3.2, quoted to 0.1 m/s
    for speed, v_i in ((5.0, 4.5), (10.0, 2.9), (15.0, 2.0)):
        vi = rotor.induced_velocity_m_s(v_h, speed)
        assert vi == pytest.approx(v_i, abs=0.05)
        assert vi ** 4 + speed ** 2 * vi ** 2 == pytest.approx(v_h ** 4, rel=1e-12)   # Glauert quartic
    # LIMITS: 1.56 / 1.42 / 1.38 / 1.63 kW at 6 / 8 / 10 / 15 m/s (its own drag and lag choices: ±40 W)
    for speed, ref_w in ((6.0, 1560.0), (8.0, 1420.0), (10.0, 1380.0), (15.0, 1630.0)):
        assert rotor.level_flight_electrical_power_w(18.0, speed, a) == pytest.approx(ref_w, abs=40.0)
    # hover is the V = 0 limit of the forward-flight formula
    assert rotor.level_flight_electrical_power_w(18.0, 0.0, a) == pytest.approx(
        rotor.hover_electrical_power_w(18.0, a), rel=1e-12)


def test_drag_blend_continuous_and_derivative():
    a = P.airframe
    args = (a.drag_b_x_n_s_m, a.drag_cda_x_m2, a.air_density_kg_m3, a.drag_blend_lo_m_s, a.drag_blend_hi_m_s)
    assert drag_axis_n(3.0, *args) == pytest.approx(1.9 * 3.0, rel=1e-12)
    assert drag_axis_n(-10.0, *args) == pytest.approx(-0.5 * 1.225 * 0.25 * 100.0, rel=1e-12)
    for v in np.linspace(-12.0, 12.0, 97) + 0.013:
        h = 1e-6
        fd = (drag_axis_n(v + h, *args) - drag_axis_n(v - h, *args)) / (2 * h)
        assert drag_axis_derivative(v, *args) == pytest.approx(fd, rel=1e-6, abs=1e-8)
    # the array form is the same equation (the preview horizons use it): equal to rounding on every branch
    from sitl.model.airframe import drag_axis_n_array
    v = np.concatenate([np.linspace(-25.0, 25.0, 2001), [0.0, a.drag_blend_lo_m_s, -a.drag_blend_hi_m_s]])
    np.testing.assert_allclose(drag_axis_n_array(v, *args), [drag_axis_n(x, *args) for x in v], rtol=1e-14,
                               atol=1e-12)


# ------------------------------------------------------------------------------------------------ powertrain
def test_the_load_on_arrays_is_the_load_at_each_sample():
    # the planner evaluates a piece at every speed of its grid at once: the same numbers as one sample at a time,
    # through the drag blend (below, inside and above it), zero airspeed, climbs and descents
    ap = params.default().airframe
    rng = np.random.default_rng(3)
    vel = rng.uniform(-22.0, 22.0, (3, 200))
    vel[:, :5] = 0.0
    vel[2] *= 0.2
    acc = rng.uniform(-3.0, 3.0, (3, 200))
    many = rotor.load_power_w(17.0, tuple(vel), tuple(acc), ap)
    one = [rotor.load_power_w(17.0, vel[:, i], acc[:, i], ap) for i in range(200)]
    # to rounding: numpy's array power and square root may round an ulp apart from Python's float ones, by the
    # CPU's vector instructions (one sample of 200, 2e-13 W, on one machine; none on another)
    np.testing.assert_allclose(many, np.array(one), rtol=1e-14, atol=0.0)
    d = drag_axis_n(vel[0], ap.drag_b_x_n_s_m, ap.drag_cda_x_m2, ap.air_density_kg_m3, ap.drag_blend_lo_m_s,
                    ap.drag_blend_hi_m_s)
    np.testing.assert_allclose(d, [drag_axis_n(float(v), ap.drag_b_x_n_s_m, ap.drag_cda_x_m2, ap.air_density_kg_m3,
                                               ap.drag_blend_lo_m_s, ap.drag_blend_hi_m_s) for v in vel[0]],
                               rtol=1e-14, atol=0.0)
    assert rotor.shaft_power_w(np.array([0.0, -1.0]), np.array([3.0, 3.0]), np.zeros(2), ap).tolist() == [0.0, 0.0]
    assert rotor.induced_velocity_m_s(np.array([0.0]), np.array([0.0])).tolist() == [0.0]


def test_hover_fuel_rate_about_1p2_l_h():
    p_el = rotor.hover_electrical_power_w(18.0, P.airframe)
    rate = pt.fuel_rate_l_h(pt.steady_fuel_power_w(p_el, P), P.fuel)
    assert 0.9 <= rate <= 1.5
    assert rate == pytest.approx(1.2, abs=0.05)   # CAM §3.3 "≈ 1.2 L/h" (0.25 g/s quoted to 2 digits)
    # ~2.0 kW mechanical at the generator shaft (CAM §3.3)
    v, i = pt.steady_generator(p_el, P.generator.emf_rated_v, P.generator)
    mech = p_el + pt.generator_loss_w(i, P.engine.rated_rad_s, P.engine, P.generator)
    assert mech == pytest.approx(2000.0, abs=50.0)


def test_passive_bus_reference_example():
    """CAM §3.5: P_L = 1.9 kW at SOC 0.88 → V ≈ 48.3 V, generator 1.37 kW, battery 0.53 kW."""
    sol = pt.passive_bus(1900.0, P.generator.emf_rated_v, pt.ocv_v(0.88, P.battery), 0.0, P.engine.rated_rad_s,
                         P.engine, P.generator, P.battery)
    assert sol.v_bus_v == pytest.approx(48.3, abs=0.1)      # quoted to 0.1 V
    # The reference's split is 1.37 / 0.53 kW; with its own numbers (R0 = 0.05 Ω behind OCV(0.88) = 48.79 V,
    # V_0 = 50 V, R_d = 0.06 Ω) the quadratic gives 1.40 / 0.50 kW: ±40 W covers that rounding/table difference.
    assert sol.p_gen_el_w == pytest.approx(1370.0, abs=40.0)
    assert sol.p_batt_term_w == pytest.approx(530.0, abs=40.0)
    assert sol.p_gen_el_w + sol.p_batt_term_w == pytest.approx(1900.0, rel=1e-12)


def test_passive_bus_generator_limit_and_blocking():
    # CAM §3.5 hazard: at 50 % SOC the bus would pull 65 A from the generator; the limit holds it at 50 A
    sol = pt.passive_bus(1900.0, 50.0, pt.ocv_v(0.5, P.battery), 0.0, P.engine.rated_rad_s, P.engine, P.generator,
                         P.battery)
    assert sol.gen_limited and sol.i_gen_a == pytest.approx(50.0, abs=1e-12)
    assert sol.i_batt_a < 0.0                                # still charging, at what the limit leaves
    # idle EMF (30 V) below the battery: rectifier blocks, battery alone
    sol = pt.passive_bus(500.0, 30.0, pt.ocv_v(0.8, P.battery), 0.0, 500.0, P.engine, P.generator, P.battery)
    assert sol.blocked and sol.i_gen_a == 0.0 and sol.p_batt_term_w == pytest.approx(500.0, rel=1e-12)


def _balance(sol) -> float:
    """Relative residual of P_gen,mech + P_batt,chem = P_load + losses."""
    lhs = sol.p_gen_mech_w + sol.p_batt_chem_w
    rhs = sol.p_load_w + sol.p_loss_w
    return abs(lhs - rhs) / max(abs(lhs), abs(rhs), 1.0)


@seed(20261213)
@settings(max_examples=300, deadline=None)
@given(p_load=st.floats(0.0, 3500.0), soc=st.floats(0.05, 1.0), v1=st.floats(-0.8, 0.8),
       rpm=st.floats(0.0, 8500.0))
def test_passive_bus_energy_balance(p_load, soc, v1, rpm):
    omega = rpm * params.RPM_TO_RAD_S
    sol = pt.passive_bus(p_load, pt.generator_emf_v(omega, P.engine, P.generator), pt.ocv_v(soc, P.battery), v1,
                         omega, P.engine, P.generator, P.battery)
    assert _balance(sol) < 1e-9
    # terminal balance and the constant-power load
    assert sol.p_gen_el_w + sol.p_batt_term_w == pytest.approx(sol.p_load_w, rel=1e-9, abs=1e-9)
    assert sol.p_load_w == pytest.approx(p_load, rel=1e-9, abs=1e-9)
    assert 0.0 <= sol.i_gen_a <= P.generator.max_current_a + 1e-12


@seed(20261214)
@settings(max_examples=300, deadline=None)
@given(p_load=st.floats(0.0, 3500.0), p_b=st.floats(-1500.0, 3000.0), soc=st.floats(0.05, 1.0),
       v1=st.floats(-0.8, 0.8), rpm=st.floats(0.0, 8500.0), rect=st.sampled_from(["passive", "active"]))
def test_active_bus_energy_balance(p_load, p_b, soc, v1, rpm, rect):
    gp = dataclasses.replace(P.generator, rectifier=rect)
    omega = rpm * params.RPM_TO_RAD_S
    sol = pt.active_bus(p_load, p_b, pt.generator_emf_v(omega, P.engine, gp), pt.ocv_v(soc, P.battery), v1, soc,
                        omega, P.engine, gp, P.battery, P.bus)
    assert _balance(sol) < 1e-9
    assert sol.p_conv_loss_w >= -1e-9
    assert sol.p_load_w == pytest.approx(p_load, rel=1e-9, abs=1e-9)


def test_active_bus_follows_setpoint():
    ocv = pt.ocv_v(0.6, P.battery)
    sol = pt.active_bus(1800.0, 400.0, 50.0, ocv, 0.0, 0.6, P.engine.rated_rad_s, P.engine, P.generator, P.battery,
                        P.bus)
    assert sol.p_batt_term_w == pytest.approx(400.0, rel=1e-12)
    assert sol.p_gen_el_w == pytest.approx(1800.0 - 0.965 * 400.0, rel=1e-12)   # P_g = P_L − η P_b* (CAM §3.5)
    # charge limit: 1C = 5 A
    sol = pt.active_bus(1000.0, -2000.0, 50.0, ocv, 0.0, 0.6, P.engine.rated_rad_s, P.engine, P.generator,
                        P.battery, P.bus)
    assert sol.i_batt_a == pytest.approx(-5.0, rel=1e-9)


def test_battery_step_is_exact_for_constant_current():
    bp = P.battery
    soc, v1 = 0.8, 0.0
    for _ in range(1000):
        soc, v1 = pt.battery_step(soc, v1, 20.0, 0.1, bp)
    t = 100.0
    assert soc == pytest.approx(0.8 - 20.0 * t / (3600.0 * bp.capacity_ah), abs=1e-12)
    assert v1 == pytest.approx(bp.r1_ohm * 20.0 * (1.0 - math.exp(-t / bp.tau1_s)), rel=1e-10)


def test_ocv_table_and_passive_equilibrium():
    bp = P.battery
    assert pt.ocv_v(1.0, bp) == pytest.approx(12 * 4.173)
    assert pt.ocv_v(0.5, bp) == pytest.approx(12 * 3.742)
    # CAM §3.5: the battery settles where OCV = V_0 − R_d I_L ≈ 47.7 V, "≈ 80 % SOC"
    soc_eq = pt.soc_equilibrium_passive(rotor.hover_electrical_power_w(18.0, P.airframe), bp, P.generator)
    assert soc_eq == pytest.approx(0.80, abs=0.02)


def test_affine_map_preset_is_affine_and_default_is_not():
    p_el = np.linspace(300.0, 2400.0, 22)
    aff = params.affine_map()
    omega = aff.engine.rated_rad_s
    fuel = np.array([pt.steady_fuel_power_w(x, aff, omega) for x in p_el])
    # second differences of an affine map vanish (to rounding of ~1e4 W values)
    assert np.max(np.abs(np.diff(fuel, 2))) < 1e-8
    slope = np.diff(fuel) / np.diff(p_el)
    assert slope == pytest.approx(np.full_like(slope, 1.0 / aff.engine.willans_e), rel=1e-9)
    # the default (copper loss R_g I², enrichment) is convex: second differences clearly positive
    fuel_d = np.array([pt.steady_fuel_power_w(x, P, P.engine.rated_rad_s) for x in p_el])
    assert np.min(np.diff(fuel_d, 2)) > 1e-3
    # variable speed burns less at part load (LIMITS: 11-13 % on the missions)
    vs = params.variable_speed()
    assert pt.steady_fuel_power_w(1400.0, vs) < 0.95 * pt.steady_fuel_power_w(1400.0, P)


def test_enrichment_above_85_percent_torque():
    ep = P.engine
    w = ep.rated_rad_s
    base = (ep.wot_torque_nm * w + pt.engine_friction_w(w, ep)) / ep.willans_e
    assert pt.engine_fuel_power_w(ep.wot_torque_nm, w, ep) == pytest.approx(1.25 * base, rel=1e-12)
    t85 = 0.85 * ep.wot_torque_nm
    assert pt.engine_fuel_power_w(t85, w, ep) == pytest.approx((t85 * w + pt.engine_friction_w(w, ep))
                                                               / ep.willans_e, rel=1e-12)


# -------------------------------------------------------------------------------------------- thesis / hybrid
def _fd_jacobians(fun, x, u, h_x, h_u):
    a = np.zeros((len(x), len(x)))
    b = np.zeros((len(x), len(u)))
    for j in range(len(x)):
        d = np.zeros(len(x)); d[j] = h_x[j]
        a[:, j] = (fun(x + d, u) - fun(x - d, u)) / (2 * h_x[j])
    for j in range(len(u)):
        d = np.zeros(len(u)); d[j] = h_u[j]
        b[:, j] = (fun(x, u + d) - fun(x, u - d)) / (2 * h_u[j])
    return a, b


def _assert_close(an, fd):
    # 1e-6 relative to the larger entry of the matrix (entries span 1e-7 kg/J to 1), plus an absolute floor
    scale = np.maximum(np.abs(an), np.abs(fd))
    assert np.all(np.abs(an - fd) <= 1e-6 * scale + 1e-12), (an, fd)


def test_thesis_model_as_printed_and_trim():
    p = params.THESIS_TABLE_6_1
    assert (p.m_kg, p.b_x_n_s_m, p.b_y_n_s_m) == (17.4869, 1.9072, 0.7021)
    assert (p.alpha, p.beta, p.gamma, p.t_f_s) == (7.541e-6, 2.289e-6, 7.23e-4, 398.2434)
    x = np.array([1.0, 2.0, 3.0, -1.0, 80.0])
    u = np.array([10.0, -4.0, 200.0])
    xd = thesis.f(x, u, p)
    assert xd[4] == pytest.approx(-p.alpha * 10 * 3 - p.beta * (-4) * (-1) - p.gamma * 200 - 80 / p.t_f_s)
    xt, ut = thesis.trim_hover(p, f0=80.0)
    assert np.max(np.abs(thesis.f(xt, ut, p))) < 1e-15      # exact up to rounding of −f/(γ T_f)·γ + f/T_f
    assert ut[2] < 0.0                                       # the printed model's hover "needs" charging


@pytest.mark.parametrize("k", range(5))
def test_thesis_jacobians_match_finite_differences(k):
    rng = np.random.default_rng(k)
    p = params.THESIS_TABLE_6_1
    x = rng.normal(size=5) * [10, 10, 5, 5, 50]
    u = rng.normal(size=3) * [20, 20, 500]
    a, b = thesis.jacobians(x, u, p)
    fa, fb = _fd_jacobians(lambda xx, uu: thesis.f(xx, uu, p), x, u, [1e-3] * 5, [1e-3] * 3)
    _assert_close(a, fa)
    _assert_close(b, fb)


def test_hybrid_trim_and_physical_coefficients():
    mp = hybrid.model_params()
    x, u = hybrid.trim_hover(mp, fuel_kg=2.96)
    xd = hybrid.f(x, u, mp)
    assert np.all(xd[:4] == 0.0)
    # the fuel row is the plant's hover burn (fuel is a pure integrator, CAM §2.5)
    burn = pt.steady_fuel_power_w(rotor.hover_electrical_power_w(18.0, P.airframe), P) / P.fuel.lhv_j_kg
    assert -xd[HYBRID.fuel] == pytest.approx(burn, rel=1e-12)
    assert xd[HYBRID.batt_energy] == 0.0
    # γ > 0 (discharge saves fuel, CAM §2.3.4), θ0 > 0 (baseline), α = γ/η_m, α in the physical range 1.5-2e-7 L/J
    assert mp.gamma_kg_j > 0.0 and mp.theta0_kg_s > 0.0
    assert mp.alpha_kg_j == pytest.approx(mp.gamma_kg_j / P.airframe.eta_motor_esc)
    assert 1.2e-7 < mp.alpha_kg_j / P.fuel.density_kg_l < 2.5e-7
    xd_dis = hybrid.f(x, u + [0.0, 0.0, 500.0], mp)
    assert xd_dis[HYBRID.fuel] > xd[HYBRID.fuel]             # burns less
    # trim in a mean wind: force balances the drag at v = 0
    mpw = dataclasses.replace(mp, wind_x_m_s=6.0, wind_y_m_s=-3.0)
    x, u = hybrid.trim_hover(mpw)
    assert np.max(np.abs(hybrid.f(x, u, mpw)[:4])) < 1e-15
    assert u[0] < 0 and u[1] > 0                              # leans into the wind


@pytest.mark.parametrize("k", range(8))
def test_hybrid_jacobians_match_finite_differences(k):
    rng = np.random.default_rng(100 + k)
    mp = dataclasses.replace(hybrid.model_params(), inv_t_f_1_s=1e-5, wind_x_m_s=rng.normal() * 3,
                             wind_y_m_s=rng.normal() * 3, eta_discharge=0.97, eta_charge=0.96)
    # speeds spanning linear, blend (6-8 m/s) and quadratic drag; P_b away from its kink at 0
    x = np.array([5.0, -3.0, rng.uniform(-12, 12), rng.uniform(-12, 12), rng.uniform(0.5, 3.0), 4e5])
    u = np.array([rng.normal() * 30, rng.normal() * 30, rng.choice([-1, 1]) * rng.uniform(50, 1500)])
    a, b = hybrid.jacobians(x, u, mp)
    fa, fb = _fd_jacobians(lambda xx, uu: hybrid.f(xx, uu, mp), x, u, [1e-3, 1e-3, 1e-5, 1e-5, 1e-5, 1.0],
                           [1e-4, 1e-4, 1e-2])
    _assert_close(a, fa)
    _assert_close(b, fb)


def test_state_layouts():
    assert THESIS.LABELS == ("x_m", "y_m", "vx_m_s", "vy_m_s", "f")
    assert HYBRID.LABELS[HYBRID.stores] == ("fuel_kg", "batt_energy_j")
    assert len(set(LABELS)) == len(LABELS) == PLANT.SIZE


# ---------------------------------------------------------------------------------------------------- params
def test_params_toml_round_trip(tmp_path):
    p = params.replace_in(params.large_battery(), engine__speed_mode="variable", wind__mean_ned_m_s=(3.0, -1.0, 0.0),
                          airframe__payload_kg=2.5)
    path = tmp_path / "p.toml"
    params.dump_params(p, path)
    assert params.load_params(path) == p
    for preset in params.PRESETS.values():
        assert params.load_params(tomllib_loads(params.dump_params(preset()))) == preset()
    assert params.load_params({"preset": "affine_map"}) == params.affine_map()
    assert params.load_params({"battery": {"capacity_ah": 16}}).battery.capacity_ah == 16.0


def tomllib_loads(text):
    import tomllib
    return tomllib.loads(text)


def test_params_reject_unknown_keys(tmp_path):
    with pytest.raises(ValueError, match="battery.capacity_mah"):
        params.load_params({"battery": {"capacity_mah": 5000}})
    with pytest.raises(ValueError, match="'motor'"):
        params.load_params({"motor": {}})
    with pytest.raises(ValueError, match="engine.rated_rpm"):
        params.load_params({"engine": {"rated_rpm": "fast"}})
    path = tmp_path / "bad.toml"
    path.write_text("[engine]\nwillans_e = 0.2\nidle_rmp = 4000\n")
    with pytest.raises(ValueError, match="engine.idle_rmp"):
        params.load_params(path)


def test_params_are_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        P.battery.capacity_ah = 3.0


# -------------------------------------------------------------------------------------------------- missions
def test_missions_deterministic_and_shaped():
    for name in ("M1", "M2", "M3", "M4", "M5"):
        assert missions.get_mission(name, seed=4) == missions.get_mission(name, seed=4)
    m2a, m2b = missions.get_mission("M2", seed=0), missions.get_mission("M2", seed=1)
    assert m2a.wind != m2b.wind
    assert np.hypot(*m2a.wind.mean_ned_m_s[:2]) == pytest.approx(6.0) and m2a.wind.w20_kt == 30.0
    m1 = missions.get_mission("M1")
    assert 540.0 <= m1.duration_s <= 660.0                       # "10 min"
    assert 540.0 <= missions.path_time_s(m1) <= m1.duration_s
    speeds = {w.speed_m_s for w in m1.waypoints[1:]}
    assert min(speeds) >= 6.0 and max(speeds) <= 10.0
    assert missions.get_mission("M3").duration_s == 5400.0
    m4 = missions.get_mission("M4")
    assert m4.payload_drop == (1, 3.0) and m4.waypoints[1].north_m == 2000.0
    m5 = missions.get_mission("M5")
    assert m5.waypoints[0].down_m == -100.0 and m5.waypoints[0].speed_m_s == 3.0
    idm = missions.get_mission("ID", seed=0)                     # the identification flight: slow, within 40 m
    assert idm == missions.get_mission("id", seed=0) and idm != missions.get_mission("ID", seed=1)
    legs = idm.waypoints[1:-1]
    assert all(1.0 <= w.speed_m_s <= 3.5 and max(abs(w.north_m), abs(w.east_m)) <= 40.0 for w in legs)
    assert idm.wind == missions.WindParams.calm() and 300.0 <= idm.duration_s <= 600.0
    with pytest.raises(ValueError):
        missions.get_mission("M9")


def test_reference_follows_path_at_waypoint_speeds():
    m = missions.get_mission("M1")
    ts = np.arange(0.0, m.duration_s, 0.05)
    pos = np.array([missions.reference(m, t)[0] for t in ts])
    vel = np.array([missions.reference(m, t)[1] for t in ts])
    # the reference velocity integrates to the reference position (to the 0.05 s sampling of step changes)
    step = np.abs(np.diff(pos, axis=0) - 0.05 * vel[:-1])
    assert np.max(step) < 0.05 * 10.0 + 1e-9
    assert np.allclose(pos[0], 0.0) and pos[-1][2] == pytest.approx(-10.0)
    # R 30 m loops: no point further than 30 m + chord error from the track's hull
    assert np.min(pos[:, 1]) > -60.0 - 1e-6 and np.max(pos[:, 0]) < 230.0 + 1e-6


# ----------------------------------------------------------------------------------------------------- wind
def test_dryden_scales_reference_numbers():
    l_u, l_v, l_w, s_u, s_v, s_w = wind.dryden_scales(10.0, 15.0)
    assert l_u == pytest.approx(67.0, abs=0.5) and l_w == pytest.approx(10.0)   # CAM §3.6
    assert s_w == pytest.approx(0.77, abs=0.01) and s_u == pytest.approx(1.46, abs=0.01)


def test_dryden_variances_over_long_run():
    w = wind.DrydenWind(params.WindParams.moderate((4.0, 3.0, 0.0)), np.random.default_rng(7))
    samples = np.array([w.turbulence.copy() for _ in range(60000) if w.step(0.1, 10.0, 10.0) is not None])
    _, _, _, s_u, s_v, s_w = wind.dryden_scales(10.0, 30.0)
    # 6000 s at V = 10 m/s: L_u/V = 6.7 s, so ~450 independent samples of u → σ known to ~3.5 %; allow 12 %
    std = samples.std(axis=0)
    assert std[0] == pytest.approx(s_u, rel=0.12)
    assert std[1] == pytest.approx(s_v, rel=0.12)
    assert std[2] == pytest.approx(s_w, rel=0.12)
    # the filter itself has exactly the variance (discrete Lyapunov)
    ad, bd, cd = wind.second_order_filter(67.0, 2.0, 10.0, 0.1)
    from scipy.linalg import solve_discrete_lyapunov
    assert float(cd @ solve_discrete_lyapunov(ad, np.outer(bd, bd)) @ cd) == pytest.approx(4.0, rel=1e-9)
    # the same seed gives the same wind
    w1 = wind.DrydenWind(params.WindParams.light(), np.random.default_rng(3))
    w2 = wind.DrydenWind(params.WindParams.light(), np.random.default_rng(3))
    assert all(np.array_equal(w1.step(0.1, 5.0, 10.0), w2.step(0.1, 5.0, 10.0)) for _ in range(50))
    calm = wind.DrydenWind(params.WindParams.calm(), np.random.default_rng(0))
    assert np.array_equal(calm.step(0.1, 3.0, 10.0), np.zeros(3))


# ---------------------------------------------------------------------------------------- dependency rule
def test_every_model_module_imports_no_io_stack():
    forbidden = ["pymavlink", "mavsdk", "rerun", "pandas", "dask", "pyarrow", "matplotlib"]
    mods = ", ".join(f"sitl.model.{m}" for m in ("params", "rotor", "powertrain", "thesis", "hybrid", "wind",
                                                 "missions", "state", "airframe")) + ", sitl.plant"
    code = f"import sys, {mods}; print(','.join(m for m in {forbidden!r} if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == ""
