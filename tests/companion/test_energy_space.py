"""Energy-space interaction-variable model (companion/energy_space.py, CONTROL_AND_MODEL §5.1-§5.4)."""

from __future__ import annotations


import numpy as np
import pytest

from companion import energy_space as es
from sitl.model import params as P
from sitl.model import powertrain as pt
from sitl.plant import Command, Plant

EPS = np.finfo(float).eps


# ------------------------------------------------------------------------------------------- (1) inductor identity
def smooth_current(t, seed=1):
    """Sum of 4 seeded sines and its first four derivatives (analytic)."""
    rng = np.random.default_rng(seed)
    amp = rng.uniform(0.5, 2.0, 4)
    w = rng.uniform(1.0, 8.0, 4)
    ph = rng.uniform(0.0, 2.0 * np.pi, 4)
    arg = np.outer(t, w) + ph
    s, c = np.sin(arg), np.cos(arg)
    return [(amp * w ** n * f).sum(axis=1) for n, f in
            ((0, s), (1, c), (2, -s), (3, -c), (4, s))]


def inductor(t, l_h, r_ohm):
    i, di, d2i, d3i, d4i = smooth_current(t)
    port = es.port_interaction("v", l_h * di + r_ohm * i, i, t[1] - t[0],
                               effort_rate=l_h * d2i + r_ohm * di, flow_rate=di)
    energy = 0.5 * l_h * i * i
    e_t = 0.5 * l_h * di * di                                     # inductive store: E_t = ½ e_L ḟ = ½ L i̇²
    d4e = l_h * (i * d4i + 4.0 * di * d3i + 3.0 * d2i * d2i)       # analytic E'''' for the FD error bound
    return port, energy, e_t, d4e


@pytest.mark.parametrize("r_ohm", [0.0, 0.4, 5.0])
def test_inductor_second_energy_derivative_is_4Et_minus_qdot(r_ohm):
    dt = 1e-3
    t = np.arange(0.0, 3.0, dt)
    l_h = 0.2
    port, energy, e_t, d4e = inductor(t, l_h, r_ohm)
    # Ë by the 3-point second difference: truncation error ≤ h²/12 max|E''''| (Taylor), plus rounding
    # ≈ 4 eps max|E| / h²; ×1.5 margin.
    edd = (energy[2:] - 2.0 * energy[1:-1] + energy[:-2]) / dt ** 2
    model = (4.0 * e_t - port.qdot_w_s)[1:-1]
    tol = 1.5 * (dt ** 2 / 12.0 * np.abs(d4e).max() + 4.0 * EPS * np.abs(energy).max() / dt ** 2)
    assert np.abs(edd - model).max() <= tol
    # the identity is not vacuous: without the tangent energy it misses by far more than the tolerance
    assert np.abs(edd + port.qdot_w_s[1:-1]).max() > 100.0 * tol
    # the series resistance drops out of Q̇ exactly (e = R f carries no reactive rate)
    port0, *_ = inductor(t, l_h, 0.0)
    np.testing.assert_allclose(port.qdot_w_s, port0.qdot_w_s, rtol=0.0,
                               atol=1e-12 * np.abs(port0.qdot_w_s).max())
    # Ṗ = e ḟ + ė f is the derivative of P = e f (central differences: O(h²), same bound argument, loose 1 %)
    dp = (port.power_w[2:] - port.power_w[:-2]) / (2.0 * dt)
    assert np.abs(dp - port.power_rate_w_s[1:-1]).max() <= 1e-2 * np.abs(port.power_rate_w_s).max()


