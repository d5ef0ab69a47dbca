"""``logtools identify`` on logs without fuel (issue 13, item 11): the lateral model and the electrical load model
with their uncertainty, cross-check and held-back validation, the fuel parameters listed as not identifiable, exit 0.

Three logs: a real ArduCopter 3.3 quad flight (``dronekit_log171.bin``), ArduPilot's own SITL (the Loweheiser
hybrid fixture, its fuel channels dropped) and our own plant (``sitl run --log``, its fuel channels dropped), where
the truth is known: the load model's hover power against the plant's, b against the plant's drag."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from infra.errors import LogError
from tests.logpaths import REPO, shared_log

FUEL_PARAMS = ("theta0", "theta1", "alpha", "beta", "gamma", "inv_T_f")
FUEL_COLUMNS = ("fuel_l", "fuel_frac", "fuel_flow_l_h", "fuel_used_l")
ARDUPILOT = REPO / "tests" / "data" / "ardupilot"


def run(tool, *args):
    return subprocess.run([sys.executable, "-m", f"{tool}.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=REPO, env={**__import__("os").environ, "MAVLINK20": "1"}, timeout=600)


def _ingest_without_fuel(log, mass_kg, out):
    """``logtools ingest --mass-kg`` as a user runs it, then the fuel channels dropped (a log without fuel)."""
    from logtools.dataset import read_parquet, write_parquet

    full = out.with_name(out.stem + "_full.parquet")
    r = run("logtools", "ingest", log, "-o", full, "--mass-kg", mass_kg, "-q")
    assert r.returncode == 0, r.stderr
    df, meta = read_parquet(str(full))
    write_parquet(df.drop(columns=[c for c in FUEL_COLUMNS if c in df.columns]), meta, str(out))
    return out


def _identify(dataset, tmp_path):
    out = tmp_path / "params.json"
    r = run("logtools", "identify", dataset, "-o", out)
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr
    return json.loads(out.read_text()), r.stdout


def _common_checks(res, stdout):
    """What every fuel-less result carries: b with std, the load model with its validation, fuel not identifiable."""
    P = res["params"]
    assert res["model"] == "hybrid" and res["fuel_identified"] is False
    for k in ("b_x", "b_y"):
        assert P[k]["identifiable"] and P[k]["value"] > 0, P[k]
        # an uncertainty that says something: finite, positive, below half the value
        assert 0 < P[k]["std"] < 0.5 * P[k]["value"], P[k]
    for k in FUEL_PARAMS:
        assert P[k]["identifiable"] is False and P[k]["value"] is None and "no fuel channel" in P[k]["reason"]
        assert k in res["not_identifiable"]
    hov = res["load_params"]["hover_power_w"]
    assert hov["value"] > 0 and 0 < hov["std"] < 0.1 * hov["value"], hov
    val = res["validation"]["load"]
    assert val["samples"] > 0 and math.isfinite(val["rmse_w"]) and math.isfinite(val["r2"]), val
    assert res["hybrid_model_params"]["gamma_kg_j"] is None
    assert set(res["cross_check"]["lateral_halves"]) == {"b_x", "b_y"}
    assert "load hover_power_w" in stdout and "not identifiable (no fuel channel" in stdout


def test_dronekit_log171_quad_without_fuel(tmp_path):
    """A real ArduCopter 3.3 quad flight (~4 min, no fuel, one battery monitor), ingested with --mass-kg 1.5 (an
    assumed mass for a 4 x 10" quad; the log carries none). The flight mostly hovers or cruises slowly, so the
    load model's hover power must be close to the mean power the log measured: within 10 % (the slow forward
    flight changes a multirotor's power by a few % at these speeds, which is all the model may differ by)."""
    log = shared_log("dronekit_log171.bin")
    ds = _ingest_without_fuel(log, 1.5, tmp_path / "dk.parquet")
    res, stdout = _identify(ds, tmp_path)
    _common_checks(res, stdout)
    assert res["params"]["m_dry"]["fixed_to"] == 1.5
    assert res["load_power_source"] == "batt_power_w"
    # The two halves of the flight agree on the drag (within 3 combined sigma: the cross-check passes here).
    assert all(v["agree"] for v in res["cross_check"]["lateral_halves"].values()), res["cross_check"]
    from logtools.dataset import read_parquet
    df, _ = read_parquet(str(ds))
    t0, t1 = res["segment_s"]
    seg = df[(df["time_s"] >= t0) & (df["time_s"] <= t1)]["batt_power_w"].to_numpy()
    hov = res["load_params"]["hover_power_w"]["value"]
    assert abs(hov - np.nanmean(seg)) < 0.10 * np.nanmean(seg), (hov, np.nanmean(seg))
    # The ground time before take-off (a drifting EKF height at ~10 W) is not in the stretch used.
    assert np.nanmin(seg) > 0.3 * np.nanmedian(seg)


def test_ardupilot_sitl_loweheiser_log_without_fuel(tmp_path):
    """ArduPilot's own SITL (tests/data/ardupilot/loweheiser.bin: a hexa in GUIDED with a 56 s N/E velocity
    pattern), its fuel channels dropped. Mass 3.0 kg: the SITL multicopter's default model mass (ArduPilot
    libraries/SITL/SIM_Frame.h, ``default_model.mass``). The load is load_power_w (generator + battery)."""
    log = ARDUPILOT / "loweheiser.bin"
    if not log.exists():
        pytest.skip(f"{log} not in this checkout")
    ds = _ingest_without_fuel(log, 3.0, tmp_path / "lw.parquet")
    res, stdout = _identify(ds, tmp_path)
    _common_checks(res, stdout)
    assert res["load_power_source"] == "load_power_w"
    assert all(v["agree"] for v in res["cross_check"]["lateral_halves"].values()), res["cross_check"]
    # The velocity pattern is what the lateral model is for: the held-back velocities are followed (fit > 0 %:
    # better than their mean) by the model trained on the first 80 %.
    st = res["validation"]["lateral"]["states"]
    assert st["vx_m_s"]["fit_percent"] > 0 and st["vy_m_s"]["fit_percent"] > 0, st


@pytest.fixture(scope="module")
def plant_result(tmp_path_factory):
    """Our own plant, flown by `sitl run --mission M1 --auto` for 400 s and logged to DataFlash, ingested with the
    plant's take-off mass and a full tank (15.04 + 2.96 = 18.0 kg), fuel channels dropped."""
    from sitl.model.params import default

    tmp = tmp_path_factory.mktemp("plant")
    log = tmp / "m1.bin"
    # the heading held (WP_YAW_BEHAVIOR 0): the model's drag axes are north/east (CAM §2.4), the plant's the
    # airframe's; they coincide only while the nose stays north (docs/logtools.md, identify's limits)
    parm = tmp / "fixed_heading.parm"
    parm.write_text("WP_YAW_BEHAVIOR 0\n")
    r = run("sitl", "run", "--mission", "M1", "--auto", "--speed", "max", "--duration", "400", "--seed", "1",
            "--log", log, "--params", parm)
    assert r.returncode == 0, r.stderr
    p = default()
    mass = p.airframe.take_off_mass_kg + p.fuel.tank_l * p.fuel.density_kg_l
    ds = _ingest_without_fuel(log, mass, tmp / "m1.parquet")
    res, stdout = _identify(ds, tmp)
    return res, stdout, p, mass, tmp / "params.json"


def test_plant_log_without_fuel_recovers_the_plant(plant_result):
    from sitl.model.rotor import hover_electrical_power_w

    res, stdout, p, mass, _ = plant_result
    _common_checks(res, stdout)
    a = p.airframe
    hov = res["load_params"]["hover_power_w"]
    truth = hover_electrical_power_w(hov["at_mass_kg"], a)
    assert hov["at_mass_kg"] == pytest.approx(mass)
    assert abs(hov["value"] - truth) < 0.05 * truth, (hov, truth)            # the 5 %
    # b: 6 %, the tolerance of the fuelled end-to-end test (test_identify_hybrid): the force is reconstructed
    # from a lagging attitude and a differentiated vz, the plant's drag acts in the heading frame, the model's in NED.
    P = res["params"]
    assert abs(P["b_x"]["value"] - a.drag_b_x_n_s_m) < 0.06 * a.drag_b_x_n_s_m, P["b_x"]
    assert abs(P["b_y"]["value"] - a.drag_b_y_n_s_m) < 0.06 * a.drag_b_y_n_s_m, P["b_y"]
    # FM and η each within 5 % of the plant's: the acceleration the fit sees is a differentiated velocity and the
    # mass is taken constant while 0.1 kg of fuel burns (0.8 % of the rotor power).
    L = res["load_params"]
    assert abs(L["figure_of_merit"]["value"] - a.figure_of_merit) < 0.05 * a.figure_of_merit, L
    assert L["eta_motor_esc"]["identifiable"] and abs(L["eta_motor_esc"]["value"] - a.eta_motor_esc) \
        < 0.05 * a.eta_motor_esc, L
    # Held back: the load over the last 20 % is predicted to R² >= 0.9 with an RMSE under 3 % of hover power,
    # far better than the training part's mean power.
    v = res["validation"]["load"]
    assert v["r2"] >= 0.9 and v["rmse_w"] < 0.03 * truth and v["rmse_w"] < 0.5 * v["rmse_constant_w"], v
    cc = res["cross_check"]
    assert cc["load_halves_agree"] and all(x["agree"] for x in cc["lateral_halves"].values()), cc


def test_load_model_is_the_plant_equation():
    """The fitted model is sitl.model.rotor.load_power_w: with the plant's own airframe, the load equation at rest
    is the plant's hover power, and in steady level flight its level-flight power (one equation, not a copy)."""
    from sitl.model.params import default
    from sitl.model.rotor import hover_electrical_power_w, level_flight_electrical_power_w, load_power_w

    a = default().airframe
    m = 18.0
    assert load_power_w(m, (0, 0, 0), (0, 0, 0), a) == pytest.approx(hover_electrical_power_w(m, a), rel=1e-12)
    for v in (3.0, 8.0, 12.0):
        assert load_power_w(m, (v, 0, 0), (0, 0, 0), a) == pytest.approx(level_flight_electrical_power_w(m, v, a),
                                                                       rel=1e-12)
    # climbing costs power (the thrust's work on the climb): m g v_c / η more at 1 m/s, within the floor-free range
    up = load_power_w(m, (0, 0, -1.0), (0, 0, 0), a) - load_power_w(m, (0, 0, 0), (0, 0, 0), a)
    assert up > 0.9 * m * 9.80665 * 1.0 / a.eta_motor_esc


def _lateral_only_dataset(seed=0, n=3000, m=2.0, b=(0.5, 0.8)):
    """m v̇ = F − b v simulated at 100 Hz and sampled at 10 Hz (5 min), the force a smooth random sequence, the
    velocity with 0.02 m/s of white noise: a log with position, velocity and forces but no power channel."""
    import pandas as pd

    rng = np.random.default_rng(seed)
    h, per = 0.01, 10
    steps = n * per
    F = np.zeros((steps, 2))
    for k in range(1, steps):                       # AR(1), ~2 s correlation, ~3 N
        F[k] = 0.995 * F[k - 1] + rng.normal(0, 0.3, 2)
    v = np.zeros((steps, 2))
    x = np.zeros((steps, 2))
    for k in range(1, steps):
        v[k] = v[k - 1] + h * (F[k - 1] - np.array(b) * v[k - 1]) / m
        x[k] = x[k - 1] + h * v[k - 1]
    s = slice(0, steps, per)
    t = np.arange(n) * h * per
    noise = rng.normal(0, 0.02, (n, 2))
    return pd.DataFrame({"time_s": t, "x_m": x[s, 0], "y_m": x[s, 1], "z_m": np.full(n, -10.0),
                         "vx_m_s": v[s, 0] + noise[:, 0], "vy_m_s": v[s, 1] + noise[:, 1], "vz_m_s": np.zeros(n),
                         "fx_n": F[s, 0], "fy_n": F[s, 1]})


def test_no_power_channel_gives_the_lateral_model_alone():
    """Without a battery monitor the lateral model is still identified (b recovered within 5 %: the 10 Hz sampling
    of a force that changes within a sample and the velocity noise), and the load model is listed as not
    identifiable with the reason; with a generator but no load channel likewise (the battery is not the load)."""
    from logtools.identify import identify

    df = _lateral_only_dataset()
    r = identify(df, mass_known_kg=2.0)
    assert r["fuel_identified"] is False and r["load_model_params"] is None
    for k, truth in (("b_x", 0.5), ("b_y", 0.8)):
        v = r["params"][k]
        assert abs(v["value"] - truth) < 0.05 * truth, v
    for v in r["load_params"].values():
        assert v["identifiable"] is False and "no battery monitor" in v["reason"]
    assert "skipped" in r["validation"]["load"]
    rng = np.random.default_rng(1)
    df["batt_power_w"] = 100.0 + rng.normal(0, 5, len(df))
    df["gen_power_w"] = 300.0 + rng.normal(0, 5, len(df))
    r = identify(df, mass_known_kg=2.0)
    assert r["load_model_params"] is None
    assert all("generator but no load_power_w" in v["reason"] for v in r["load_params"].values())


def test_too_little_flight_is_a_clean_error():
    """On the ground all the time (height under 1 m): LogError, as with fuel."""
    from logtools.identify import identify

    df = _lateral_only_dataset(n=600)
    df["z_m"] = -0.5
    with pytest.raises(LogError, match="too few complete airborne samples"):
        identify(df, mass_known_kg=2.0)


def test_cli_on_a_lateral_only_dataset_exits_0(tmp_path):
    """The whole command on a dataset written in the canonical format: exit 0, the load model reported as not
    identifiable in the output and on stdout."""
    from logtools.dataset import write_parquet

    ds = tmp_path / "lat.parquet"
    write_parquet(_lateral_only_dataset(), {"mass_kg": 2.0, "sources": {
        "fx_n": "thrust from attitude, m = 2 kg", "fy_n": "thrust from attitude, m = 2 kg"}}, str(ds))
    res, stdout = _identify(ds, tmp_path)
    assert res["params"]["m_dry"]["fixed_to"] == 2.0 and res["load_model_params"] is None
    assert "load hover_power_w    not identifiable (no load_power_w" in stdout
