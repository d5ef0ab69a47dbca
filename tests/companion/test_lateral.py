"""Lateral composite-LQR laws flown on the in-process plant, and the level-flight fuel-per-km table.

The plant runs the first 120 s of M1 / M2 (take-off, a 5 s hover, the first 200 m straight at 10 m/s and the
first R 30 m turn at 7 m/s: the reference's velocity steps are in there), vertical axis from the baseline autopilot,
horizontal from the law under test. M2 uses its own seed for the wind direction and the Dryden turbulence.
"""

from __future__ import annotations

import math
import os
from types import SimpleNamespace

import numpy as np
import pytest

from companion.design import epsilon_from_drag
from companion.lateral import (
    LAW_NAMES,
    CompositeLqrLateral,
    LateralLaw,
    LateralWeights,
    design_axis,
    design_drag_slope,
    fuel_per_km_table,
    make_lateral_law,
    max_level_speed_m_s,
    min_fuel_per_km_speed_m_s,
    min_power_speed_m_s,
    plot_fuel_per_km,
)
from sitl.autopilot import Autopilot, AutopilotParams
from sitl.model.airframe import drag_axis_derivative, drag_axis_n
from sitl.model.hybrid import model_params
from sitl.model.missions import get_mission, reference
from sitl.model.params import default
from sitl.model.rotor import hover_electrical_power_w
from sitl.plant import Command, Plant

DT_S = 0.1
FLIGHT_S = 120.0


def _fly(mission_name: str, law_name: str, seed: int = 0):
    mission = get_mission(mission_name, seed)
    params = default()
    plant = Plant(params, seed=mission.seed, wind=mission.wind)
    ap = Autopilot()
    law = make_lateral_law(law_name)
    law.reset(mission, params, DT_S)
    state = plant.state
    err, acc = [], []
    for k in range(int(round(FLIGHT_S / DT_S))):
        t = k * DT_S
        p_ref, v_ref = reference(mission, t)
        a_z = ap.position_control(state, p_ref, vel_ff_m_s=v_ref, dt_s=DT_S)[2]
        a_xy = law.accel_xy(state, t)
        acc.append(a_xy)
        state = plant.step(Command(accel_ned_m_s2=np.array([a_xy[0], a_xy[1], a_z])), DT_S)
        p_next, _ = reference(mission, t + DT_S)
        err.append(np.hypot(*(state.pos_ned_m[:2] - p_next[:2])))
    err = np.array(err)
    return SimpleNamespace(rms_m=float(np.sqrt(np.mean(err ** 2))), max_m=float(err.max()), law=law,
                           state=state, mission=mission, accel=np.array(acc), params=params)


@pytest.fixture(scope="module")
def flights():
    return {(m, n): _fly(m, n) for m in ("M1", "M2") for n in LAW_NAMES}


# ------------------------------------------------------------------------------------------------ tracking
def test_m1_tracking_rms_bounded(flights):
    blind, aware = flights[("M1", "lqr-blind")], flights[("M1", "lqr-aware")]
    # The reference jumps from hover to 10 m/s at the start of the straight; under the 5 m/s² output limit no law
    # without preview can follow that closer than ~v²/(2a) = 10 m at the peak (measured 13 m), and that transient
    # alone is worth ~1.7 m RMS over 120 s; the turn's velocity steps add the rest (measured 2.4 m). 4.5 m RMS is
    # "a few metres" with margin; a law that left the cruise drag to its feedback would lag ~2 m on every straight.
    assert blind.rms_m < 4.5 and blind.max_m < 20.0
    # The preview law starts accelerating before the step: measured 0.3 m RMS, 2.3 m peak; 1 m RMS bound.
    assert aware.rms_m < 1.0 and aware.max_m < 5.0
    assert aware.rms_m < blind.rms_m
    for f in (blind, aware):
        assert f.state.pos_ned_m[2] < -5.0, "still airborne at 120 s (vertical from the autopilot)"


def test_m2_aware_tracks_at_least_as_well_as_blind(flights):
    blind, aware = flights[("M2", "lqr-blind")], flights[("M2", "lqr-aware")]
    assert blind.mission.wind.w20_kt > 0 and np.hypot(*blind.mission.wind.mean_ned_m_s[:2]) > 5.0
    assert aware.rms_m <= blind.rms_m
    # the margin is large (0.34 m vs 2.6 m measured, seed 0): wind drag and the reference's steps are previewed
    assert aware.rms_m < 0.5 * blind.rms_m