def test_inductor_energy_space_state_space_form():
    """Ė = −E/τ + P with τ = L/(2R) (R i² = E·2R/L exactly); the trapezoidal simulation of x_z = [E; p] from a
    consistent p(0) tracks E and Ė with second-order error; an inconsistent p(0) keeps its offset for ever."""
    l_h, r_ohm = 0.2, 0.4
    model = es.EnergySpaceModel(tau_s=l_h / (2.0 * r_ohm))
    a, b_t, b_c, b_z = model.matrices()
    assert a.shape == (2, 2) and b_t.shape == (2, 1) and b_c.shape == (2, 1) and b_z.shape == (2, 2)
    assert a[0, 0] == -1.0 / model.tau_s and a[0, 1] == 0.0          # not the thesis's A[0,1] = −1/τ (CAM §5.2)

    def run(dt, offset=0.0):
        t = np.arange(0.0, 2.0 + dt / 2, dt)
        port, energy, e_t, _ = inductor(t, l_h, r_ohm)
        x0 = model.consistent_initial_state(energy[0], port.power_w[0]) + np.array([0.0, offset])
        e, p = model.simulate(dt, x0, e_t, 0.0, port.power_w, port.qdot_w_s)
        i, di, *_ = smooth_current(t)
        return e - energy, p - l_h * i * di                          # exact Ė = L i i̇

    x0 = model.consistent_initial_state(1.0, 3.0)
    assert x0[1] == pytest.approx(-1.0 / model.tau_s + 3.0)
    err_e1, err_p1 = run(2e-3)
    err_e2, err_p2 = run(1e-3)
    # trapezoidal rule is second order: halving h divides the error by ≈ 4 (3-5 allowed for the non-asymptotic part)
    for e1, e2 in ((err_e1, err_e2), (err_p1, err_p2)):
        ratio = np.abs(e1).max() / np.abs(e2).max()
        assert 3.0 < ratio < 5.0
    _, err_off = run(1e-3, offset=0.7)
    np.testing.assert_allclose(err_off - err_p2, 0.7, rtol=1e-12)    # p − Ė = p(0) − Ė(0), constant


# ------------------------------------------------------------------------------- (2) Tellegen on the SITL plant
@pytest.fixture(scope="module")
def hover_run():
    """22 s of the default (passive-bus) plant at its internal step 0.01 s, so every PlantState mean is the
    sub-step's instantaneous value: 3 s climb command, 3 s braking, then hover-ish (engine spools 4800 → 8000 rpm,
    rectifier unblocks, battery flips from discharge to charge)."""
    plant = Plant()
    dt = plant.internal_dt_s
    states = [plant.state]
    for k in range(2200):
        t = k * dt
        az = -0.5 if t < 3.0 else (0.5 if t < 6.0 else 0.0)
        states.append(plant.step(Command(accel_ned_m_s2=np.array([0.0, 0.0, az])), dt))
    series = es.PlantSeries.from_states(states, dt)
    return states, series, es.plant_interactions(series, plant.params)


def test_incidence_tellegen_and_bus_node_balance_on_the_plant(hover_run):
    states, series, res = hover_run
    assert not states[-1].on_ground and min(s.pos_ned_m[2] for s in states) < -1.0       # it flew
    assert np.any(series.gen_current_a[:100] == 0.0) and np.any(series.gen_current_a > 30.0)  # blocked, then loaded
    assert np.any(series.batt_current_a > 30.0) and np.any(series.batt_current_a < 0.0)

    d = res.interconnection.incidence
    assert d.shape == (6, 5)
    np.testing.assert_array_equal(d.sum(axis=0), 0.0)                 # every link: one head, one tail
    assert np.linalg.matrix_rank(d) == 5                               # a tree: only 1ᵀ in the left null space
    scale = np.abs(res.link_power_w).max()
    assert scale > 2000.0
    # Tellegen: Σ_i (D P)_i = 0 at every instant (rounding of the 6 sums: 16 eps × the largest link power)
    assert np.abs(res.tellegen_residual_w).max() <= 16 * EPS * scale
    # lossless links: each link's power measured at both ends agrees (same effort and flow at both ports)
    assert np.abs(res.link_mismatch_w).max() <= 16 * EPS * scale
    # each component's own port powers are what the incidence matrix delivers to it
    np.testing.assert_allclose(res.component_port_power_w, res.node_inflow_w, rtol=0.0, atol=16 * EPS * scale)

    # bus node from independent PlantState fields: V(I_g + I_b) − P_L. sitl.model.powertrain claims its bus
    # bookkeeping "to rounding"; the load power is V(I_g + I_b) of the same sub-step, so allow 64 eps × P.
    bus = res.components["bus"]
    assert np.abs(bus.port_power_w).max() <= 64 * EPS * scale
    assert np.abs(series.gen_power_w + series.batt_power_w - series.load_power_w).max() <= 64 * EPS * scale
    # the bus's reactive rate balances too (common effort V, KCL on the flows); scale = largest port Q̇
    q_scale = max(np.abs(p.qdot_w_s).max() for p in bus.ports)
    assert np.abs(bus.port_qdot_w_s).max() <= 1e-9 * q_scale

    # per-component real-power balance, E[k] − E[k−1] over step k driven by the step's flows:
    r = res.power_balance_residuals_w()
    tank = res.components["tank"]
    assert np.abs(r["tank"][1:]).max() <= 8 * EPS * np.abs(tank.energy_j).max() / series.dt_s   # rounding of E
    # battery: port evaluated at the step's start state (OCV, V1 of step k−1), E at its end: first-order timing
    # error ½|I|(|ΔOCV| + |ΔV1|) + ½|V1||ΔV1|/R1 (RC loss); asserted with a factor 2 (last sample: V1 lags, skipped)
    bp = P.default().battery
    ocv = np.array([pt.ocv_v(float(s), bp) for s in series.soc])
    v1 = es.plant_rc_voltage_v(series, bp)
    i = series.batt_current_a
    bound = np.abs(i[1:]) * (np.abs(np.diff(ocv)) + np.abs(np.diff(v1))) + np.abs(v1[1:] * np.diff(v1)) / bp.r1_ohm
    assert np.all(np.abs(r["battery"][1:-1]) <= bound[:-1] + 1e-12)
    # engine: explicit Euler uses the start-of-step speed, samples are end-of-step: error ½|Δω|(|T_e| + |T_L|),
    # asserted with a factor 2
    eng = res.components["engine"]
    w = series.engine_rpm * P.RPM_TO_RAD_S
    t_e = series.throttle_pct / 100.0 * P.default().engine.wot_torque_nm
    bound_e = np.abs(np.diff(w)) * (np.abs(t_e[1:]) + np.abs(eng.port("shaft").effort[1:]))
    assert np.all(np.abs(r["engine"][1:]) <= bound_e + 1e-9)
    assert np.abs(r["engine"][1:]).max() > 0.1                       # the speed transient is really in the data
    # static components close exactly; the generator's losses are the plant's own function
    for name in ("generator", "bus", "load"):
        assert np.abs(r[name][1:]).max() <= 16 * EPS * scale


