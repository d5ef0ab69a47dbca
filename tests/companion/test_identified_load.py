"""The companion consumes a params.json from a log without fuel (issue 13, item 11): the lateral laws design on its
drag, the dispatch policies plan on its load model, and an inconsistent or partial one is exit 2 naming the field.

The params.json is the real thing: our plant flown by ``sitl run --auto`` and logged, ingested with its take-off
mass, the fuel channels dropped, ``logtools identify``."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from companion import evaluate as ev
from companion.dispatch import Observation, make_policy
from sitl.model import missions as ms
from sitl.model import params as P
from tests.logpaths import REPO
from tests.net import free_port

ENV = {**os.environ, "MAVLINK20": "1"}


def run(tool, *args, timeout=600):
    return subprocess.run([sys.executable, "-m", f"{tool}.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=REPO, env=ENV, timeout=timeout)


@pytest.fixture(scope="module")
def identified(tmp_path_factory):
    """(params.json path, its content): the plant's M1 flight (300 s), identified without fuel."""
    from logtools.dataset import read_parquet, write_parquet

    tmp = tmp_path_factory.mktemp("ident")
    log, full, ds, out = tmp / "m1.bin", tmp / "full.parquet", tmp / "m1.parquet", tmp / "params.json"
    r = run("sitl", "run", "--mission", "M1", "--auto", "--speed", "max", "--duration", "300", "--seed", "2",
            "--log", log)
    assert r.returncode == 0, r.stderr
    p = P.default()
    mass = p.airframe.take_off_mass_kg + p.fuel.tank_l * p.fuel.density_kg_l
    assert run("logtools", "ingest", log, "-o", full, "--mass-kg", mass, "-q").returncode == 0
    df, meta = read_parquet(str(full))
    write_parquet(df.drop(columns=[c for c in df.columns if c.startswith("fuel_")]), meta, str(ds))
    r = run("logtools", "identify", ds, "-o", out)
    assert r.returncode == 0, r.stderr
    model = json.loads(out.read_text())
    assert model["fuel_identified"] is False
    return out, model


def test_fuelless_model_sets_the_design_airframe_drag_and_load(identified):
    _, model = identified
    p = P.default()
    d = ev.design_params_from_identified(model, p)
    hmp, lmp = model["hybrid_model_params"], model["load_model_params"]
    assert d.airframe.drag_b_x_n_s_m == hmp["b_x_n_s_m"] and d.airframe.drag_b_y_n_s_m == hmp["b_y_n_s_m"]
    assert d.airframe.figure_of_merit == lmp["figure_of_merit"] and d.airframe.eta_motor_esc == lmp["eta_motor_esc"]
    # only the airframe is the identified one: the plant's battery, engine and fuel stay
    assert d.battery == p.battery and d.engine == p.engine and d.fuel == p.fuel
    assert ev.has_load_model(model)


def test_forecast_from_the_identified_load_model_tracks_the_plant(identified):
    """The dispatch's mission-plan forecast from the identified load model against the plant's own forecast flight
    (the plant flown in the mean wind): the mission's mean load within 3 % (measured ~1 %: the model forecast
    follows the reference, the plant's flight lags it and climbs from the ground) and the hover segments' level
    within 5 %."""
    _, model = identified
    p = P.default()
    d = ev.design_params_from_identified(model, p)
    m = ms.get_mission("M1", 0)
    f_model = ev.forecast_from_load_model(m, d)
    f_plant = ev.forecast_load(m, p)
    n = min(f_model.size, f_plant.size)
    assert abs(f_model[:n].mean() - f_plant[:n].mean()) < 0.03 * f_plant[:n].mean(), \
        (f_model[:n].mean(), f_plant[:n].mean())
    # the load model is a different model: a forecast from the plant's own airframe is not identical to it
    f_prior = ev.forecast_from_load_model(m, p)
    assert np.max(np.abs(f_prior - f_model)) > 1.0


def _decisions(policy_name, params, forecast, load_w):
    """The policy's battery setpoints over 120 s of one fixed observation sequence, after reset on ``forecast``."""
    pol = make_policy(policy_name)
    pol.reset(params, 0.8, forecast, ev.PLAN_DT_S, float(forecast.size) * ev.PLAN_DT_S)
    out = []
    for k in range(1200):
        t = k * 0.1
        load = float(load_w[min(int(t), load_w.size - 1)])
        obs = Observation(t, 0.1, load, load, 0.0, 0.8, 50.0, 50.0, 6000.0, True, 2.9, 18.0)
        out.append(pol.dispatch(obs))
    return np.array(out, float)


