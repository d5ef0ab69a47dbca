"""companion.genset_bound: the dual bound (DP over time × engine speed) lies below every flight of its load through
the plant's powertrain, whatever the battery command, the governor's set point or the engine's stops."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion import genset_bound as gb
from companion import genset_plan as gs
from companion import optimal as opt
from sitl.model import params as P
from sitl.model import powertrain as pt
from sitl.model.params import RPM_TO_RAD_S
from sitl.plant import Powertrain


def _load(n=150, seed=3):
    """A 1-s load with cruise, climbs to near the rating and idle-like dips (seeded)."""
    rng = np.random.default_rng(seed)
    base = np.concatenate([np.full(20, 1500.0), np.full(15, 2300.0), np.full(20, 900.0), np.full(25, 1700.0),
                           np.full(10, 2400.0), np.full(n - 90, 1400.0)])
    return np.clip(base + rng.normal(0.0, 150.0, n), 300.0, 2450.0)


def _fly(load, params, command, soc0=0.8):
    """The load (1-s means, interpolated between step centres at every 0.01-s sub-step) through the powertrain with
    ``command(t, trn, last_load) -> (battery setpoint or None, engine mode, governor rpm or None)`` every 0.1 s.
    Returns (raw fuel kg, chemical energy drawn J)."""
    trn = Powertrain(params, soc0)
    centres = np.arange(load.size) + 0.5
    seen = float(load[0])
    for c in range(load.size * 10):
        t = c * 0.1
        batt, mode, rpm = command(t, trn, seen)
        co = trn.substeps(batt, mode, rpm, 0.01)
        next(co)
        for x in np.interp(t + (np.arange(10) + 0.5) * 0.01, centres, load):
            co.send(float(x))
        try:
            co.send(None)
        except StopIteration:
            pass
        seen = trn.last.load_power_w
    return trn.fuel_used_kg, opt.battery_chem_energy_j(trn.soc, soc0, params)


@pytest.fixture(scope="module")
def bound():
    p = P.variable_speed()
    load = _load()
    return p, load, gb.dual_bound(load, p)


def test_the_instant_inequality_holds_at_every_operating_point():
    """fuel(T = (S + k)/ω, ω) ≥ k/e + R(P, k) at random steady and accelerating points of the band, torque ≤ WOT
    (R is a minimum over the band's speeds, so it must lie below the plant's fuel at any one of them)."""
    p = P.variable_speed()
    ep, gp = p.engine, p.generator
    rng = np.random.default_rng(0)
    worst = math.inf
    for _ in range(3000):
        w = rng.uniform(ep.speed_floor_rpm, ep.rated_rpm) * RPM_TO_RAD_S
        pw = rng.uniform(0.0, 2500.0)
        emf = pt.generator_emf_v(w, ep, gp)
        if emf * emf < 4.0 * gp.r_droop_ohm * pw:
            continue
        _, i = pt.steady_generator(pw, emf, gp)
        if i > gp.max_current_a:
            continue
        s = pw + pt.generator_loss_w(i, w, ep, gp)
        k = rng.uniform(-800.0, 800.0)
        torque = (s + k) / w
        if torque > ep.wot_torque_nm or torque < -pt.engine_friction_w(w, ep) / w:
            continue
        fuel = pt.engine_fuel_power_w(torque, w, ep)
        worst = min(worst, fuel - (k / ep.willans_e + float(gb.step_fuel_lower_w(pw, k, p))))
    assert worst >= -1e-6, worst          # W of fuel


def test_the_grid_minimum_lies_below_the_true_minimum():
    """The secant bound of a sampled convex function is at or below its true minimum, within a grid cell's
    curvature of it."""
    rng = np.random.default_rng(1)
    x = np.linspace(0.0, 1.0, 11)
    for _ in range(200):
        x0, a, b = rng.uniform(-0.2, 1.2), rng.uniform(0.1, 10.0), rng.uniform(0.0, 1.0)
        f = a * (x - x0) ** 2 + b * np.abs(x - x0)
        xf = np.linspace(0.0, 1.0, 100001)
        true = float(np.min(a * (xf - x0) ** 2 + b * np.abs(xf - x0)))
        lb = float(gb._convex_min_lower(f[None, :])[0])
        assert lb <= true + 1e-12
        assert lb >= true - (2.0 * a * 0.1 ** 2 + 2.0 * b * 0.1)     # the two secants' spread over a cell


def test_no_flight_lands_below_the_bound(bound):
    """The genset plan's prediction, the governor's own schedule on the passive and the generator-only bus, fixed
    set points from the floor to the rated speed, and a flight that stops the engine for 20 s: each one's fuel
    corrected at the bound's λ lies above the bound (weak duality: exactly, no tolerance)."""
    p, load, b = bound
    lhv = p.fuel.lhv_j_kg
    g = gs.genset_plan(load, p, 0.8)
    pred = gs.predict(load, g, p, 0.8)
    flights = {"genset-plan": (pred.fuel_kg, opt.battery_chem_energy_j(pred.soc_end, 0.8, p))}
    flights["passive"] = _fly(load, p, lambda t, trn, seen: (None, "run", None))
    flights["gen-only"] = _fly(load, p, lambda t, trn, seen: (0.0, "run", None))
    for rpm in (4000.0, 6000.0, 8000.0):
        flights[f"{rpm:.0f} rpm"] = _fly(load, p, lambda t, trn, seen, r=rpm: (0.0, "run", r))

    def stop(t, trn, seen):
        off = 40.0 <= t < 60.0
        return ((seen / p.bus.converter_eff + 500.0) if off else 0.0), ("stop" if off else "run"), None
    flights["engine-off"] = _fly(load, p, stop)
    margins = {k: 100.0 * ((f + b.lam * e / lhv) / b.fuel_kg - 1.0) for k, (f, e) in flights.items()}
    assert min(margins.values()) > 0.0, margins
    # behind the DC-DC (every flight but the passive bus's) the converter's loss is priced too: a tighter bound
    act = gb.dual_bound(load, p, converter=True)
    assert act.fuel_kg > b.fuel_kg
    m_act = {k: 100.0 * ((f + act.lam * e / lhv) / act.fuel_kg - 1.0) for k, (f, e) in flights.items()
             if k != "passive"}
    assert min(m_act.values()) > 0.0, m_act
    # the plan's schedule comes closest (3.1 % on this harsh load: 1-s steps of up to 1.5 kW)
    assert margins["genset-plan"] == min(margins.values()) and margins["genset-plan"] < 5.0, margins


def test_the_speed_state_costs_little_and_nothing_stops(bound):
    """The flywheel term (bound less the same bound with the kinetic energy held) is small and ≤ 0 (the DP holds
    the k ≡ 0 paths' enrichment-free seconds as well), and no second with the engine stopped pays on this load."""
    p, load, b = bound
    assert -0.01 * b.fuel_kg < b.flywheel_kg <= 1e-9
    assert b.stopped_s == 0.0


def test_the_engine_crosses_its_band_within_a_step_and_bad_input_is_refused():
    up, down = gb.band_traverse_s(P.variable_speed())
    assert 0.1 < up < 1.0 and 0.1 < down < 1.0        # J = 3e-3 kg m², 4 N m: ≈ 0.3 s each way
    with pytest.raises(ValueError, match="fixed-speed"):
        gb.dual_bound(_load(), P.default())
    with pytest.raises(ValueError, match="empty"):
        gb.dual_bound([], P.variable_speed())