def test_reactive_balance_of_storage_components_on_the_plant(hover_run):
    """Tank and battery are RLC-type (stores + resistors): ṗ = 4E_t + 2Q̇_C − Q̇ holds with no conversion term.
    Checked where the signals are smooth (hover, t > 8 s): central differences of p against the model, relative to
    the size of ṗ's terms (the bus solution moves every 10 ms, so allow 2 %)."""
    _, series, res = hover_run
    dt = series.dt_s
    k0 = int(8.0 / dt)
    for name in ("tank", "battery"):
        c = res.components[name]
        assert np.all(c.qdot_m_w_s == 0.0)
        resid = c.reactive_balance_residual_w_s(dt)[k0:-3]
        size = (np.abs(4.0 * c.tangent_energy_j) + np.abs(2.0 * c.qdot_c_w_s) + np.abs(c.port_qdot_w_s))[k0:-3]
        assert size.max() > 0.0
        assert np.abs(resid).max() <= 0.02 * size.max() + 1e-9


def test_coarse_log_steps_break_the_instantaneous_port_powers():
    """At 0.1 s per PlantState the powers are step means but the voltages end-of-step: the reported means still
    balance to rounding, V·I does not (this is why the module asks for one sub-step per sample)."""
    plant = Plant()
    states = [plant.state]
    for k in range(60):
        states.append(plant.step(Command(accel_ned_m_s2=np.array([0.0, 0.0, -0.5])), 0.1))
    s = es.PlantSeries.from_states(states, 0.1)
    scale = np.abs(s.load_power_w).max()
    assert np.abs(s.gen_power_w + s.batt_power_w - s.load_power_w).max() <= 64 * EPS * scale
    res = es.plant_interactions(s, plant.params)
    assert np.abs(res.components["bus"].port_power_w).max() > 1e3 * 64 * EPS * scale


# ------------------------------------------------------------------------------------- (3) thesis L_z is singular
@pytest.mark.parametrize("n, links, null", [
    (4, [(0, 1), (0, 2), (0, 3)], [0, 1, -1, 0]),                    # bus hub 0 with 3 devices (star)
    (3, [(0, 1), (1, 2)], [1, 0, -1]),                               # chain of 3
    (5, [(0, 1), (1, 2), (2, 3), (3, 4)], [1, 0, -1, 0, 1]),         # chain of 5
    (6, [(0, 1), (1, 2), (2, 4), (3, 4), (4, 5)], [0, 0, 0, 1, 0, -1]),  # the powertrain graph itself
])
def test_thesis_adjacency_lz_is_singular(n, links, null):
    lz = es.thesis_adjacency_lz(n, links)
    assert np.all(lz == lz.T) and np.all(np.diag(lz) == 0.0) and np.count_nonzero(lz) == 2 * len(links)
    v = np.array(null, float)
    np.testing.assert_array_equal(lz @ v, 0.0)                         # exact null vector: L_z⁻¹ does not exist
    assert np.linalg.matrix_rank(lz) < n
    # the incidence formulation needs no inverse: P_in = D P_links and Σ P_in = 0 for any link powers
    d = es.incidence_matrix(n, links)
    p_links = np.random.default_rng(3).normal(0.0, 1e3, len(links))
    assert abs((d @ p_links).sum()) <= 16 * EPS * np.abs(p_links).sum()