def test_output_clamped_to_autopilot_limit(flights):
    a_max = AutopilotParams().accel_xy_max_m_s2
    for f in flights.values():
        norms = np.hypot(f.accel[:, 0], f.accel[:, 1])
        assert norms.max() <= a_max * (1 + 1e-12)
    # the blind law meets the opening velocity step with a saturated command, so the clamp is exercised
    blind = flights[("M1", "lqr-blind")].accel
    assert np.hypot(blind[:, 0], blind[:, 1]).max() == pytest.approx(a_max, rel=1e-9)


# ------------------------------------------------------------------------------------------------ epsilon
@pytest.mark.parametrize("key", [("M1", "lqr-blind"), ("M2", "lqr-aware")])
def test_epsilon_is_drag_time_constant_over_slow_time(flights, key):
    f = flights[key]
    law = f.law
    assert law.design is not None and law.epsilon == law.design.epsilon
    a = f.params.airframe
    for axis, d, (b_lin, cda) in ((0, law.design.north, (a.drag_b_x_n_s_m, a.drag_cda_x_m2)),
                                  (1, law.design.east, (a.drag_b_y_n_s_m, a.drag_cda_y_m2))):
        assert law.epsilon[axis] == pytest.approx((d.mass_kg / d.b_n_s_m) / d.t_slow_s, rel=1e-12)
        assert law.epsilon[axis] == pytest.approx(epsilon_from_drag(d.mass_kg, d.b_n_s_m, d.t_slow_s), rel=1e-12)
        # the numbers used are the state's mass and the drag slope at the last reference airspeed (the law
        # quantises them: mass to 0.1 kg, b to 3 % steps in log, hence the tolerances)
        assert abs(d.mass_kg - f.state.mass_kg) <= 0.05 + 1e-9
        _, v_ref = reference(f.mission, FLIGHT_S - DT_S)
        v_air = law.last_air_velocity_m_s[axis]
        if not law.aware:
            assert v_air == v_ref[axis]                  # blind: no wind known
        args = (b_lin, cda, a.air_density_kg_m3, a.drag_blend_lo_m_s, a.drag_blend_hi_m_s)
        b_true = max(drag_axis_derivative(float(v_air), *args),
                     drag_axis_n(float(v_air), *args) / float(v_air) if abs(v_air) > 1e-9 else b_lin)
        assert d.b_n_s_m == pytest.approx(b_true, rel=0.016)
        # T_slow independently: the slow model is ẋ1 = u/b with weights q_p, q_v/b² + r on u, whose scalar
        # LQR gain is sqrt(q_p/(r + q_v/b²)) and pole −gain/b
        g0 = math.sqrt(d.q_pos / (d.r_force + d.q_vel / d.b_n_s_m ** 2))
        assert d.t_slow_s == pytest.approx(d.b_n_s_m / g0, rel=1e-9)
        assert d.spectral_radius < 1.0
        # velocity is not fast in open loop here (m/b ≥ T_slow): ε > 1. Only the closed loop separates them.
        assert law.epsilon[axis] > 1.0
        assert d.epsilon_closed_loop < 0.5


def test_design_drag_slope_floor():
    # default x axis: the 6-8 m/s blend makes drag fall with speed; the design slope stays positive (the secant)
    a = default().airframe
    args = (a.drag_b_x_n_s_m, a.drag_cda_x_m2, a.air_density_kg_m3, a.drag_blend_lo_m_s, a.drag_blend_hi_m_s)
    assert drag_axis_derivative(7.0, *args) < 0.0
    assert design_drag_slope(7.0, *args) == pytest.approx(drag_axis_n(7.0, *args) / 7.0)
    assert design_drag_slope(-7.0, *args) == pytest.approx(drag_axis_n(7.0, *args) / 7.0)
    for v in (0.0, 3.0, 10.0, 15.0):                  # elsewhere it is the local slope
        assert design_drag_slope(v, *args) == pytest.approx(drag_axis_derivative(v, *args))
    for v in np.linspace(-20.0, 20.0, 81):
        assert design_drag_slope(float(v), *args) > 0.0


def test_design_axis_spectral_radius_and_fuel_weight():
    alpha = model_params(default()).alpha_kg_j
    cheap = design_axis(18.0, 1.9, DT_S, LateralWeights(fuel_weight_per_g=0.0), alpha)
    pricey = design_axis(18.0, 1.9, DT_S, LateralWeights(fuel_weight_per_g=50.0), alpha)
    assert cheap.r_fuel == 0.0 and pricey.r_fuel == pytest.approx(50e3 * alpha / 1.9)
    assert cheap.spectral_radius < 1.0 and pricey.spectral_radius < 1.0
    # dearer fuel: softer force gains, slower position loop, larger T_slow and smaller ε
    assert np.all(pricey.gain < cheap.gain)
    assert pricey.t_slow_s > cheap.t_slow_s and pricey.epsilon < cheap.epsilon
    with pytest.raises(ValueError):
        design_axis(18.0, 0.0, DT_S, LateralWeights(), alpha)


