"""Identification of the thesis model on datasets simulated with it (known truth). Work in progress (issue 4):
this checks what is built so far, the thesis model's EKF + RTS and its output-error cross-check."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from infra.errors import LogError
from logtools.identify import identify
from sitl.model.thesis import THESIS_TABLE_6_1 as P
from tests.logtools.simdata import thesis_dataset

TRUTH = {"m": P.m_kg, "b_x": P.b_x_n_s_m, "b_y": P.b_y_n_s_m, "alpha": P.alpha, "beta": P.beta, "gamma": P.gamma,
         "T_f": P.t_f_s}


SETS = {
    "table_6_1": P,
    "heavier": dataclasses.replace(P, m_kg=22.0, b_x_n_s_m=2.5, b_y_n_s_m=1.1, alpha=1.5e-5, beta=6e-6, gamma=5e-4,
                                   t_f_s=900.0),
    "lighter": dataclasses.replace(P, m_kg=12.0, b_x_n_s_m=1.2, b_y_n_s_m=0.9, alpha=4e-6, beta=4e-6, gamma=9e-4,
                                   t_f_s=250.0),
}
FIELDS = {"m": "m_kg", "b_x": "b_x_n_s_m", "b_y": "b_y_n_s_m", "alpha": "alpha", "beta": "beta", "gamma": "gamma",
          "T_f": "t_f_s"}


def test_recovery_on_three_parameter_sets_with_honest_bands():
    """The issue's goals: m, b_x, b_y, T_f within 3 %, alpha, beta, gamma within 10 %, 2-sigma bands holding the truth
    in at least 90 % of cases. 30-minute flights; sensors: EKF position 2 cm, velocity 2 cm/s, fuel 0.005 (a consumed
    -fuel counter integrated from a flow meter; a coarse level sensor leaves alpha and beta of this model
    undetermined, which the bands then show)."""
    inside = []
    for name, p in SETS.items():
        for seed in (0, 1):
            r = identify(thesis_dataset(p, seed=seed, duration_s=1800.0, noise=(0.02, 0.02, 0.005)), model="thesis")
            for k, v in r["params"].items():
                truth = getattr(p, FIELDS[k])
                tol = 0.03 if k in ("m", "b_x", "b_y", "T_f") else 0.10
                assert abs(v["value"] - truth) / abs(truth) < tol, (name, seed, k, v["value"], truth)
                inside.append(abs(v["value"] - truth) <= 2.0 * v["std"])
    assert np.mean(inside) >= 0.9, np.mean(inside)


def test_bands_are_wide_when_the_fuel_sensor_is_coarse():
    # 15 minutes with a 0.02 fuel noise: beta is not pinned down, and the filter says so (std > 10 % of the value)
    # instead of printing a confident wrong number.
    r = identify(thesis_dataset(P, seed=2), model="thesis")
    beta = r["params"]["beta"]
    assert beta["std"] > 0.1 * P.beta
    assert abs(beta["value"] - P.beta) <= 2.5 * beta["std"]


def test_constant_input_is_refused():
    df = thesis_dataset(P, seed=0)
    df["fx_n"] = 3.0
    with pytest.raises(LogError, match="not persistently exciting"):
        identify(df, model="thesis")


def test_too_short_or_missing_columns():
    df = thesis_dataset(P, seed=0, duration_s=20.0)
    with pytest.raises(LogError, match="too few"):
        identify(df, model="thesis")
    with pytest.raises(LogError, match="lacks the columns"):
        identify(df.drop(columns=["fuel_l"]), model="thesis")


def test_cli_writes_params_json(tmp_path):
    import json

    from logtools.cli import main
    from logtools.dataset import write_parquet

    ds = tmp_path / "d.parquet"
    write_parquet(thesis_dataset(P, seed=0, duration_s=300.0), {"sources": {}}, str(ds))
    out = tmp_path / "params.json"
    assert main(["identify", str(ds), "-o", str(out), "--model", "thesis"]) == 0
    r = json.loads(out.read_text())
    assert set(r["params"]) == set(TRUTH) and r["model"] == "thesis"
    assert abs(r["params"]["b_x"]["value"] - P.b_x_n_s_m) / P.b_x_n_s_m < 0.03
    bad = tmp_path / "bad.parquet"
    bad.write_bytes(b"nope")
    assert main(["identify", str(bad), "-o", str(tmp_path / "x.json")]) == 2
    assert not (tmp_path / "x.json").exists()


def test_held_back_validation_predicts_to_the_noise_level():
    r = identify(thesis_dataset(P, seed=1), model="thesis")
    v = r["validation"]
    assert v["held_back_s"] == pytest.approx(180.0, abs=0.2)  # the last 20 % of a 15-minute log
    # Open-loop over 3 minutes the velocity prediction error is the 2 cm/s sensor noise (+30 % for the
    # estimation error of the model fitted on the first 80 %): the model explains everything but the noise.
    for s in ("vx_m_s", "vy_m_s"):
        assert 0.014 < v["states"][s]["rmse"] < 0.026, (s, v["states"][s])
    assert v["states"]["fuel_l"]["fit_percent"] > 95.0


def test_wrong_model_validates_worse():
    # A log whose drag is doubled half-way cannot be predicted by one constant model: the held-back error grows.
    import dataclasses

    df = thesis_dataset(P, seed=1)
    df2 = thesis_dataset(dataclasses.replace(P, b_x_n_s_m=2 * P.b_x_n_s_m), seed=1)
    k = int(len(df) * 0.8)
    df.iloc[k:, df.columns.get_loc("vx_m_s")] = df2["vx_m_s"].to_numpy()[k:]
    r = identify(df, model="thesis")
    assert r["validation"]["states"]["vx_m_s"]["rmse"] > 0.1


def test_cli_report_after_identify(tmp_path):
    from logtools.cli import main
    from logtools.dataset import write_parquet

    ds = tmp_path / "d.parquet"
    write_parquet(thesis_dataset(P, seed=0, duration_s=300.0), {"sources": {}}, str(ds))
    params = tmp_path / "params.json"
    assert main(["identify", str(ds), "-o", str(params), "--model", "thesis"]) == 0
    out = tmp_path / "rep"
    assert main(["report", str(ds), str(params), "-o", str(out), "-q"]) == 0
    html = (out / "report.html").read_text()
    assert "fit" in html and (out / "report.html").exists()
    import json

    r = json.loads(params.read_text())
    assert r["timescale"]["verdict"] == "justified"
