"""Time-scale analysis (logtools.timescale) on data simulated with the thesis model: ε, eigenvalues, verdict,
volatility."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pandas as pd
import pytest

from infra.errors import LogError
from logtools.timescale import EPSILON_JUSTIFIED, timescale_analysis, volatility
from sitl.model.thesis import THESIS_TABLE_6_1 as P
from tests.logtools.simdata import thesis_dataset


@pytest.fixture(scope="module")
def sim():
    return thesis_dataset(P, seed=3)


def as_result(p):
    """The parameters in the form logtools.identify returns them."""
    vals = {"m": p.m_kg, "b_x": p.b_x_n_s_m, "b_y": p.b_y_n_s_m, "alpha": p.alpha, "beta": p.beta,
            "gamma": p.gamma, "T_f": p.t_f_s}
    return {"model": "thesis", "params": {k: {"value": v, "std": 0.01 * abs(v), "unit": "?"} for k, v in vals.items()}}


def test_epsilon_eigenvalues_and_verdict_on_table_6_1(sim):
    r = timescale_analysis(sim, as_result(P))
    # CONTROL_AND_MODEL §2.3.1: (17.49/1.907)/398 ≈ 0.023 and (17.49/0.702)/398 ≈ 0.063, printed to two digits:
    # within half a unit of the last one.
    assert r["epsilon"]["x"] == pytest.approx(0.023, abs=5e-4)
    assert r["epsilon"]["y"] == pytest.approx(0.063, abs=5e-4)
    assert r["t_slow_source"] == "T_f" and r["verdict"] == "justified"
    by_mode = {e["mode"]: e for e in r["eigenvalues"]}
    assert by_mode["vx"]["re"] == pytest.approx(-P.b_x_n_s_m / P.m_kg, rel=1e-9)
    assert by_mode["vy"]["re"] == pytest.approx(-P.b_y_n_s_m / P.m_kg, rel=1e-9)
    assert by_mode["fuel"]["re"] == pytest.approx(-1.0 / P.t_f_s, rel=1e-9)
    assert by_mode["fuel"]["time_constant_s"] == pytest.approx(P.t_f_s, rel=1e-9)
    assert sorted(e["mode"] for e in r["eigenvalues"]) == ["fuel", "vx", "vy", "x", "y"]
    assert all(abs(e["im"]) < 1e-12 for e in r["eigenvalues"])
    assert "justified" in r["summary"] and "0.023" in r["summary"]
    json.dumps(r, allow_nan=False)  # strict JSON: it goes into params.json


def test_identified_parameters_give_the_same_epsilon(sim):
    from logtools.identify import identify

    r = timescale_analysis(sim, identify(sim, model="thesis"))
    # Against the true parameters' ε = (m/b)/T_f: its relative error is that of m, b and T_f together, whose own
    # stds on this 15-minute log are 5e-5, 1.4e-4 and 2.6e-4 of their values; 0.2 % is several times their sum.
    assert r["epsilon"]["x"] == pytest.approx(P.m_kg / P.b_x_n_s_m / P.t_f_s, rel=2e-3)
    assert r["epsilon"]["y"] == pytest.approx(P.m_kg / P.b_y_n_s_m / P.t_f_s, rel=2e-3)
    assert r["verdict"] == "justified"


def test_small_t_f_is_not_justified(sim):
    fast = dataclasses.replace(P, t_f_s=60.0)  # ε_y = 24.9/60 ≈ 0.42
    r = timescale_analysis(sim, fast)
    assert r["epsilon"]["y"] == pytest.approx(P.m_kg / P.b_y_n_s_m / 60.0, rel=1e-9)
    assert r["epsilon"]["y"] >= EPSILON_JUSTIFIED
    assert r["verdict"] == "not justified" and "not justified" in r["summary"]


def test_huge_or_absent_t_f_falls_back_to_the_position_time_scale(sim):
    for params in (dataclasses.replace(P, t_f_s=1e6), {"m": P.m_kg, "b_x": P.b_x_n_s_m, "b_y": P.b_y_n_s_m}):
        r = timescale_analysis(sim, params)
        assert r["t_slow_source"] == "position"
        x, vx = sim["x_m"].to_numpy(), sim["vx_m_s"].to_numpy()
        t_pos = np.std(x) / np.sqrt(np.mean(vx ** 2))
        assert r["t_slow_s"]["x"] == pytest.approx(t_pos, rel=1e-9)
        assert r["epsilon"]["x"] == pytest.approx(P.m_kg / P.b_x_n_s_m / t_pos, rel=1e-9)


def test_position_time_scale_of_a_sinusoid_is_one_over_omega():
    w = 2 * np.pi / 200.0  # 200 s period
    t = np.arange(0.0, 2000.0, 0.1)
    df = pd.DataFrame({"time_s": t, "x_m": 50 * np.sin(w * t), "vx_m_s": 50 * w * np.cos(w * t),
                       "y_m": 50 * np.cos(w * t), "vy_m_s": -50 * w * np.sin(w * t)})
    r = timescale_analysis(df, {"m": 10.0, "b_x": 1.0, "b_y": 2.0})
    assert r["t_position_s"]["x"] == pytest.approx(1.0 / w, rel=1e-3)
    assert r["epsilon"]["x"] == pytest.approx(10.0 * w, rel=1e-3)  # (m/b)/T = 10 s · ω


def test_volatility_of_a_ramp_is_slope_times_dt():
    dt, slope = 0.1, -0.25  # e.g. fuel draining at 0.25 units/s
    t = np.arange(0.0, 60.0, dt)
    v = volatility(5.0 + slope * t, dt)
    assert v["per_sample"] == pytest.approx(abs(slope) * dt, rel=1e-9)
    assert v["per_s"] == pytest.approx(abs(slope), rel=1e-9)
    assert v["centred_std_per_sample"] == pytest.approx(0.0, abs=1e-12)
    # NaN samples break pairs, they do not bias the figure.
    w = 5.0 + slope * t
    w[100:110] = np.nan
    assert volatility(w, dt)["per_sample"] == pytest.approx(abs(slope) * dt, rel=1e-9)
    assert volatility(np.full(10, np.nan), dt)["per_sample"] is None


def test_velocities_are_more_volatile_than_fuel_relative_to_their_spread(sim):
    # Thesis fig. 4.2 in unit-free form, on noise-free data (the sensor noise would otherwise set the fuel figure).
    clean = thesis_dataset(P, seed=3, noise=(0.0, 0.0, 0.0))
    r = timescale_analysis(clean, P)
    vol = r["volatility"]
    assert min(vol["vx"]["relative_per_s"], vol["vy"]["relative_per_s"]) > 3 * vol["fuel"]["relative_per_s"]


def test_bad_parameters_and_models_raise_log_error(sim):
    with pytest.raises(LogError, match="lack b_x"):
        timescale_analysis(sim, {"m": 1.0, "b_y": 1.0})
    with pytest.raises(LogError, match="not available"):
        timescale_analysis(sim, P, model="hybrid")
    with pytest.raises(LogError, match="mass must be positive"):
        timescale_analysis(sim, dataclasses.replace(P, m_kg=-1.0))


def test_unstable_velocity_mode_is_not_justified(sim):
    r = timescale_analysis(sim, dataclasses.replace(P, b_x_n_s_m=-0.5))
    assert r["verdict"] == "not justified" and "not stable" in r["summary"]


def test_mass_fixed_by_the_force_reconstruction_is_used(sim):
    # identify's form when m is not identifiable: value None, the assumed mass in fixed_to.
    res = as_result(P)
    res["params"]["m"] = {"value": None, "std": None, "unit": "kg", "identifiable": False, "fixed_to": P.m_kg}
    r = timescale_analysis(sim, res)
    assert r["time_constants_s"]["vx"] == pytest.approx(P.m_kg / P.b_x_n_s_m, rel=1e-12)