# ------------------------------------------------------------------------------------------ steady reference
def _state(pos, vel, mass=18.0, wind=(0.0, 0.0, 0.0)):
    return SimpleNamespace(pos_ned_m=np.asarray(pos, float), vel_ned_m_s=np.asarray(vel, float), mass_kg=mass,
                           wind_ned_m_s=np.asarray(wind, float), yaw_rad=0.0)


@pytest.mark.parametrize("name", LAW_NAMES)
def test_on_a_steady_reference_the_command_is_the_drag(name):
    # Middle of M1's first straight (10 m/s north, calm), with a 3 s preview that stays on the straight: the vehicle
    # exactly on the reference needs exactly the drag at 10 m/s; the previewed disturbances are all zero.
    mission, params = get_mission("M1"), default()
    law = CompositeLqrLateral(aware=(name == "lqr-aware"), horizon_s=3.0)
    law.reset(mission, params, DT_S)
    t = 20.0
    p, v = reference(mission, t)
    assert v[0] == pytest.approx(10.0) and reference(mission, t + 3.0)[1][0] == pytest.approx(10.0)
    acc = law.accel_xy(_state(p, v), t)
    a = params.airframe
    drag = drag_axis_n(10.0, a.drag_b_x_n_s_m, a.drag_cda_x_m2, a.air_density_kg_m3, a.drag_blend_lo_m_s,
                       a.drag_blend_hi_m_s)
    np.testing.assert_allclose(acc, [drag / 18.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(law.last_feedforward_n, 0.0, atol=1e-9)


@pytest.mark.parametrize("name", LAW_NAMES)
def test_motion_output_is_the_force_less_the_drag_at_the_measured_velocity(name):
    # ArduCopter's GUIDED integrates an acceleration target as motion: output "motion" sends (F - D(v - w))/m.
    # On the steady 10 m/s straight, on the reference, that is zero (the force is the drag); 1 m/s too fast and
    # 2 m behind, it is the thrust output less the drag at the measured 11 m/s, per kilogram.
    mission, params = get_mission("M1"), default()
    a = params.airframe
    t = 20.0
    p, v = reference(mission, t)
    out = {}
    for output in ("thrust", "motion"):
        law = CompositeLqrLateral(aware=(name == "lqr-aware"), horizon_s=3.0)
        law.output = output
        law.reset(mission, params, DT_S)
        out[output, "on"] = law.accel_xy(_state(p, v), t)
        out[output, "off"] = law.accel_xy(_state(p - np.array([2.0, 0.0, 0.0]), v + np.array([1.0, 0.0, 0.0])), t)
    np.testing.assert_allclose(out["motion", "on"], 0.0, atol=1e-9)
    drag_11 = drag_axis_n(11.0, a.drag_b_x_n_s_m, a.drag_cda_x_m2, a.air_density_kg_m3, a.drag_blend_lo_m_s,
                          a.drag_blend_hi_m_s)
    assert np.hypot(*out["thrust", "off"]) < AutopilotParams().accel_xy_max_m_s2     # neither clipped here
    np.testing.assert_allclose(out["motion", "off"], out["thrust", "off"] - [drag_11 / 18.0, 0.0], atol=1e-9)


def test_aware_compensates_measured_wind_blind_does_not():
    mission, params = get_mission("M1"), default()
    t = 20.0
    p, v = reference(mission, t)
    wind = (-5.0, 2.0, 0.0)
    out = {}
    for aware in (False, True):
        law = CompositeLqrLateral(aware=aware, horizon_s=3.0)
        law.reset(mission, params, DT_S)
        out[aware] = law.accel_xy(_state(p, v, wind=wind), t)
    a = params.airframe
    dn = drag_axis_n(15.0, a.drag_b_x_n_s_m, a.drag_cda_x_m2, a.air_density_kg_m3, a.drag_blend_lo_m_s,
                     a.drag_blend_hi_m_s)
    de = drag_axis_n(-2.0, a.drag_b_y_n_s_m, a.drag_cda_y_m2, a.air_density_kg_m3, a.drag_blend_lo_m_s,
                     a.drag_blend_hi_m_s)
    # on the reference, with the wind held over the preview, the aware command is the air-relative drag
    np.testing.assert_allclose(out[True], [dn / 18.0, de / 18.0], atol=1e-9)
    assert out[False][1] == pytest.approx(0.0, abs=1e-12) and out[False][0] < out[True][0]


def test_preview_starts_braking_before_the_turn():
    # The straight ends at t = 31.67 s in the 7 m/s turn to the east. Half a second before, on the reference, the
    # aware law already brakes hard and leans into the turn; the blind one only holds the 10 m/s drag. (Further
    # ahead, 2-5 s out, the optimal preview first pushes ~0.1 m/s² the other way: the quadratic cost balances the
    # lead it builds there against the lag after the step.)
    mission, params = get_mission("M1"), default()
    t = 31.2
    p, v = reference(mission, t)
    assert v[0] == pytest.approx(10.0) and v[1] == 0.0
    acc = {}
    for aware in (False, True):
        law = CompositeLqrLateral(aware=aware)
        law.reset(mission, params, DT_S)
        acc[aware] = law.accel_xy(_state(p, v), t)
    assert acc[False][0] > 0.0 and acc[False][1] == 0.0
    assert acc[True][0] < -1.0 and acc[True][1] > 0.3


# ------------------------------------------------------------------------------------------------ factory
def test_make_lateral_law():
    a, b = make_lateral_law("lqr-aware"), make_lateral_law("lqr-aware")
    assert a is not b and a.name == "lqr-aware" and a.aware
    blind = make_lateral_law("lqr-blind")
    assert blind.name == "lqr-blind" and not blind.aware
    for law in (a, blind):
        assert isinstance(law, LateralLaw)
    with pytest.raises(ValueError, match="lqr-blind, lqr-aware"):
        make_lateral_law("pid")
    with pytest.raises(RuntimeError, match="reset"):
        make_lateral_law("lqr-blind").accel_xy(_state((0, 0, 0), (0, 0, 0)), 0.0)


# -------------------------------------------------------------------------------------------- fuel per km
SPEEDS = np.arange(0.0, 24.01, 1.0)


def test_min_power_speed_between_hover_and_fastest():
    params = default()
    rows = fuel_per_km_table(params, SPEEDS)
    v_mp = min_power_speed_m_s(params)
    assert 0.0 < v_mp < SPEEDS.max()
    m = rows[0]["mass_kg"]
    assert m == pytest.approx(18.0, abs=0.01)                        # CAM §3: 18 kg with payload and full tank
    hover = hover_electrical_power_w(m, params.airframe)
    assert rows[0]["electrical_power_w"] == pytest.approx(hover, rel=1e-12)
    p_min = fuel_per_km_table(params, [v_mp])[0]["electrical_power_w"]
    assert p_min < hover
    assert p_min <= min(r["electrical_power_w"] for r in rows) + 1e-9   # no table speed beats the optimum
    # LIMITS: "1.56 / 1.42 / 1.38 / 1.63 kW at 6 / 8 / 10 / 15 m/s": the minimum sits near 10 m/s
    assert 8.0 < v_mp < 12.0


def test_fuel_per_km_decreases_then_increases():
    params = default()
    rows = fuel_per_km_table(params, SPEEDS)
    assert math.isinf(rows[0]["fuel_per_km_g"])
    g = np.array([r["fuel_per_km_g"] for r in rows[1:]])
    s = np.sign(np.diff(g))
    assert s[0] < 0 and s[-1] > 0
    assert np.count_nonzero(np.diff(s) != 0) == 1, "exactly one turn: down, then up"
    v_r = min_fuel_per_km_speed_m_s(params)
    i = int(np.argmin(g))
    assert abs(v_r - SPEEDS[1:][i]) <= 1.0                              # the grid's best is a neighbour
    # range speed above endurance speed (fuel/km = rate/v: its minimum is where the rate curve's tangent through the
    # origin touches, right of the rate minimum), and both inside the tilt limit
    assert min_power_speed_m_s(params) < v_r < max_level_speed_m_s(params)
    r0 = rows[10]
    assert r0["fuel_rate_g_s"] == pytest.approx(r0["fuel_power_w"] / params.fuel.lhv_j_kg * 1e3)
    assert r0["fuel_per_km_g"] == pytest.approx(r0["fuel_rate_g_s"] * 1e3 / r0["speed_m_s"])


def test_plot_fuel_per_km_writes_atomically(tmp_path):
    rows = fuel_per_km_table(default(), SPEEDS)
    out = tmp_path / "fuel_per_km.png"
    plot_fuel_per_km(rows, out)
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
    assert os.listdir(tmp_path) == ["fuel_per_km.png"], "no temporary file left behind"
