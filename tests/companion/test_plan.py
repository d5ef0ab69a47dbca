"""companion.planner and `companion plan`: the speed DP, the time rule, the genset part, the bound, plan vs flown."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from companion import planner as pl
from companion.cli import main
from sitl.model import missions as ms
from sitl.model import params as P
from sitl.model.params import WindParams
from sitl.model.rotor import level_flight_electrical_power_w
from sitl.model import powertrain as pt


def _straight(length_m=600.0, wind=(0.0, 0.0, 0.0)) -> ms.Mission:
    """Climb, a straight out and back, a hover: small enough for a test, long enough to cruise."""
    wps = (ms.Waypoint(0.0, 0.0, -10.0, ms.CLIMB_SPEED_M_S, 5.0), ms.Waypoint(length_m, 0.0, -10.0, 10.0, 5.0),
           ms.Waypoint(0.0, 0.0, -10.0, 10.0, 0.0))
    m = ms.Mission("T", 0.0, wps, 10.0, WindParams(tuple(wind), 0.0), None, 10.0, 0)
    return pl.nominal_mission(m)


def test_time_free_cruise_is_the_minimum_fuel_per_km_speed():
    # on a long straight the plan cruises at the speed that minimises F(P(v))/v of the one model (±0.2 m/s: the
    # grid is 0.1 m/s and the mass falls a little along the leg)
    p = P.default()
    m = _straight(1500.0)
    sp = pl.plan_speeds(m, p)
    mass = p.airframe.take_off_mass_kg + p.fuel.tank_l * p.fuel.density_kg_l
    vs = np.arange(4.0, 20.0, 0.05)
    per_m = [pt.steady_fuel_power_w(level_flight_electrical_power_w(mass, v, p.airframe), p) / v for v in vs]
    best = vs[int(np.argmin(per_m))]
    cruise = np.median(sp.speeds_m_s[5:-5])
    assert abs(cruise - best) < 0.2, (cruise, best)
    # the speed steps between pieces obey the limits: ≤ 2 m/s and v² changes ≤ 2·a·L
    lim = pl.PlanLimits()
    v = sp.speeds_m_s
    legs = sp.legs
    for k in range(1, len(v)):
        if legs[k - 1].hold_s == 0.0 and not (legs[k - 1].fixed or legs[k].fixed):
            assert abs(v[k] - v[k - 1]) <= lim.step_dv_m_s + 1e-9
            assert abs(v[k] ** 2 - v[k - 1] ** 2) <= 2 * lim.track_accel_frac * lim.accel_m_s2 * 10.0 + 1e-6


def test_deadline_and_price_of_time():
    p = P.default()
    m = _straight(600.0)
    free = pl.plan_speeds(m, p)
    fastest = pl.plan_speeds(m, p, time_price_l_per_h=1e4)
    assert fastest.path_time_s < free.path_time_s - 2.0
    t = 0.5 * (free.path_time_s + fastest.path_time_s)
    late = pl.plan_speeds(m, p, arrive_by_s=t)
    assert late.path_time_s <= t + 1e-6                       # the deadline holds
    assert late.fuel_kg >= free.fuel_kg                       # and costs fuel: free is the minimum
    assert late.time_price_l_per_h > 0.0
    paid = pl.plan_speeds(m, p, time_price_l_per_h=late.time_price_l_per_h)
    assert paid.path_time_s <= free.path_time_s               # a price of time never slows the flight
    with pytest.raises(pl.PlanError, match="impossible"):
        pl.plan_speeds(m, p, arrive_by_s=30.0)


def test_headwind_leg_flies_at_a_higher_airspeed_than_the_tailwind_leg():
    # out north into a 5 m/s wind from the north (a headwind), back with it: fuel per ground metre is minimised at a
    # higher airspeed into the wind than with it (the best-range rule); the difference must be > 1 m/s
    p = P.default()
    sp = pl.plan_speeds(_straight(1200.0, wind=(-5.0, 0.0, 0.0)), p)
    src = np.array([leg.source for leg in sp.legs])
    out = np.median(sp.speeds_m_s[src == 1])
    back = np.median(sp.speeds_m_s[src == 2])
    assert (out + 5.0) - (back - 5.0) > 1.0, (out, back)


def test_affine_map_genset_part_saves_nothing_and_the_bound_is_below_the_plan():
    # affine Willans at fixed speed: the LP dispatch on the planned load saves nothing against generator-only
    # (at most 0.01 %: HiGHS tolerances). It may lose a little: the take-off's first second draws 2.8 kW (the
    # cascade's climb kick, flown 2.79 kW on M1), above the 2.5 kW rating, which the LP must take from the battery
    # and put back through its round trip, where generator-only runs past the rating (measured -0.013 %: the round
    # trip's 8 % on the 0.37 kJ above the rating; -0.03 % allows twice that). On every map the bound is ≤ the plan;
    # on variable_speed the plan's fuel is flown through the powertrain (companion.genset_plan: the governor's
    # transients and its torque reserve, which the static bound does not charge; 2.4 % measured), so 3 % there.
    m = _straight(600.0)
    for preset, max_saving in (("affine_map", 0.01), ("variable_speed", None)):
        p = P.PRESETS[preset]()
        r = pl.plan(m, p)
        if max_saving is not None:
            assert -0.03 < r.predicted_planned["genset_saving_pct"] < max_saving
        assert r.bound["gap_pct"] >= -1e-6
        assert r.bound["gap_pct"] < (2.0 if max_saving is not None else 3.0)


def test_planned_vs_flown_within_1_percent_in_process(tmp_path):
    # M1 (calm, seed 0): the plan's predicted SOC-corrected fuel against the planned flight flown generator-only
    # on the in-process plant (the 1 %); the plan must save fuel against the nominal flight, and track
    from companion.plan_table import flown_corrected_l
    p = P.default()
    m = ms.get_mission("M1", 0)
    r = pl.plan(m, p, with_bound=False)
    flown, rms = flown_corrected_l(r.planned, p)
    pred = r.predicted_planned["fuel_corrected_l"]
    assert abs(flown / pred - 1.0) < 0.01, (flown, pred)
    nominal, _ = flown_corrected_l(r.mission, p)
    assert flown < 0.9 * nominal                           # ≥ 10 % saved with time free
    assert rms < 2.0                                       # the planned reference is flyable (nominal: ~4 m)
    d = pl.plan_to_dict(r)
    nom2, planned2 = pl.plan_from_dict(json.loads(json.dumps(d)))
    assert len(planned2.waypoints) == len(r.planned.waypoints)
    assert planned2.duration_s == r.planned.duration_s


def test_the_lateral_laws_flight_is_predicted_within_1_percent_in_process():
    # companion run flies the lqr-aware law by default: its preview tracks the planned reference's speed steps where
    # the cascade lags and overshoots, so the plan predicts that flight too (fuel_corrected_lqr_aware_l: the cascade's
    # prediction plus the two motions' difference). M1: the law's flight in process against it, and the two
    # predictions apart by the two flights' difference within 0.5 % of the fuel (measured on M3's plan: predicted
    # -2.2 %, flown -2.0 %; over MAVLink on our vehicle -0.58 % from the law's prediction, -2.75 % from the cascade's)
    from companion.plan_table import flown_corrected_l
    p = P.default()
    r = pl.plan(ms.get_mission("M1", 0), p, with_bound=False)
    pred = r.predicted_planned
    law, rms = flown_corrected_l(r.planned, p, lateral=pl.PREDICTED_LAW)
    cascade, _ = flown_corrected_l(r.planned, p)
    assert abs(law / pred["fuel_corrected_lqr_aware_l"] - 1.0) < 0.01, (law, pred)
    assert pred["fuel_corrected_lqr_aware_l"] == pytest.approx(pred["fuel_corrected_l"] + pred["lqr_aware_delta_l"],
                                                               abs=2e-4)                  # plan.json's 4 decimals
    assert abs(pred["lqr_aware_delta_l"] - (law - cascade)) < 0.005 * cascade, (pred["lqr_aware_delta_l"], law - cascade)
    assert rms < 2.0


def _square(side_m=120.0, laps=3, wind=(-4.0, 3.0, 0.0), w20_kt=0.0) -> ms.Mission:
    """Laps of a square at 10 m/s in a mean wind: every heading to the wind, turns, a climb and a stop."""
    wps = [ms.Waypoint(0.0, 0.0, -10.0, ms.CLIMB_SPEED_M_S, 2.0)]
    for _ in range(laps):
        for n, e in ((side_m, 0.0), (side_m, side_m), (0.0, side_m), (0.0, 0.0)):
            wps.append(ms.Waypoint(n, e, -10.0, 10.0, 0.0))
    wps.append(ms.Waypoint(0.0, 0.0, -10.0, 10.0, 2.0))
    return pl.nominal_mission(ms.Mission("S", 0.0, tuple(wps), 10.0, WindParams(tuple(wind), w20_kt), None, 10.0, 0))


def test_prediction_is_within_1_percent_of_the_flights_calm_and_in_gusts():
    # calm: the planned square in a 5 m/s mean wind, predicted against the flight (measured -0.55 %; on the
    # reference's own motion, which misses the cascade's lag, catch-up and overshoot at the corners, +4.5 %). In M2's
    # moderate turbulence one flight is a random draw: over the same path the flown fuel spreads by 1.6 % (one sd, 24
    # turbulence seeds; the gusts' first-order term does not average out over a few minutes), so the 1 % is asserted
    # on the mean of 24 flights, whose standard error is 0.33 % (measured mean -0.69 %)
    import dataclasses

    from companion.plan_table import flown_corrected_l
    p = P.default()
    calm = pl.plan(_square(), p, with_bound=False)
    flown, _ = flown_corrected_l(calm.planned, p)
    assert abs(flown / calm.predicted_planned["fuel_corrected_l"] - 1.0) < 0.01
    gusty = pl.plan(_square(w20_kt=WindParams.moderate((1.0, 0.0, 0.0)).w20_kt), p, with_bound=False)
    pred = gusty.predicted_planned["fuel_corrected_l"]
    errs = np.array([flown_corrected_l(dataclasses.replace(gusty.planned, seed=s), p)[0] / pred - 1.0
                     for s in range(24)])
    assert abs(errs.mean()) < 0.01, errs
    # the spread is real (measured 1.61 %), and the planner's estimate of it (the fuel's first-order response to each
    # gust component over the Dryden correlation) is within 40 % of it: predicted 2.04 %, the sd of 24 draws has a
    # 15 % standard error, and the estimate leaves out how the vehicle gives way to a gust
    sd = errs.std(ddof=1)
    prof = pl.predict_profile(gusty.planned, p)
    assert sd > 0.005 and abs(prof.fuel_sd_kg / prof.fuel_gen_only_kg / sd - 1.0) < 0.4, (sd, prof.fuel_sd_kg)


def test_each_gusty_flight_is_predicted_within_1_percent_in_its_own_gusts():
    # M2's five seeds: the plan's expectation misses one flight by up to 1.6 % (the draw), but the prediction in the
    # seed's own gusts (the plant's Dryden draws replayed on the cascade's flight, plan.json's
    # fuel_seed_corrected_l) holds every flight within the 1 % (measured -0.43 to -0.64 %: the passive
    # battery smooths the 0.1-s gust load the prediction burns on the generator's map). On the variable-speed
    # genset, where the governor pays for what the load does inside the plan's second, seed 0 flown by genset-plan
    # (the converter holding the generator's power): 139.39 against 138.88 mL in its own gusts, and against the
    # expectation 139.19 mL, whose governor's cost from three other draws is 1.68 mL (1.2 %; above 2 % while the
    # battery setpoint was held per period, and without it the 1-s profile alone fell 4.7 % short then); seeds 0-4
    # within -0.42 to +0.88 % of the expectation, +0.02 to +0.43 % of their own gusts' prediction
    from companion.plan_table import flown_corrected_l
    p = P.default()
    errs = []
    for seed in range(5):
        r = pl.plan(ms.get_mission("M2", seed), p, with_bound=False)
        flown, _ = flown_corrected_l(r.planned, p)
        errs.append(flown / r.predicted_planned["fuel_seed_corrected_l"] - 1.0)
    assert max(abs(e) for e in errs) < 0.01, errs
    vs = P.variable_speed()
    r = pl.plan(ms.get_mission("M2", 0), vs, with_bound=False)
    flown, _ = flown_corrected_l(r.planned, vs, policy="genset-plan", forecast=True)
    assert abs(flown / r.predicted_planned["fuel_seed_corrected_l"] - 1.0) < 0.01
    assert abs(flown / r.predicted_planned["fuel_corrected_l"] - 1.0) < 0.01
    assert r.predicted_planned["gust_governor_l"] > 0.005 * r.predicted_planned["fuel_corrected_l"]
    calm = pl.plan(ms.get_mission("M1", 0), p, with_bound=False)
    assert "fuel_seed_corrected_l" not in calm.predicted_planned          # calm air: the expectation is the flight


def test_gust_points_and_the_tracking_speed_limit():
    # the 6 gust points' mean of the rotor load against a 7³-point Gauss-Hermite expectation over the Dryden gusts
    # of M2 (σ_u = σ_v 2.9, σ_w 1.5 m/s): within 12 W (1 %) from hover to 22 m/s airspeed (the 8 ±σ corners it
    # replaced were off by 20 W at 6 m/s); the tracked motion's speed limit is the in-process flight's
    from companion.evaluate import reference_speed_limit_m_s
    from sitl.model.rotor import load_power_w
    p = P.default()
    m2 = ms.get_mission("M2", 0)
    pts = pl.gust_points_ned(m2)
    assert len(pts) == 6 and pl.gust_points_ned(ms.get_mission("M1", 0)) is None
    from sitl.model.wind import dryden_scales
    _, _, _, su, sv, sw = dryden_scales(m2.altitude_m, m2.wind.w20_kt)
    w = np.asarray(m2.wind.mean_ned_m_s) / np.linalg.norm(m2.wind.mean_ned_m_s)
    axes = (su * w, sv * np.array([-w[1], w[0], 0.0]), sw * np.array([0.0, 0.0, 1.0]))
    x, wt = np.polynomial.hermite_e.hermegauss(7)
    wt = wt / wt.sum()
    for v in (0.0, 2.0, 6.0, 10.0, 16.0, 22.0):
        va = np.array([v, 0.0, 0.0])
        f = lambda g: load_power_w(20.0, va - g, (0.0, 0.0, 0.0), p.airframe)
        gh = sum(a * b * c * f(xa * axes[0] + xb * axes[1] + xc * axes[2])
                 for xa, a in zip(x, wt) for xb, b in zip(x, wt) for xc, c in zip(x, wt))
        assert abs(np.mean([f(g) for g in pts]) - gh) < 12.0, v
    for name in ("M1", "M3", "M5"):
        m = ms.get_mission(name, 0)
        assert pl.reference_speed_limit_m_s(m) == reference_speed_limit_m_s(m)


def test_cli_plan_writes_json_and_waypoints_and_rejects_bad_input(tmp_path, capsys):
    out = tmp_path / "plan.json"
    wp = tmp_path / "m.waypoints"
    mission = tmp_path / "in.waypoints"
    from infra.mavlink.mission import wpl_text
    from companion.mission_plan import mission_wire_items
    mission.write_text(wpl_text(mission_wire_items(_straight(300.0))))
    assert main(["plan", "--mission", str(mission), "--no-bound", "-q", "-o", str(out)]) == 0
    d = json.loads(out.read_text())
    assert d["format"] == pl.PLAN_FORMAT and d["predicted"]["planned"]["fuel_corrected_l"] > 0
    assert main(["plan", "--mission", str(mission), "--no-bound", "-q", "--format", "waypoints", "-o", str(wp)]) == 0
    assert wp.read_text().startswith("QGC WPL 110") and "\t178\t" in wp.read_text()     # DO_CHANGE_SPEED
    bad = tmp_path / "bad.json"
    capsys.readouterr()
    for argv in (["plan", "--mission", str(mission), "--arrive-by", "5", "-o", str(bad)],
                 ["plan", "--mission", "M9", "-o", str(bad)],
                 ["plan", "--mission", str(mission), "--wind", "3", "-o", str(bad)],
                 ["evaluate", "--missions", "M1", "--plan", str(mission), "-o", str(bad)]):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "Traceback" not in err, err
        assert not bad.exists()


def test_wind_from_log_recovers_the_plants_wind(tmp_path):
    # a hover then a 5 m/s cruise north in a steady (3, −4) m/s wind on the in-process plant, logged as the canonical
    # dataset's columns: the estimate is within 0.2 m/s per axis (the mass is the take-off mass, the flight's
    # fuel burn and the position loop's small accelerations are the error), and `companion plan` plans in it
    import pandas as pd

    from sitl.autopilot import Autopilot
    from sitl.plant import Command, Plant
    p = P.default()
    plant = Plant(p, seed=0, wind=WindParams((3.0, -4.0, 0.0), 0.0), soc0=0.8)
    ap = Autopilot()
    st = plant.state
    rows = []
    for k in range(900):
        t = k * 0.1
        tgt = np.array([5.0 * max(0.0, t - 30.0), 0.0, -10.0])
        vel = np.array([5.0 if t > 30.0 else 0.0, 0.0, 0.0])
        acc = ap.position_control(st, tgt, vel_ff_m_s=vel, dt_s=0.1, speed_xy_m_s=12.0)
        st = plant.step(Command(acc, 0.0, None, "run", None, False), 0.1)
        if k >= 200:
            rows.append(dict(time_s=t, vx_m_s=st.vel_ned_m_s[0], vy_m_s=st.vel_ned_m_s[1], vz_m_s=st.vel_ned_m_s[2],
                             roll_rad=st.roll_rad, pitch_rad=st.pitch_rad, yaw_rad=st.yaw_rad))
    df = pd.DataFrame(rows)
    n, e, used = pl.mean_wind_from_log(df["time_s"], df[["vx_m_s", "vy_m_s", "vz_m_s"]].to_numpy(), df["roll_rad"],
                                       df["pitch_rad"], df["yaw_rad"], p)
    assert abs(n - 3.0) < 0.2 and abs(e + 4.0) < 0.2 and used > 300, (n, e, used)
    path = tmp_path / "flight.parquet"
    df.to_parquet(path)
    out = tmp_path / "plan.json"
    assert main(["plan", "--mission", "M4", "--wind-from-log", str(path), "--no-bound", "-q", "-o", str(out)]) == 0
    wind = json.loads(out.read_text())["mission"]["wind_mean_ned_m_s"]
    assert abs(wind[0] - 3.0) < 0.2 and abs(wind[1] + 4.0) < 0.2
    (tmp_path / "bad.parquet").write_text("not parquet")
    assert main(["plan", "--mission", "M4", "--wind-from-log", str(tmp_path / "bad.parquet"), "-o",
                 str(tmp_path / "x.json")]) == 2
    assert not (tmp_path / "x.json").exists()


def test_no_flown_policy_beats_the_bound_on_variable_speed():
    # the bound (engine-speed envelope, lossless battery) below what the plant burns with its real governor: the
    # planned flight flown with three policies on the variable-speed genset lands at least 0.1 % above the bound's
    # fuel (the margin), whatever the governor's transients do
    from companion.plan_table import flown_corrected_l
    p = P.variable_speed()
    r = pl.plan(_straight(600.0), p)
    bound = r.bound["fuel_l"]
    for policy in ("passive", "gen-only", "ecms"):
        flown, _ = flown_corrected_l(r.planned, p, policy=policy)
        assert flown > bound * (1.0 - 0.001), (policy, flown, bound)


def test_speed_cycles_store_no_energy_between_pieces():
    # the kinetic energy is bought at the dearer of two pieces' marginal prices and sold at the cheaper one: priced
    # at one piece's own price, M4's plan on the variable-speed genset (whose map is more curved) alternated 14.3 /
    # 14.6 / 13.2 m/s piece by piece after the drop (a lossless store between pieces of different load, ±500 W of
    # load, 3 % more predicted fuel than the smooth plan). On every free leg the speed now rises, holds and falls:
    # at most one change from slowing to speeding up per leg (none: the count measured)
    m = ms.get_mission("M4", 0)
    for preset in ("default", "variable_speed"):
        sp = pl.plan_speeds(m, P.PRESETS[preset]())
        src = np.array([leg.source for leg in sp.legs])
        for k in np.unique(src):
            dv = np.diff(sp.speeds_m_s[src == k])
            dv = dv[np.abs(dv) > 1e-9]
            rises_after_a_fall = int(np.sum((dv[1:] > 0) & (dv[:-1] < 0)))
            assert rises_after_a_fall == 0, (preset, int(k), sp.speeds_m_s[src == k])


def test_the_gap_to_the_bound_compares_one_time_window():
    # each flight lasts until 10 s after its arrival, rounded up to a second: M5's plan arrives 0.22 s after the
    # bound's fine DP and got a whole second more of hover (0.3 mL, 0.24 % of its fuel), which was most of its
    # 0.54 % gap. Over one window the gap is the issue's ≤ 0.5 % (0.31 % measured)
    m = ms.get_mission("M5", 0)
    a = pl.nominal_mission(m)
    b = dataclasses.replace(a, duration_s=a.duration_s + 1.0)
    assert pl.same_window(a, b).duration_s == b.duration_s
    assert pl.same_window(b, a).duration_s == a.duration_s
    far = dataclasses.replace(a, duration_s=a.duration_s - 20.0)
    assert pl.same_window(a, far).duration_s == a.duration_s       # it has not arrived by then: its own window
    r = pl.plan(m, P.default())
    assert 0.0 <= r.bound["gap_pct"] <= 0.5, r.bound
