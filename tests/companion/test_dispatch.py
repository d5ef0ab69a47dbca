"""Online dispatch policies (companion/dispatch.py): limits, the rules they implement, the shared interface."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion import dispatch as dp
from companion import energy_space as es
from companion import optimal as opt
from sitl.model import params as P
from sitl.model import powertrain as pt


def obs(load_w=1500.0, soc=0.8, t_s=0.0, gen_w=None, dt_s=0.1, **kw):
    gen_w = load_w if gen_w is None else gen_w
    return dp.Observation(t_s, dt_s, load_w, gen_w, 0.0, soc, 47.0, 47.5, 8000.0, True, 2.0, 20.0, **kw)


def forecast(n=600, seed=0):
    rng = np.random.default_rng(seed)
    return np.clip(1500.0 + 250.0 * rng.standard_normal(n), 300.0, 2400.0)


ONLINE = ("gen-only", "distributed", "decentralized", "ecms", "ecms-const", "mpc", "engine-off", "excitation")


@pytest.mark.parametrize("name", ONLINE)
def test_every_setpoint_is_inside_the_battery_and_rectifier_limits(name):
    """For random loads and SOCs the setpoint never asks for more than the converter would give the battery (charge
    1C, discharge 10C, SOC window) except the engine-off policies' 'carry everything' command, which the bus clamps
    to the load: checked separately."""
    p = P.default()
    pol = dp.make_policy(name)
    f = forecast()
    pol.reset(p, 0.8, f, 1.0, float(f.size))
    rng = np.random.default_rng(1)
    for k in range(300):
        o = obs(load_w=float(rng.uniform(200.0, 2600.0)), soc=float(rng.uniform(0.21, 0.94)), t_s=k * 0.1)
        eng, rpm = pol.engine_command(o)
        sp = pol.dispatch(o)
        assert eng in ("run", "stop") and (rpm is None or rpm > 0)
        assert sp is not None and math.isfinite(sp)
        if eng == "stop":
            continue
        chg, dis = dp.soc_limits_w(o.soc, p)
        assert -chg - 1e-6 <= sp, (name, k, sp, chg)
        if name not in ("distributed",):             # distributed's plan is clamped by the bus (rectifier rule)
            assert sp <= dis + 1e-6


def test_passive_gives_no_command():
    pol = dp.make_policy("passive")
    pol.reset(P.default(), 0.8)
    assert pol.dispatch(obs()) is None and not pol.active


def test_unknown_policy_names_the_known_ones():
    with pytest.raises(ValueError, match="known: passive"):
        dp.make_policy("fastest")


def test_ecms_on_an_affine_map_leaves_the_battery_idle_at_its_own_equivalence():
    """Affine Willans map, s = s0 = F' (the Willans slope): a discharged terminal joule saves F'·η_conv of fuel and
    costs s·(1 + R0 loss) > that; a charged one costs F'/η_conv and earns at most s: idle (0 W) is the unique
    minimiser."""
    p = P.affine_map()
    pol = dp.Ecms(adaptive=False, ramp_w_s=None)
    pol.reset(p, 0.8, forecast(), 1.0, 600.0)
    for load in (600.0, 1200.0, 1800.0, 2300.0):
        assert pol.dispatch(obs(load_w=load)) == 0.0


def test_adaptive_ecms_charges_when_low_and_discharges_when_high():
    p = P.default()
    pol = dp.Ecms(adaptive=True, ramp_w_s=None)
    pol.reset(p, 0.8, forecast(), 1.0, 600.0)
    assert pol.dispatch(obs(soc=0.6)) < 0.0
    pol.reset(p, 0.8, forecast(), 1.0, 600.0)
    assert pol.dispatch(obs(soc=0.93)) > 0.0


def test_ecms_respects_the_generator_ramp():
    """Variable speed, 300 W/s at 0.1 s: the generator power (load − bus battery power) moves ≤ 30 W per period when the load
    steps by 1 kW; the battery takes the step."""
    p = P.variable_speed()                 # "auto" ramps a governed variable-speed genset only
    pol = dp.Ecms(adaptive=True)
    pol.reset(p, 0.8, forecast(), 1.0, 600.0)
    assert pol.ramp_w_s == 300.0
    fixed = dp.Ecms(adaptive=True)
    fixed.reset(P.default(), 0.8, forecast(), 1.0, 600.0)
    assert fixed.ramp_w_s is None
    eta = p.bus.converter_eff
    pg = []
    for k in range(20):
        load = 1200.0 if k < 5 else 2200.0
        sp = pol.dispatch(obs(load_w=load, t_s=0.1 * k))
        bus = sp * eta if sp >= 0 else sp / eta
        pg.append(load - bus)
    assert np.max(np.abs(np.diff(pg[1:]))) <= 30.0 + 1e-6


def test_decentralized_equals_the_energy_space_exchange():
    """The policy and companion.energy_space.decentralized_exchange implement CAM §5.4 independently: same
    support request (bus side) for the same load and SOC sequence, when both use the same reference filter, SOC gain
    and ramp."""
    p = P.default()
    rng = np.random.default_rng(3)
    n = 200
    load = 1500.0 + 300.0 * np.sin(np.arange(n) / 15.0) + 50.0 * rng.standard_normal(n)
    soc = 0.8 + 0.02 * np.sin(np.arange(n) / 40.0)
    pol = dp.Decentralized(tau_s=20.0, k_soc_w=3000.0, ramp_w_s=300.0)
    pol.reset(p, 0.8)
    ours = []
    for k in range(n):
        o = obs(load_w=float(load[k]), soc=float(soc[k]), t_s=0.1 * k)
        ours.append(pol.generator_reference_w(o))
    ref = es.generator_reference_w(load, soc, 0.1, es.DispatchParams(
        tau_lpf_s=20.0, k_soc_w=3000.0, soc_ref=0.8, p2_min_w=-1e9, p_dis_max_w=1e9, p_gen_min_w=0.0,
        p_gen_rated_w=p.generator.rated_power_w, ramp_w_s=300.0), lpf0_w=float(load[0]))
    # both are the same first-order filter, SOC term, ramp and clamp in the same step form: they agree to float
    # rounding (measured 1e-12 W on ~1.5 kW). Was < 25 W, which a wrong filter constant or a missing ramp would pass.
    assert np.max(np.abs(np.asarray(ours) - np.asarray(ref))) < 1e-6


def test_governor_operating_point_keeps_a_reserve_only_when_asked():
    """Variable speed: the zero-reserve speed is the plant's own schedule; a reserve raises it so that
    P + reserve fits under WOT torque; a fixed-speed genset has nothing to choose."""
    p = P.variable_speed()
    ep = p.engine
    base = dp.governor_rpm_for(1500.0, 0.0, p)
    mech = 1500.0 + p.generator.no_load_loss_w
    assert base == pytest.approx(pt.speed_schedule_rad_s(mech, ep) / P.RPM_TO_RAD_S)
    more = dp.governor_rpm_for(1500.0, 600.0, p)
    assert more > base
    assert (mech + 600.0) <= ep.wot_torque_nm * more * P.RPM_TO_RAD_S + 1e-6
    assert dp.governor_rpm_for(1500.0, 600.0, P.default()) is None


def test_engine_off_lands_on_the_battery_when_the_pack_can_carry_the_rest():
    """Flat 1.5 kW forecast over 600 s: the landing window is the final stretch whose energy (with the 5 % margin)
    the charger can put in beforehand at 70 % of the 1C limit; at its start the engine stops only if the pack
    holds that energy above SOC0, and then stays stopped to the end (no restart) while the SOC falls towards
    SOC0."""
    p = P.default()
    f = np.full(600, 1500.0)
    pol = dp.EngineOff()
    pol.reset(p, 0.8, f, 1.0, 600.0)
    bat = opt.planning_battery(p, 0.8, None)
    t0 = pol.window_start_s
    assert 0.0 < t0 < 600.0
    need = (600.0 - t0) * 1500.0 * 1.05
    chg, _ = dp.soc_limits_w(0.8, p)
    assert need <= 0.7 * chg * bat.eta_chg * bat.eta_dis * t0 + 1500.0 * 1.05   # fillable (one step of slack)
    soc_ok = 0.8 + need / (bat.e_per_soc_j * bat.eta_dis) + 0.002
    soc_short = 0.8 + 0.5 * need / (bat.e_per_soc_j * bat.eta_dis)
    assert pol.engine_command(obs(soc=soc_ok, t_s=t0 - 5.0))[0] == "run"      # before the window: keep running
    assert pol.engine_command(obs(soc=soc_short, t_s=t0))[0] == "run"         # not enough in the pack
    assert pol.engine_command(obs(soc=soc_ok, t_s=t0))[0] == "stop"
    assert pol.dispatch(obs(soc=soc_ok, t_s=t0 + 0.1)) > 1500.0 / p.bus.converter_eff
    drop = (soc_ok - 0.8) / (10.0 * (600.0 - t0))
    for k in range(1, int(10 * (600.0 - t0))):
        assert pol.engine_command(obs(soc=soc_ok - drop * k, t_s=t0 + 0.1 * k))[0] == "stop"


def test_distributed_spends_the_usable_energy_on_the_forecast():
    """The thesis's rule (CAM §5.3): the plan spends the whole usable energy down to soc_min (degenerate LP)."""
    p = P.default()
    f = forecast(300)
    pol = dp.Distributed()
    pol.reset(p, 0.8, f, 1.0, 300.0)
    bat = opt.planning_battery(p, 0.8, None)
    e_avail = (0.8 - p.battery.soc_min) * bat.e_per_soc_j * bat.eta_dis
    # HiGHS's primal feasibility tolerance (1e-7, on rows scaled by Δt·P ≈ 1e3) leaves ~1e-4 of the budget
    assert float(np.sum(pol.plan_bus_w)) == pytest.approx(min(e_avail, float(np.sum(f))), rel=1e-3)


