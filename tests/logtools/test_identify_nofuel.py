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
    r = run("sitl", "run", "--mission", "M1", "--auto", "--speed", "max", "--duration", "400", "--seed", "1",
            "--log", log)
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


def test_no_power_channel_is_a_clean_error():
    """A dataset with position and forces but no battery monitor: LogError naming the missing columns."""
    import pandas as pd

    from logtools.identify import identify

    n = 600
    t = np.arange(n) * 0.1
    rng = np.random.default_rng(0)
    df = pd.DataFrame({"time_s": t, "x_m": np.cumsum(rng.normal(0, 0.1, n)), "y_m": np.cumsum(rng.normal(0, 0.1, n)),
                       "z_m": np.full(n, -10.0), "vx_m_s": rng.normal(0, 1, n), "vy_m_s": rng.normal(0, 1, n),
                       "vz_m_s": np.zeros(n), "fx_n": rng.normal(0, 5, n), "fy_n": rng.normal(0, 5, n)})
    with pytest.raises(LogError, match="load_power_w or batt_power_w"):
        identify(df, mass_known_kg=2.0)
    # a generator on the bus without a load channel: the battery is not the load, said so
    df["batt_power_w"] = 100.0 + rng.normal(0, 5, n)
    df["gen_power_w"] = 300.0 + rng.normal(0, 5, n)
    with pytest.raises(LogError, match="generator but no load_power_w"):
        identify(df, mass_known_kg=2.0)