def test_powertrain_interconnection_matches_the_thesis_graph():
    ic = es.powertrain_interconnection()
    idx = {n: k for k, n in enumerate(ic.nodes)}
    lz = es.thesis_adjacency_lz(len(ic.nodes), [(idx[t], idx[h]) for _, t, h in ic.links])
    assert np.linalg.matrix_rank(lz) < len(ic.nodes)
    with pytest.raises(ValueError):
        es.incidence_matrix(3, [(1, 1)])


# -------------------------------------------------------------------------------- (4) decentralised = direct rule
def dispatch_case(seed=7, n=1200):
    rng = np.random.default_rng(seed)
    t = np.arange(n)
    load = 1500.0 + 700.0 * np.sin(2 * np.pi * t / 300.0) + np.where((t % 200) < 20, 900.0, 0.0)
    load[(t >= n - 50) & (t < n - 30)] = 3200.0                       # a climb at low SOC: generator saturates
    load = np.clip(load + rng.normal(0.0, 80.0, n), 200.0, 3200.0)
    soc = np.linspace(0.97, 0.15, n)                                   # crosses both ends of the SOC window
    v1 = rng.uniform(0.0, 0.5, n)
    return load, soc, v1


@pytest.mark.parametrize("ramp", [None, 40.0])
def test_decentralized_exchange_equals_direct_setpoint(ramp):
    load, soc, v1 = dispatch_case()
    dp = es.DispatchParams(ramp_w_s=ramp, p_dis_max_w=600.0)
    bp = P.default().battery
    dt = 1.0
    msg = es.decentralized_exchange(load, soc, dt, dp, bp, v1_v=v1)
    direct = es.direct_battery_setpoint_w(load, soc, dt, dp, bp, v1_v=v1)
    # lfilter vs the generator's running update: same recursion, different rounding order (≈ 1e-12 W at kW)
    np.testing.assert_allclose(msg.battery_setpoint_w, direct, rtol=0.0, atol=1e-9)
    np.testing.assert_allclose(msg.generator_reference_w, es.generator_reference_w(load, soc, dt, dp),
                               rtol=0.0, atol=1e-9)
    np.testing.assert_allclose(msg.generator_expected_w + msg.battery_setpoint_w, load, rtol=1e-15, atol=1e-9)
    # every branch is exercised: both clip limits of P_sup, both battery band ends, the SOC window
    sup = msg.support_request_w
    assert np.any(sup == dp.p2_min_w) and np.any(sup == dp.p_dis_max_w)
    assert np.any(msg.battery_setpoint_w == 0.0) and np.any(sup > 0.0)
    lo, hi = msg.battery_band_w[:, 0], msg.battery_band_w[:, 1]
    assert np.any(sup > hi)                                            # the SOC floor binds the band
    assert np.any((soc <= bp.soc_min) & (sup > 0.0) & (msg.battery_setpoint_w == 0.0))
    assert np.any((soc >= bp.soc_max) & (sup < 0.0) & (msg.battery_setpoint_w == 0.0))
    assert np.all((msg.battery_setpoint_w >= lo - 1e-12) & (msg.battery_setpoint_w <= hi + 1e-12))
    if ramp is not None:
        assert np.abs(np.diff(msg.generator_reference_w)).max() <= ramp * dt + 1e-9


def test_soc_feedback_sign_charges_a_low_battery():
    """Constant load, SOC below the reference: the generator raises its reference, P_sup goes negative (charge)."""
    dp = es.DispatchParams(k_soc_w=2000.0, p2_min_w=-250.0)
    bp = P.default().battery
    n = 200
    load = np.full(n, 1500.0)
    msg = es.decentralized_exchange(load, np.full(n, 0.70), 1.0, dp, bp)
    assert msg.support_request_w[-1] == pytest.approx(-200.0, abs=1e-9)     # −k_soc × 0.1
    assert msg.battery_setpoint_w[-1] < 0.0
    msg_hi = es.decentralized_exchange(load, np.full(n, 0.90), 1.0, dp, bp)
    assert msg_hi.support_request_w[-1] == pytest.approx(200.0, abs=1e-9)