def test_planned_replay_follows_the_plans_generator_power():
    p = P.default()
    gen = np.full(10, 1200.0)
    pol = dp.Planned(gen, np.full(11, 0.8), 1.0)
    pol.reset(p, 0.8)
    sp = pol.dispatch(obs(load_w=1700.0, soc=0.8, t_s=3.2))
    assert sp * p.bus.converter_eff == pytest.approx(500.0, abs=1e-6)


def test_excitation_steps_are_seeded_held_and_turned_back_toward_soc0():
    """The identification flight's battery: one seeded draw in ±500 W per 15 s (whatever the control rate), 0 before
    20 s, charging when the SOC has fallen 0.05 below SOC0 and discharging when it is 0.05 above (its sign flipped,
    the draw's size kept), inside the pack's limits."""
    p = P.default()

    def run(dt_s, soc_of_t=lambda t: 0.8):
        pol = dp.make_policy("excitation")
        pol.reset(p, 0.8)
        return [pol.dispatch(obs(t_s=k * dt_s, dt_s=dt_s, soc=soc_of_t(k * dt_s))) for k in range(int(200 / dt_s))]

    a, b = run(0.1), run(0.5)
    assert a[::5] == b and all(v == 0.0 for v in a[:200])               # the same steps at 10 Hz and 2 Hz
    steps = a[200::150]                                                  # one per hold: (200 - 20) / 15 = 12
    assert len(steps) == 12 and all(len(set(a[200 + 150 * i:350 + 150 * i])) == 1 for i in range(12))
    chg, dis = dp.soc_limits_w(0.8, p)
    assert min(steps) >= -chg - 1e-9 and max(steps) <= 500.0 and max(steps) > 250.0
    assert any(v == -chg for v in steps)                                 # a charge draw beyond 1C is clamped
    low = run(0.1, lambda t: 0.74)[200:]
    high = run(0.1, lambda t: 0.86)[200:]
    assert all(v < 0 for v in low) and all(v > 0 for v in high)
