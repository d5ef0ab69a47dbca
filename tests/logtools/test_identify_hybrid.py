"""Identification of the corrected hybrid model (logtools.identify.hybrid) on data with a known truth: datasets
simulated with sitl.model.hybrid itself (several parameter sets, seeded sensor noise like real logs), and a sitl
vehicle flight logged to DataFlash and ingested back (end to end). Bad input must give a LogError."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from infra.errors import LogError
from logtools.identify.hybrid import identify_hybrid
from sitl.model import hybrid
from tests.logtools.simdata_hybrid import DENSITY_KG_L, hybrid_dataset, param_sets

FIELD = {"b_x": "b_x_n_s_m", "b_y": "b_y_n_s_m", "theta0": "theta0_kg_s", "theta1": "theta1_kg_j",
         "alpha": "alpha_kg_j", "beta": "beta_kg_j", "gamma": "gamma_kg_j", "m_dry": "dry_mass_kg",
         "wind_x": "wind_x_m_s", "wind_y": "wind_y_m_s", "inv_T_f": "inv_t_f_1_s"}
TOL = {"b_x": 0.03, "b_y": 0.03, "theta0": 0.10, "theta1": 0.10, "alpha": 0.10, "beta": 0.10, "gamma": 0.10}


def _check(r, p, tol, inside, where):
    for k, v in r["params"].items():
        if v["value"] is None or k not in FIELD:
            continue
        truth = getattr(p, FIELD[k])
        if k in tol:
            assert abs(v["value"] - truth) <= tol[k] * abs(truth), (where, k, v["value"], truth)
        inside.append(abs(v["value"] - truth) <= 2.0 * v["std"])


def test_recovery_on_hybrid_model_data_known_dry_mass():
    """Three parameter sets x two seeds, 10-minute logs with measured fuel flow: b within 3 %, the fuel map
    (θ0, θ1 = γ, α, β) within 10 %, and the 2-sigma bands hold the truth in >= 90 % of (parameter, seed) cases."""
    inside = []
    for name, p in param_sets().items():
        for seed in (0, 1):
            r = identify_hybrid(hybrid_dataset(p, seed=seed), dry_mass_kg=p.dry_mass_kg)
            assert r["model"] == "hybrid" and r["params"]["m_dry"]["value"] is None
            _check(r, p, TOL, inside, (name, seed))
            assert r["params"]["inv_T_f"]["identifiable"] is False and r["params"]["inv_T_f"]["fixed_to"] == 0.0
            assert r["params"]["theta1"]["tied_to"] == "gamma"
            assert r["params"]["gamma"]["value"] > 0  # the physical sign: discharge saves fuel
            # The EKF + RTS cross-check, started from the physical prior (not from the fit), lands on the same
            # answer within the bands, and its own bands hold the truth as well.
            assert r["ekf_vs_least_squares_disagree"] == [], (name, seed, r["ekf_vs_least_squares_disagree"])
            for k in TOL:
                v = r["params"][k]
                if "value_ekf" in v:
                    truth = getattr(p, FIELD[k])
                    assert abs(v["value_ekf"] - truth) <= TOL[k] * abs(truth), (name, seed, k, v["value_ekf"])
                    inside.append(abs(v["value_ekf"] - truth) <= 2.0 * v["std_ekf"])
    assert np.mean(inside) >= 0.9, np.mean(inside)


def test_dry_mass_identified_from_measured_thrust():
    p = param_sets()["plant"]
    inside = []
    for seed in (2, 3, 4):
        r = identify_hybrid(hybrid_dataset(p, seed=seed))
        m = r["params"]["m_dry"]
        assert m["identifiable"] and abs(m["value"] - p.dry_mass_kg) < 0.02 * p.dry_mass_kg, m
        _check(r, p, TOL, inside, seed)
    assert np.mean(inside) >= 0.9, np.mean(inside)


def test_reconstructed_forces_make_the_mass_unidentifiable():
    p = param_sets()["A"]
    df = hybrid_dataset(p, seed=5)
    take_off = p.dry_mass_kg + df["fuel_l"].iloc[0] * 0.74
    # What ingest(mass_kg=M) holds: the force of a vehicle of constant mass M at the logged attitude.
    m_t = p.dry_mass_kg + df["fuel_l"].to_numpy() * 0.74
    df["fx_n"] *= take_off / m_t
    df["fy_n"] *= take_off / m_t
    r = identify_hybrid(df, mass_known_kg=take_off)
    m = r["params"]["m_dry"]
    assert m["value"] is None and m["std"] is None and not m["identifiable"]
    assert "m_dry" in r["not_identifiable"] and any("m is not identifiable" in n for n in r["notes"])
    assert abs(m["fixed_to"] - p.dry_mass_kg) < 0.02
    for k in ("b_x", "b_y", "gamma", "theta0"):
        truth = getattr(p, FIELD[k])
        assert abs(r["params"][k]["value"] - truth) < TOL[k] * truth, k
    assert r["force_inputs"].startswith("reconstructed")


def test_fuel_level_only_gives_honest_wide_bands():
    """Without a fuel-flow channel the fuel map comes from the level (output error): much weaker, but the bands
    say so (they hold the truth), and the drag is unaffected."""
    inside = []
    for seed in (0, 1, 2):
        p = param_sets()["plant"]
        r = identify_hybrid(hybrid_dataset(p, seed=seed, flow=False), dry_mass_kg=p.dry_mass_kg)
        assert "level" in r["fit"]["fuel"]["source"]
        _check(r, p, {"b_x": 0.03, "b_y": 0.03}, inside, seed)
    assert np.mean(inside) >= 0.9, np.mean(inside)


def test_long_log_identifies_inv_t_f_jointly_with_theta0():
    p = param_sets()["plant"]
    df = hybrid_dataset(p, seed=7, duration_s=3700.0, dt_log=0.5)
    r = identify_hybrid(df, dry_mass_kg=p.dry_mass_kg)
    v = r["params"]["inv_T_f"]
    assert v["identifiable"] and abs(v["value"] - 0.0) <= 2.5 * v["std"], v
    # m_f/T_f and θ0 trade off over a burn: θ0 is looser than on a short log, but within its band.
    t0 = r["params"]["theta0"]
    assert abs(t0["value"] - p.theta0_kg_s) <= 2.5 * t0["std"], t0
    assert abs(r["params"]["gamma"]["value"] - p.gamma_kg_j) < 0.05 * p.gamma_kg_j


def test_output_carries_the_model_for_companion():
    p = param_sets()["plant"]
    df = hybrid_dataset(p, seed=0, duration_s=300.0)
    r = identify_hybrid(df, dry_mass_kg=p.dry_mass_kg)
    mp = hybrid.HybridModelParams(**r["hybrid_model_params"])
    assert mp.theta1_kg_j == mp.gamma_kg_j and mp.dry_mass_kg == p.dry_mass_kg
    for k, v in r["params"].items():
        assert {"value", "std", "unit", "identifiable"} <= set(v), k
    assert len(r["dataset_sha256"]) == 64 and r["fit"]["fuel"]["r2"] > 0.5
    r2 = identify_hybrid(df, dry_mass_kg=p.dry_mass_kg, segment=(60.0, 300.0))
    assert r2["segment_s"][0] >= 60.0 and r2["dataset_sha256"] != r["dataset_sha256"]


# ---------------------------------------------------------------------------------------------------- bad input
@pytest.fixture(scope="module")
def short_df():
    return hybrid_dataset(param_sets()["plant"], seed=0, duration_s=120.0)


def test_missing_columns(short_df):
    with pytest.raises(LogError, match="lacks the columns.*fx_n"):
        identify_hybrid(short_df.drop(columns=["fx_n"]))
    with pytest.raises(LogError, match="fuel_flow_l_h or fuel_l"):
        identify_hybrid(short_df.drop(columns=["fuel_flow_l_h", "fuel_l"]))
    nan_fuel = short_df.copy()
    nan_fuel["fuel_flow_l_h"] = np.nan
    nan_fuel["fuel_l"] = np.nan
    with pytest.raises(LogError, match="lacks the columns"):
        identify_hybrid(nan_fuel)


@pytest.mark.parametrize("col", ["fx_n", "fy_n", "batt_power_w"])
def test_constant_input_is_refused(short_df, col):
    df = short_df.copy()
    df[col] = 3.0
    with pytest.raises(LogError, match=f"{col} is constant"):
        identify_hybrid(df)


def test_too_short(short_df):
    with pytest.raises(LogError, match="too few"):
        identify_hybrid(short_df.iloc[:200])
    with pytest.raises(LogError, match="too few"):
        identify_hybrid(short_df, segment=(50.0, 60.0))
    grounded = short_df.copy()
    grounded["z_m"] = 0.0
    with pytest.raises(LogError, match="airborne"):
        identify_hybrid(grounded)


def test_nan_gaps(short_df):
    df = short_df.copy()
    df.loc[df.index[::250], "vx_m_s"] = np.nan          # a NaN every 25 s: no 30 s stretch survives
    with pytest.raises(LogError, match="no gap-free stretch"):
        identify_hybrid(df)
    df = short_df.copy()
    df.loc[df.index[300:310], "batt_power_w"] = np.nan   # one gap: the longest stretch is used, and said so
    r = identify_hybrid(df)
    assert r["trimmed_to_longest_gap_free_stretch"] and any("gaps" in n for n in r["notes"])
    assert r["samples"] == len(df) - 310
    jump = short_df.drop(index=short_df.index[400:420])  # a time jump without NaN is a gap as well
    assert identify_hybrid(jump)["trimmed_to_longest_gap_free_stretch"]


# ---------------------------------------------------------------------------------------------- end to end
#: our vehicle flies with the nose held north: the model's drag axes are north/east (CAM §2.4), the plant's the
#: airframe's, and they coincide only at that heading (docs/logtools.md, identify's limits)
FIXED_HEADING = {"WP_YAW_BEHAVIOR": 0}


def test_sitl_vehicle_log_end_to_end(tmp_path):
    """plant -> vehicle (AUTO mission) -> FlightLog DataFlash (noisy) -> ingest(mass_kg) -> identify_hybrid,
    compared with model_params(plant params).

    The flight: slow legs (1-3.5 m/s) between random waypoints, with the battery's DC-DC setpoint stepped every
    15 s in ±500 W (an identification flight: on a passive bus P_b follows the load and is not an input). The
    tolerances are what the plant really is, not the model:

    * b_x, b_y 6 %: the plant's drag is the model's function, but the force is reconstructed from attitude (the
      plant's attitude lags the command; az is a differentiated vz) and resampled by ingest: ~1-3 % off.
    * γ 15 %: the plant's fuel map (Willans line over a governed rpm schedule) is not linear; model_params takes
      its ±100 W secant at hover, the log spans ±500 W about cruise power.
    * θ0 not to 10 %: θ0 is the hover burn minus θ1·P_hov, ~13 % of the burn, so a 7 % slope difference moves it
      by ~40 %; the hover burn θ0 + θ1·P_hov(m) itself is compared to 5 %.
    * α, β within a factor 2: in the plant the rotor power also changes with speed by translational lift (induced
      power falls), which the model's F·v term cannot carry, so α and β absorb it.
    """
    import logtools
    from sitl.flightlog import FlightLog
    from sitl.model.missions import Waypoint
    from sitl.plant import Plant
    from infra.mavlink.mission import mission_items_from_waypoints
    from sitl.vehicle import Vehicle

    plant = Plant(seed=0)
    truth = hybrid.model_params(plant.params)
    rng = np.random.default_rng(3)
    wps = [Waypoint(0.0, 0.0, -10.0, 1.5, 5.0)] + [
        Waypoint(float(rng.uniform(-40, 40)), float(rng.uniform(-40, 40)), -10.0, float(rng.uniform(1.0, 3.5)), 0.0)
        for _ in range(40)]
    v = Vehicle(plant, period_s=0.1, mission=mission_items_from_waypoints(wps, 10.0, None), params=FIXED_HEADING)
    path = tmp_path / "ident.bin"
    log = FlightLog(path, params=dict(v.params), seed=0, noise=True).open(plant.state.fuel_capacity_l, 5.0)
    ems = np.random.default_rng(1)

    def step_battery(veh):
        if veh.time_s > 20.0 and int(round(veh.time_s * 10)) % 150 == 0:
            veh.set_battery_setpoint(float(ems.uniform(-500.0, 500.0)))

    v.on_step.append(step_battery)
    log.attach(v)
    assert v.arm(True).ok and v.set_mode("AUTO").ok
    v.advance(600.0)
    log.close()
    fuel0_kg = plant.params.fuel.tank_l * plant.params.fuel.density_kg_l
    df = logtools.ingest(path, mass_kg=truth.dry_mass_kg + fuel0_kg)
    r = identify_hybrid(df)                      # the mass is read from the dataset's attrs
    P = r["params"]
    assert P["m_dry"]["value"] is None and abs(P["m_dry"]["fixed_to"] - truth.dry_mass_kg) < 0.01
    assert abs(P["b_x"]["value"] - truth.b_x_n_s_m) < 0.06 * truth.b_x_n_s_m, P["b_x"]
    assert abs(P["b_y"]["value"] - truth.b_y_n_s_m) < 0.06 * truth.b_y_n_s_m, P["b_y"]
    assert abs(P["gamma"]["value"] - truth.gamma_kg_j) < 0.15 * truth.gamma_kg_j, P["gamma"]
    # The EKF cross-check meets the same tolerances on the vehicle's log.
    for k, tol in (("b_x", 0.06), ("b_y", 0.06), ("gamma", 0.15)):
        want_k = getattr(truth, FIELD[k])
        assert abs(P[k]["value_ekf"] - want_k) < tol * want_k, (k, P[k])
    m = truth.dry_mass_kg + fuel0_kg
    hover = lambda th0, th1: th0 + th1 * hybrid.hover_power_w(m, truth)  # noqa: E731
    got, want = hover(P["theta0"]["value"], P["theta1"]["value"]), hover(truth.theta0_kg_s, truth.theta1_kg_j)
    assert abs(got - want) < 0.05 * want, (got, want)
    assert P["theta0"]["value"] > 0
    for k in ("alpha", "beta"):
        assert 0.5 < P[k]["value"] / getattr(truth, FIELD[k]) < 2.0, (k, P[k])
    assert abs(P["wind_x"]["value"]) < 0.1 and abs(P["wind_y"]["value"]) < 0.1
    # The log has the generator's power: γ again as the fuel-flow slope against it, which agrees.
    cc = r["cross_check"]
    assert not cc["gamma_disagrees"] and abs(cc["gamma_from_gen_power"]["value"] - truth.gamma_kg_j) \
        < 0.05 * truth.gamma_kg_j


def test_sitl_passive_bus_fuel_map_is_flagged_not_silently_wrong(tmp_path):
    """On a passive bus P_b follows the load (the battery takes the transients), so it is no independent input,
    and the rotor power's speed dependence the model lacks lands in γ (near 0 on M1 at 10 m/s). The drag is still
    fine; the fuel map is flagged by the generator-power cross-check and a note."""
    import logtools
    from sitl.flightlog import FlightLog
    from sitl.model.missions import get_mission
    from sitl.plant import Plant
    from infra.mavlink.mission import mission_items_from_waypoints
    from sitl.vehicle import Vehicle

    ms = get_mission("M1", 0)
    plant = Plant(seed=0, wind=ms.wind)
    truth = hybrid.model_params(plant.params)
    v = Vehicle(plant, period_s=0.1, mission=mission_items_from_waypoints(ms.waypoints, ms.altitude_m, None),
                params=FIXED_HEADING)
    path = tmp_path / "m1.bin"
    log = FlightLog(path, params=dict(v.params), seed=0, noise=True).open(plant.state.fuel_capacity_l, 5.0)
    log.attach(v)
    assert v.arm(True).ok and v.set_mode("AUTO").ok
    v.advance(400.0)
    log.close()
    r = identify_hybrid(logtools.ingest(path, mass_kg=truth.dry_mass_kg + 4.0 * 0.74))
    P = r["params"]
    assert abs(P["b_x"]["value"] - truth.b_x_n_s_m) < 0.06 * truth.b_x_n_s_m
    assert P["cda_x"]["identifiable"]                       # M1 cruises at 10 m/s: quadratic drag excited
    assert abs(P["cda_x"]["value"] - truth.cda_x_m2) < 0.1 * truth.cda_x_m2
    assert r["cross_check"]["gamma_disagrees"] and P["gamma"]["disagrees_with_generator_slope"]
    assert any("passive bus" in n for n in r["notes"]) and any("not trustworthy" in n for n in r["notes"])


def test_mass_from_attrs_matches_explicit_argument():
    p = dataclasses.replace(param_sets()["plant"])
    df = hybrid_dataset(p, seed=1, duration_s=200.0)
    df.attrs["hybrid_uav"] = {"mass_kg": 18.0, "sources": {"fx_n": "thrust from attitude, m = 18.0 kg"}}
    a = identify_hybrid(df)
    b = identify_hybrid(df, mass_known_kg=18.0)
    assert a["params"]["b_x"]["value"] == b["params"]["b_x"]["value"] and a["params"]["m_dry"]["value"] is None


def test_held_back_validation_of_the_hybrid_model():
    p = param_sets()["plant"]
    r = identify_hybrid(hybrid_dataset(p, seed=0), dry_mass_kg=p.dry_mass_kg)
    v = r["validation"]
    assert v["held_back_s"] == pytest.approx(0.2 * r["duration_s"], abs=0.5)
    # Fitted on the first 80 % only, the model predicts the last 20 % open loop: velocity to a few cm/s (the
    # simulated turbulence is not in the inputs), burnt fuel to 0.1 %.
    assert v["states"]["vx_m_s"]["fit_percent"] > 80.0 and v["states"]["vy_m_s"]["fit_percent"] > 80.0
    assert v["states"]["fuel_kg"]["fit_percent"] > 99.0


def test_timescale_check_uses_the_position_time_scale():
    # With 1/T_f = 0 the slow time scale is the position's; m/b_y ~ 26 s against ~60 s does not separate, and the
    # result says so with the numbers (the thesis's ε used T_f = 398 s, an artefact of its fuel equation).
    p = param_sets()["plant"]
    df = hybrid_dataset(p, seed=0)
    r = identify_hybrid(df, dry_mass_kg=p.dry_mass_kg)
    ts = r["timescale"]
    assert ts["t_slow_source"] == "position"
    # The true ε_y: the given dry mass plus the mean fuel on board (the simulated level), over the plant's b_y and
    # the log's position time scale. The identified one differs only by b_y's error, whose own std on this log is
    # 1.4 % of b_y: 5 % is over 3 of those (the mass is not identified: it is given and measured).
    m_kg = p.dry_mass_kg + float(np.nanmean(df["fuel_l"])) * DENSITY_KG_L
    assert ts["epsilon"]["y"] == pytest.approx(m_kg / p.b_y_n_s_m / ts["t_slow_s"]["y"], rel=0.05)
    assert ts["verdict"] in ("justified", "not justified") and "ε" in ts["summary"]