@pytest.mark.parametrize("policy", ["mpc", "distributed"])
def test_the_identified_load_model_enters_the_policy_decision(identified, policy):
    """The forecast-planning policies decide on the identified load model: the same observations with the forecast
    from the identified model and from that model with a 10 % lower figure of merit (hover power +11 %) give
    different battery setpoints (measured: a planned difference of tens of W), while the same model twice gives
    the same ones (the difference is the load model's, nothing else's)."""
    _, model = identified
    p = P.default()
    d = ev.design_params_from_identified(model, p)
    worse = dataclasses.replace(d, airframe=dataclasses.replace(d.airframe,
                                                                figure_of_merit=0.9 * d.airframe.figure_of_merit))
    m = ms.get_mission("M1", 0)
    f1, f2 = ev.forecast_from_load_model(m, d), ev.forecast_from_load_model(m, worse)
    assert f2.mean() > 1.05 * f1.mean()                          # the model change is a real load change
    obs_load = ev.forecast_load(m, p)                            # what the vehicle measures: the plant's load
    a = _decisions(policy, p, f1, obs_load)
    b = _decisions(policy, p, f1, obs_load)
    c = _decisions(policy, p, f2, obs_load)
    np.testing.assert_array_equal(a, b)
    assert np.max(np.abs(a - c)) > 10.0, np.max(np.abs(a - c))


def test_evaluate_plans_on_the_identified_load(identified):
    """``evaluate_group(plan_load="identified")`` flies the mpc policy on the forecast of the identified load model:
    its fuel differs from the same policy planned on the plant's forecast (the forecast enters the flight), and it
    flies the mission no worse against the limits (the plant-planned mpc itself has ~1.4 s of bus undervoltage on
    M1: a baseline property, not the load model's)."""
    _, model = identified
    p = P.default()
    d = ev.design_params_from_identified(model, p)
    rows_i = ev.evaluate_group("M1", 0, ("mpc",), p, 0.8, design_params=d, plan_load="identified")
    rows_p = ev.evaluate_group("M1", 0, ("mpc",), p, 0.8, design_params=d, plan_load="plant")
    fi, fp = rows_i[0]["fuel_used_l"], rows_p[0]["fuel_used_l"]
    assert fi != fp and abs(fi - fp) < 0.05 * fp, (fi, fp)     # a different plan, the same mission
    assert rows_i[0]["violations_s"] <= rows_p[0]["violations_s"] + 0.5, (rows_i[0], rows_p[0])
    with pytest.raises(ev.EvaluationError, match="plan_load"):
        ev.evaluate_group("M1", 0, ("mpc",), p, 0.8, plan_load="identified")


def _write(tmp_path, model, name="params.json"):
    path = tmp_path / name
    path.write_text(json.dumps(model))
    return path


def _broken(model, table, key, value):
    bad = json.loads(json.dumps(model))
    if value is _DROP:
        bad[table].pop(key) if key else bad.pop(table)
    else:
        bad[table][key] = value
    return bad


_DROP = object()


@pytest.mark.parametrize("table, key, value, names", [
    ("hybrid_model_params", "gamma_kg_j", 1e-7, "gamma_kg_j"),             # fuel coefficient in a fuel-less model
    ("load_model_params", None, _DROP, "load_model_params"),              # partial: the load model missing
    ("load_model_params", "figure_of_merit", 1.4, "figure_of_merit"),     # above the ideal rotor
    ("load_model_params", "eta_motor_esc", None, "eta_motor_esc"),        # partial: a field null
    ("hybrid_model_params", "b_y_n_s_m", -0.1, "b_y_n_s_m"),
])
def test_inconsistent_or_partial_fuelless_model_is_exit_2_naming_the_field(identified, tmp_path, table, key, value,
                                                                           names):
    _, model = identified
    bad = _write(tmp_path, _broken(model, table, key, value))
    out = tmp_path / "r.csv"
    r = run("companion", "evaluate", "--missions", "M1", "--model", bad, "-o", out, timeout=120)
    assert r.returncode == 2 and names in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and not out.exists()
    r = run("companion", "run", "--connect", f"udpin:127.0.0.1:{free_port()}", "--policy", "ecms", "--params", bad,
            "--duration", "1", "--connect-timeout", "1", timeout=120)
    assert r.returncode == 2 and names in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_companion_run_accepts_the_fuelless_model(identified):
    """``companion run --params params.json`` takes it (the lateral laws design on its drag): the run goes on to
    wait for a vehicle, which never comes (exit 3, the documented no-vehicle code), and names the model as its
    lateral design source; no parameter error."""
    path, _ = identified
    r = run("companion", "run", "--connect", f"udpin:127.0.0.1:{free_port()}", "--policy", "ecms", "--lateral",
            "lqr-blind", "--params", path, "--duration", "1", "--connect-timeout", "1", timeout=120)
    assert r.returncode == 3, (r.returncode, r.stderr)
    assert json.loads(r.stdout)["lateral_design_source"] == str(path)


