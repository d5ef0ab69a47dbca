"""sitl.plant: the exact API the MAVLink vehicle relies on, hover, charge and fuel bookkeeping, passive SOC drift,
active dispatch, payload, engine stop/restart, ground contact and speed."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from sitl.model import missions, params, powertrain as pt
from sitl.model.constants import GRAVITY_M_S2
from sitl.plant import Command, Plant, PlantState, Powertrain

DT = 0.1


def _pd(state: PlantState, pos_ref, vel_ref=(0.0, 0.0, 0.0), kp=0.8, kd=1.8) -> np.ndarray:
    """A stand-in position loop (the project's autopilot lives elsewhere)."""
    return kp * (np.asarray(pos_ref) - state.pos_ned_m) + kd * (np.asarray(vel_ref) - state.vel_ned_m_s)


def _fly_to_hover(plant: Plant, alt_m=10.0, seconds=40.0, **cmd):
    for _ in range(int(seconds / DT)):
        plant.step(Command(_pd(plant.state, (0.0, 0.0, -alt_m)), **cmd), DT)
    return plant.state


def test_api_fields_exact():
    assert [f.name for f in dataclasses.fields(PlantState)] == [
        "time_s", "pos_ned_m", "vel_ned_m_s", "accel_ned_m_s2", "roll_rad", "pitch_rad", "yaw_rad", "thrust_n",
        "mass_kg", "on_ground", "load_power_w", "gen_power_w", "batt_power_w", "bus_voltage_v", "batt_voltage_v",
        "batt_current_a", "gen_current_a", "soc", "batt_consumed_ah", "engine_rpm", "engine_on", "throttle_pct",
        "fuel_l", "fuel_used_l", "fuel_flow_l_h", "fuel_capacity_l", "wind_ned_m_s", "payload_kg"]
    assert [f.name for f in dataclasses.fields(Command)] == [
        "accel_ned_m_s2", "yaw_rad", "batt_power_setpoint_w", "engine", "governor_rpm", "release_payload",
        "gen_power_setpoint_w"]
    assert Plant.internal_dt_s == 0.01


def test_starts_landed_at_idle_and_stays_down_without_thrust():
    plant = Plant()
    s = plant.state
    assert s.on_ground and np.array_equal(s.pos_ned_m, np.zeros(3)) and s.engine_on
    assert s.engine_rpm == pytest.approx(params.default().engine.idle_rpm)
    assert s.mass_kg == pytest.approx(18.0, abs=0.01) and s.fuel_l == 4.0 and s.soc == 0.8
    # hover-level thrust exactly equals the weight: no lift-off; zero thrust: rotors idle (avionics only)
    s = plant.step(Command(np.zeros(3), engine="idle"), 1.0)
    assert s.on_ground and s.pos_ned_m[2] == 0.0
    s = plant.step(Command(np.array([0.0, 0.0, GRAVITY_M_S2]), engine="idle"), 1.0)
    assert s.on_ground and s.load_power_w == pytest.approx(60.0)
    assert s.gen_power_w == 0.0                         # idle EMF 30 V < battery: rectifier blocks
    s = plant.step(Command(np.array([0.0, 0.0, -1.0])), 1.0)
    assert not s.on_ground and s.pos_ned_m[2] < 0.0 and s.vel_ned_m_s[2] < 0.0


def test_hover_holds_position_and_burns_at_the_model_rate():
    plant = Plant(soc0=0.795)           # at the passive equilibrium so the battery carries ~nothing
    _fly_to_hover(plant, seconds=60.0)
    s0 = plant.state
    fuel0, t0 = s0.fuel_used_l, s0.time_s
    gen, flows = [], []
    for _ in range(int(120.0 / DT)):
        s = plant.step(Command(_pd(plant.state, (0.0, 0.0, -10.0))), DT)
        gen.append(s.gen_power_w)
        flows.append(s.fuel_flow_l_h)
        assert np.linalg.norm(s.pos_ned_m - [0.0, 0.0, -10.0]) < 0.01     # calm hover: holds to 1 cm
    rate = (s.fuel_used_l - fuel0) / (s.time_s - t0) * 3600.0
    assert 0.9 <= rate <= 1.5                                            # CAM §3.3 ≈ 1.2 L/h
    # the model's static map at the mean generator power (the engine sits at the rated speed)
    model = pt.fuel_rate_l_h(pt.steady_fuel_power_w(float(np.mean(gen)), plant.params), plant.params.fuel)
    assert rate == pytest.approx(model, rel=2e-3)           # governor/ω ripple and the SOC drift: < 0.2 %
    assert np.mean(flows) == pytest.approx(rate, rel=1e-9)  # fuel_flow_l_h is the step mean of the same burn
    # fuel burn lowers the mass one for one
    assert s0.mass_kg - s.mass_kg == pytest.approx((s.fuel_used_l - fuel0) * 0.74, rel=1e-9)
    assert s.engine_rpm == pytest.approx(8000.0, abs=5.0)
    assert s.load_power_w == pytest.approx(1818.0, abs=10.0)   # hover power at ~17.96 kg (CAM §3.2)


def test_charge_integrates_exactly():
    """Σ I·dt over the returned (step-mean) currents = batt_consumed_ah = −ΔSOC·Q, to 1e-9 Ah, through climb,
    passive hover, active charge/discharge and an engine stop."""
    p = params.default()
    plant = Plant(p, soc0=0.7)
    ah = 0.0
    schedule = [(30.0, {}), (20.0, {"batt_power_setpoint_w": 600.0}), (20.0, {"batt_power_setpoint_w": -300.0}),
                (10.0, {"engine": "stop"}), (15.0, {})]
    for seconds, kw in schedule:
        for _ in range(int(seconds / DT)):
            s = plant.step(Command(_pd(plant.state, (0.0, 0.0, -10.0)), **kw), DT)
            ah += s.batt_current_a * DT / 3600.0
    assert s.batt_consumed_ah == pytest.approx(ah, abs=1e-9)
    assert (0.7 - s.soc) * p.battery.capacity_ah == pytest.approx(s.batt_consumed_ah, abs=1e-9)
    assert abs(s.batt_consumed_ah) > 0.05                   # the run did move charge


def test_soc_drifts_to_passive_equilibrium():
    plant = Plant(soc0=0.88)
    _fly_to_hover(plant, seconds=30.0)
    loads = []
    for _ in range(int(1500.0 / 1.0)):
        s = plant.step(Command(_pd(plant.state, (0.0, 0.0, -10.0))), 1.0)
        loads.append(s.load_power_w)
    eq = pt.soc_equilibrium_passive(float(np.mean(loads[-300:])), plant.params.battery, plant.params.generator)
    # τ ≈ 170 s (dOCV/dSOC ≈ 13 V, R_b + R_d): after 1500 s the residual is < 0.2 % SOC; 0.005 also covers the
    # OCV table's piecewise-linear slope
    assert s.soc == pytest.approx(eq, abs=0.005)
    assert s.soc == pytest.approx(0.80, abs=0.02)          # CAM §3.5 "≈ 80 % SOC"
    assert abs(s.batt_current_a) < 0.3                      # only buffering transients remain


def test_active_dispatch_follows_setpoint_with_converter_loss():
    plant = Plant(soc0=0.6)
    _fly_to_hover(plant, seconds=30.0)
    s = None
    for _ in range(50):
        s = plant.step(Command(_pd(plant.state, (0.0, 0.0, -10.0)), batt_power_setpoint_w=500.0), DT)
    assert s.batt_power_w == pytest.approx(500.0, rel=1e-9)
    assert s.gen_power_w == pytest.approx(s.load_power_w - 0.965 * 500.0, rel=1e-9)


def test_payload_release_steps_the_load_down():
    plant = Plant()
    _fly_to_hover(plant, seconds=40.0)
    before = plant.state
    plant.step(Command(_pd(plant.state, (0.0, 0.0, -10.0)), release_payload=True), DT)
    s = _fly_to_hover(plant, seconds=20.0)
    assert s.payload_kg == 0.0 and before.mass_kg - s.mass_kg == pytest.approx(3.0, abs=0.01)
    # CAM §6 M4: 18 → 15 kg is 1.82 → 1.40 kW (≈ −23 %)
    assert s.load_power_w / before.load_power_w == pytest.approx(1.40 / 1.82, abs=0.01)


def test_engine_stop_and_restart():
    p = params.default()
    plant = Plant(p)
    _fly_to_hover(plant, seconds=30.0)
    for _ in range(100):
        s = plant.step(Command(_pd(plant.state, (0.0, 0.0, -10.0)), engine="stop"), DT)
    assert not s.engine_on and s.gen_power_w == 0.0 and s.fuel_flow_l_h == 0.0
    assert s.batt_power_w == pytest.approx(s.load_power_w, rel=1e-9)
    fuel_before = s.fuel_used_l
    s = plant.step(Command(_pd(plant.state, (0.0, 0.0, -10.0))), DT)
    lump_l = p.engine.restart_fuel_j / p.fuel.lhv_j_kg / p.fuel.density_kg_l
    assert s.fuel_used_l - fuel_before == pytest.approx(lump_l, rel=1e-9)    # restart: fuel lump, no running burn
    for _ in range(100):
        s = plant.step(Command(_pd(plant.state, (0.0, 0.0, -10.0))), DT)
    assert s.engine_on and s.engine_rpm > 7000.0 and s.gen_power_w > 500.0


def test_tilt_limit_and_lean_direction():
    plant = Plant()
    _fly_to_hover(plant, seconds=20.0)
    for _ in range(20):
        s = plant.step(Command(np.array([20.0, 0.0, 0.0]) + _pd(plant.state, (0.0, 0.0, -10.0)) * [0, 0, 1]), DT)
    tilt = np.arccos(np.cos(s.roll_rad) * np.cos(s.pitch_rad))
    assert tilt <= plant.params.airframe.max_tilt_rad + 1e-9
    assert s.pitch_rad < -0.5 and s.vel_ned_m_s[0] > 0.0     # nose down to go north
    assert abs(s.pos_ned_m[2] + 10.0) < 0.5                  # the vertical is kept under the tilt limit


def test_the_whole_m1_burns_the_fuel_limits_predicts():
    # (was test_mission_speed_10_min_under_6_s, which also asserted the flight's wall time < 6 s: tests assert no
    # wall time; the plant's speed is measured by bench/bench_sitl.py, the "bare" case)
    m = missions.get_mission("M1")
    plant = Plant(seed=1)
    for _ in range(int(m.duration_s / DT)):
        pos, vel = missions.reference(m, plant.state.time_s)
        plant.step(Command(_pd(plant.state, pos, vel)), DT)
    assert plant.state.time_s == pytest.approx(m.duration_s)
    s = plant.state
    # like-for-like with LIMITS T2 (B0 on map i, M1: 126 g raw), within its different autopilot and path
    assert 100.0 < s.fuel_used_l * 740.0 < 150.0


def test_governor_recovers_a_load_step_within_about_1_s():
    """CAM §3.3: PI speed loop tuned for ~1 s load-disturbance recovery."""
    plant = Plant(soc0=0.6)
    for _ in range(300):
        plant.step(Command(_pd(plant.state, (0.0, 0.0, -10.0)), batt_power_setpoint_w=800.0), DT)
    assert plant.state.engine_rpm == pytest.approx(8000.0, abs=2.0)
    rpm = []
    for _ in range(40):                                   # the battery stops: +770 W on the generator at once
        rpm.append(plant.step(Command(_pd(plant.state, (0.0, 0.0, -10.0)), batt_power_setpoint_w=0.0), 0.05)
                   .engine_rpm)
    assert min(rpm) > 7400.0                              # dip of a few hundred rpm (ArduPilot SITL: 1500 at 50 A)
    assert all(abs(r - 8000.0) < 80.0 for r in rpm[20:])  # back within 1 % after 1 s


def test_step_sizes_need_not_divide_the_internal_step():
    a, b = Plant(), Plant()
    cmd = Command(np.array([0.5, 0.0, -1.0]))
    for _ in range(40):
        a.step(cmd, 0.025)                                # 3 sub-steps of 1/120 s each
    for _ in range(10):
        b.step(cmd, 0.1)
    assert a.state.time_s == pytest.approx(1.0) and b.state.time_s == pytest.approx(1.0)
    # same physics at slightly different sub-steps: within Euler's O(h) (1 cm over a 1 s climb)
    assert np.allclose(a.state.pos_ned_m, b.state.pos_ned_m, atol=0.01)


def test_variable_speed_preset_runs_slower_and_burns_less_in_hover():
    fixed, var = Plant(soc0=0.795), Plant(params.variable_speed(), soc0=0.795)
    for plant in (fixed, var):
        _fly_to_hover(plant, seconds=60.0)
    f0, v0 = fixed.state.fuel_used_l, var.state.fuel_used_l
    for plant in (fixed, var):
        _fly_to_hover(plant, seconds=60.0)
    assert var.state.engine_rpm < 7000.0 < fixed.state.engine_rpm
    # LIMITS: the variable-speed governor alone saves 11-13 % on the missions
    assert (var.state.fuel_used_l - v0) < 0.92 * (fixed.state.fuel_used_l - f0)


def test_the_converter_holds_the_generator_power_and_the_battery_takes_the_load_inside_the_period():
    # gen_power_setpoint_w: the battery's setpoint is recomputed at every 0.01-s sub-step, so a load that jumps by
    # 600 W inside one control period leaves the generator's delivered power at the command (to 1 W: the bus balance
    # is exact, the generator's current solves its droop exactly) and the battery gives the bus the rest through the
    # converter (η = 0.965 discharging: its terminal power is the bus share over η); where the battery cannot (its
    # 1 C charge limit, the SOC at the window's top) the generator takes what is left, as with a battery setpoint
    p = params.variable_speed()
    trn = Powertrain(p, 0.8)
    for _ in range(600):                                         # settle at 1.4 kW generator, 1.4 kW load
        trn.step(1400.0, 0.01, None, "run", None, 1400.0)
    eta = p.bus.converter_eff
    for load in (1400.0, 2000.0, 1700.0, 1250.0):
        out = trn.step(load, 0.01, None, "run", None, 1400.0)
        assert out.gen_power_w == pytest.approx(1400.0, abs=1.0)
        bus = load - 1400.0
        assert out.batt_power_w == pytest.approx(bus / eta if bus >= 0.0 else bus * eta, rel=1e-6, abs=1e-6)
        assert out.load_power_w == pytest.approx(load)
    out = trn.step(900.0, 0.01, None, "run", None, 1400.0)      # 500 W of charge is beyond 1 C (5 A)
    assert out.batt_current_a == pytest.approx(-p.battery.max_charge_c * p.battery.capacity_ah)
    assert out.gen_power_w == pytest.approx(900.0 - out.batt_power_w / eta, abs=1.0)
    full = Powertrain(p, p.battery.soc_max)
    out = full.step(900.0, 0.01, None, "run", None, 1400.0)     # at the window's top: no charge at all
    assert out.batt_power_w == 0.0 and out.gen_power_w == pytest.approx(900.0, abs=1.0)
    # through the Plant: the command field reaches the powertrain (hovering, the generator holds 1 kW)
    plant = Plant(p)
    state = _fly_to_hover(plant, gen_power_setpoint_w=1000.0)
    assert state.gen_power_w == pytest.approx(1000.0, abs=1.0)
    assert state.batt_power_w == pytest.approx((state.load_power_w - 1000.0) / eta, rel=1e-3)