def test_companion_evaluate_cli_flies_on_the_fuelless_model(identified, tmp_path):
    """``companion evaluate --model params.json`` as a whole process: exit 0, and its mpc row is the flight planned
    on the identified load model (the same fuel as evaluate_group(plan_load="identified"), to the CSV's 6 digits)."""
    import csv

    path, model = identified
    out = tmp_path / "r.csv"
    r = run("companion", "evaluate", "--missions", "M1", "--policies", "mpc", "--seeds", "1", "--model", path,
            "--no-plots", "--no-cache", "--workers", "1", "-q", "-o", out)
    assert r.returncode == 0, r.stderr
    row = next(csv.DictReader(out.open()))
    p = P.default()
    d = ev.design_params_from_identified(model, p)
    want = ev.evaluate_group("M1", 0, ("mpc",), p, 0.8, design_params=d, plan_load="identified")[0]
    assert float(row["fuel_used_l"]) == pytest.approx(want["fuel_used_l"], rel=1e-5)


def test_fuelless_model_without_a_load_model_designs_the_lateral_law_only(identified):
    """A log without a power channel gives ``"load_model_params": null``: accepted, the drag is set and the
    airframe's rotor-power fields stay the plant's (nothing to plan the dispatch on but the plant's forecast)."""
    _, model = identified
    lateral_only = dict(model, load_model_params=None)
    p = P.default()
    d = ev.design_params_from_identified(lateral_only, p)
    assert not ev.has_load_model(lateral_only)
    assert d.airframe.drag_b_x_n_s_m == model["hybrid_model_params"]["b_x_n_s_m"]
    assert d.airframe.figure_of_merit == p.airframe.figure_of_merit


def test_companion_run_plans_its_dispatch_on_the_identified_load(identified, tmp_path):
    """``companion run --params params.json`` (with a load model) against a lockstep vehicle: the flight's dispatch
    is planned on the identified load (``dispatch_plan_load``), which moves the plan's energy price against the same
    flight planned on the plant's forecast; both fly their 5 s to exit 0."""
    path, _ = identified
    got = {}
    for label, extra in (("identified", ["--params", str(path)]), ("plant", [])):
        port = free_port()
        v = subprocess.Popen([sys.executable, "-m", "sitl.cli", "run", "--mission", "M1", "--lockstep", "--armed-guided",
                              "--out", f"udp:127.0.0.1:{port}", "--duration", "30", "--wall-timeout", "60"],
                             cwd=REPO, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            summary = tmp_path / f"{label}.json"
            r = run("companion", "run", "--connect", f"udpin:127.0.0.1:{port}", "--policy", "ecms", "--mission", "M1",
                    "--lockstep", "--duration", "5", "--connect-timeout", "20", "--summary", summary, *extra,
                    timeout=120)
            assert r.returncode == 0, r.stderr
            got[label] = json.loads(summary.read_text())
        finally:
            v.terminate()
            v.wait(20)
    assert got["identified"]["dispatch_plan_load"] == "identified" and got["plant"]["dispatch_plan_load"] == "plant"
    assert got["identified"]["lateral_design_source"] == str(path)
    # the identified load forecast differs from the plant's by about 1 % on M1 (test above), so the plan's price
    # of battery energy moves; equal prices would mean the forecast never reached the policy
    assert got["identified"]["lambda"] != pytest.approx(got["plant"]["lambda"], rel=1e-6)
