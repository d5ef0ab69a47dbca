"""infra.dashboard and logtools view: what lands in the .rrd (read back with rerun.chunk.RrdReader)."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from infra.dashboard import CHANNELS, SAMPLE_KEYS, Dashboard, DashboardError, build_blueprint, entity_path
from logtools import dataset as ds
from tests.logpaths import REPO

N_STEPS = 600
DT = 0.1


def synthetic_flight(seed: int = 42, n: int = N_STEPS, dt: float = DT, gain: float = 1.0):
    """A seeded hybrid hexacopter flight: a 40 m x 20 m racetrack at 20 m, power split, SOC, fuel, rpm, latency.

    Returns (t, samples, reference): samples is one dict per step with every key of SAMPLE_KEYS.
    """
    rng = np.random.default_rng(seed)
    t = np.arange(n) * dt
    w = 2 * np.pi / (n * dt)
    ref = np.column_stack([40 * np.sin(w * t), 20 * np.sin(2 * w * t), -20 + 0 * t])
    err = np.cumsum(rng.normal(0, 0.05, (n, 3)), axis=0) * 0.2
    pos = ref + err
    vel = np.gradient(pos, dt, axis=0)
    load = 2600 + 25 * np.sum(vel[:, :2] ** 2, axis=1) + rng.normal(0, 40, n)
    gen = np.convolve(np.pad(load, 10, mode="edge"), np.ones(21) / 21, mode="valid") * gain  # the engine lags
    batt = load - gen
    setpoint = batt + rng.normal(0, 15, n)
    soc = 0.8 - np.cumsum(batt) * dt / (3600 * 500)
    fuel = 2.0 - np.cumsum(gen) * dt / (3600 * 4000)
    samples = []
    for i in range(n):
        samples.append({
            "pos_n_m": pos[i, 0], "pos_e_m": pos[i, 1], "pos_d_m": pos[i, 2],
            "ref_n_m": ref[i, 0], "ref_e_m": ref[i, 1], "ref_d_m": ref[i, 2],
            "vn_m_s": vel[i, 0], "ve_m_s": vel[i, 1], "vd_m_s": vel[i, 2],
            "gen_power_w": gen[i], "batt_power_w": batt[i], "load_power_w": load[i],
            "bus_voltage_v": 50.0 - 0.002 * batt[i], "soc": soc[i], "fuel_l": fuel[i],
            "engine_rpm": 6000 + 0.5 * gen[i], "batt_setpoint_w": setpoint[i],
            "loop_latency_ms": 2.0 + rng.exponential(0.5),
        })
    return t, samples, ref


def write_flight_rrd(path, compare: bool = False) -> dict:
    """The synthetic flight through Dashboard('save'); with compare, a baseline run through log_columns."""
    t, samples, ref = synthetic_flight()
    d = Dashboard("save", str(path), compare=compare, recording_id="test-flight")
    d.log_reference(ref)
    for ti, s in zip(t, samples):
        d.log_step(ti, s, run="policy")
    base = None
    if compare:
        tb, sb, _ = synthetic_flight(seed=7, gain=0.9)
        base = {k: np.array([s[k] for s in sb]) for k in SAMPLE_KEYS}
        d.log_columns(tb, base, run="baseline")
    d.close()
    return {"t": t, "samples": samples, "ref": ref, "baseline": base}


def read_rrd(path):
    """(recordings, blueprints, {entity: [record batches]}, {view name: (class, origin)}) of an .rrd."""
    from rerun.chunk import RrdReader

    r = RrdReader(str(path))
    recs, bps = r.recordings(), r.blueprints()
    chunks: dict[str, list] = {}
    for ch in r.stream():
        chunks.setdefault(ch.entity_path, []).append((ch.is_static, ch.to_record_batch()))
    views = {}
    for bp in bps:
        for ch in r.stream(store=bp):
            rb = ch.to_record_batch()
            if "ViewBlueprint:display_name" in rb.schema.names:
                name = rb.column("ViewBlueprint:display_name").to_pylist()[-1][0]
                views[name] = (rb.column("ViewBlueprint:class_identifier").to_pylist()[-1][0],
                               rb.column("ViewBlueprint:space_origin").to_pylist()[-1][0])
    return recs, bps, chunks, views


def scalars(chunks, path) -> tuple[np.ndarray, np.ndarray]:
    """(flight_time s, value) of a scalar entity, sorted by time."""
    ts, vs = [], []
    for static, rb in chunks[path]:
        if static or "Scalars:scalars" not in rb.schema.names:
            continue
        tcol = rb.column("flight_time").cast("int64").to_numpy(zero_copy_only=False)
        ts.append(tcol / 1e9)
        vs.append(np.array([v[0] for v in rb.column("Scalars:scalars").to_pylist()]))
    t, v = np.concatenate(ts), np.concatenate(vs)
    order = np.argsort(t, kind="stable")
    return t[order], v[order]


@pytest.fixture(scope="module")
def flight_rrd(tmp_path_factory):
    p = tmp_path_factory.mktemp("dash") / "flight.rrd"
    info = write_flight_rrd(p)
    return p, info, read_rrd(p)


@pytest.fixture(scope="module")
def compare_rrd(tmp_path_factory):
    p = tmp_path_factory.mktemp("dash_cmp") / "compare.rrd"
    info = write_flight_rrd(p, compare=True)
    return p, info, read_rrd(p)


EXPECTED_POLICY_PATHS = {
    "/position/pn_m/policy", "/position/pe_m/policy", "/position/pd_m/policy",
    "/position/ref_n_m/policy", "/position/ref_e_m/policy", "/position/ref_d_m/policy",
    "/tracking/track_error_m/policy",
    "/velocity/vn_m_s/policy", "/velocity/ve_m_s/policy", "/velocity/vd_m_s/policy",
    "/power/gen_power_w/policy", "/power/batt_power_w/policy", "/power/load_power_w/policy",
    "/dispatch/batt_setpoint_w/policy", "/voltage/bus_voltage_v/policy", "/battery/soc/policy",
    "/fuel/fuel_l/policy", "/engine/engine_rpm/policy", "/timing/loop_latency_ms/policy",
    "/world/trajectory/policy", "/world/track/policy",
}


def test_entity_paths_come_from_the_state_labels():
    from sitl.model.state import PLANT

    assert entity_path("pos_n_m") == f"/position/{PLANT.LABELS[PLANT.pos][0]}/policy"
    assert entity_path("vd_m_s", "baseline") == f"/velocity/{PLANT.LABELS[PLANT.vel][2]}/baseline"
    assert entity_path("soc") == f"/battery/{PLANT.LABELS[PLANT.soc]}/policy"
    assert entity_path("something_new") == "/other/something_new/policy"
    assert set(SAMPLE_KEYS) <= set(CHANNELS)


def test_saved_recording_has_blueprint_and_paths(flight_rrd):
    path, _, (recs, bps, chunks, views) = flight_rrd
    assert len(recs) == 1 and recs[0].application_id == "hybrid-uav" and recs[0].recording_id == "test-flight"
    assert len(bps) == 1
    by_origin = {origin: cls for cls, origin in views.values()}
    assert by_origin["/world"] == "3D"
    for origin in ("/velocity", "/power", "/dispatch", "/voltage", "/battery", "/fuel", "/engine", "/timing",
                   "/position", "/tracking"):
        assert by_origin[origin] == "TimeSeries", origin
    assert any("ENU" in name and "z up" in name for name in views)
    data_paths = {p for p in chunks if not p.startswith("/__")}
    assert data_paths == EXPECTED_POLICY_PATHS | {"/world", "/world/reference"}
    # no temporary file left beside it
    assert sorted(os.listdir(path.parent)) == ["flight.rrd"]


def test_logged_values_round_trip_exactly(flight_rrd):
    _, info, (_, _, chunks, _) = flight_rrd
    t_soc, soc = scalars(chunks, "/battery/soc/policy")
    assert soc.size == N_STEPS
    assert soc[-1] == info["samples"][-1]["soc"]  # float64 exactly
    np.testing.assert_array_equal(soc, [s["soc"] for s in info["samples"]])
    np.testing.assert_allclose(t_soc, info["t"], atol=1e-9)
    _, rpm = scalars(chunks, "/engine/engine_rpm/policy")
    assert rpm[-1] == info["samples"][-1]["engine_rpm"]


def test_trajectory_is_enu(flight_rrd):
    _, info, (_, _, chunks, _) = flight_rrd
    (static, rb), = [c for c in chunks["/world/reference"]]
    assert static
    strip = np.array(rb.column("LineStrips3D:strips").to_pylist()[0][0])
    ref = info["ref"]
    np.testing.assert_allclose(strip, np.column_stack([ref[:, 1], ref[:, 0], -ref[:, 2]]), rtol=1e-6)
    rows = sum(rb.num_rows for s, rb in chunks["/world/trajectory/policy"] if not s)
    assert rows == N_STEPS


def test_compare_mode_overlays_both_runs(compare_rrd):
    _, info, (recs, bps, chunks, views) = compare_rrd
    assert len(bps) == 1
    assert all("policy vs baseline" in name for name in views)
    for key in SAMPLE_KEYS:
        for run in ("policy", "baseline"):
            assert entity_path(key, run) in chunks, (key, run)
    assert "/world/trajectory/baseline" in chunks and "/world/track/baseline" in chunks
    _, soc_b = scalars(chunks, "/battery/soc/baseline")
    assert soc_b.size == N_STEPS and soc_b[-1] == info["baseline"]["soc"][-1]
    _, soc_p = scalars(chunks, "/battery/soc/policy")
    assert soc_p[-1] == info["samples"][-1]["soc"]
    assert soc_b[-1] != soc_p[-1]


def test_none_mode_is_a_no_op(tmp_path):
    d = Dashboard(None)
    d.log_reference(np.zeros((3, 3)))
    d.log_step(0.0, {"soc": 0.5})
    d.log_columns(np.arange(3.0), {"soc": np.ones(3)})
    d.close()
    assert d.rec is None and os.listdir(tmp_path) == []


def test_bad_arguments(tmp_path):
    with pytest.raises(DashboardError):
        Dashboard("print")
    with pytest.raises(DashboardError, match="output folder does not exist"):
        Dashboard("save", str(tmp_path / "missing" / "x.rrd"))
    with pytest.raises(DashboardError):
        Dashboard("connect", "http://127.0.0.1:1/")
    d = Dashboard("save", str(tmp_path / "x.rrd"))
    with pytest.raises(DashboardError):
        d.log_step(0.0, {"soc": 0.5}, run="a/b")
    with pytest.raises(DashboardError):
        d.log_columns(np.arange(3.0), {"soc": np.ones(2)})
    d.close()
    d.close()  # idempotent
    assert os.listdir(tmp_path) == ["x.rrd"]


def test_spawn_without_display_saves(tmp_path, monkeypatch, capsys):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    out = tmp_path / "fallback.rrd"
    d = Dashboard("spawn", str(out))
    assert d.mode == "save" and d.viewer_pid is None
    d.log_step(0.0, {"soc": 0.5})
    d.close()
    assert out.exists() and "no display" in capsys.readouterr().err


def test_missing_keys_and_nan_are_skipped(tmp_path):
    p = tmp_path / "sparse.rrd"
    d = Dashboard("save", str(p))
    d.log_step(0.0, {"soc": 0.5, "gen_power_w": float("nan")})
    d.log_step(0.1, {"soc": 0.49, "fuel_l": None})
    d.close()
    _, _, chunks, _ = read_rrd(p)
    assert "/power/gen_power_w/policy" not in chunks and "/fuel/fuel_l/policy" not in chunks
    np.testing.assert_array_equal(scalars(chunks, "/battery/soc/policy")[1], [0.5, 0.49])


def test_blueprint_builds_for_both_modes():
    assert build_blueprint(False) is not None and build_blueprint(True) is not None


# -- logtools view ---------------------------------------------------------------------------------------------------

def small_dataset(path, n: int = 300):
    """A canonical dataset (every column of logtools.dataset.COLUMNS) written with write_parquet; gen_rpm all NaN
    except the first half, fx_n/fy_n all NaN (no mass given), as ingest writes them."""
    rng = np.random.default_rng(3)
    t = 100.0 + np.arange(n) * 0.1
    cols = {c: rng.normal(size=n).cumsum() for c in ds.COLUMNS}
    cols["time_s"] = t
    cols["batt_soc"] = np.linspace(0.9, 0.7, n)
    cols["gen_rpm"][n // 2:] = np.nan
    cols["fx_n"][:] = np.nan
    cols["fy_n"][:] = np.nan
    frame = pd.DataFrame(cols)[list(ds.COLUMNS)]
    ds.write_parquet(frame, {"schema_version": ds.SCHEMA_VERSION, "rate_hz": 10.0, "missing_columns": ["fx_n", "fy_n"]},
                     str(path))
    return frame


def test_view_replays_dataset_columns(tmp_path):
    from logtools.view import DATASET_KEYS, view

    data = tmp_path / "flight.parquet"
    frame = small_dataset(data)
    out = tmp_path / "flight.rrd"
    assert view(str(data), "save", str(out)) == str(out)
    recs, bps, chunks, views = read_rrd(out)
    assert len(bps) == 1 and {o for _, o in views.values()} >= {"/world", "/power", "/battery"}
    for col in ds.DATA_COLUMNS:
        path = entity_path(DATASET_KEYS.get(col, col), "log")
        if col in ("fx_n", "fy_n"):
            assert path not in chunks  # all NaN: nothing to show
            continue
        t, v = scalars(chunks, path)
        ok = np.isfinite(frame[col].to_numpy())
        np.testing.assert_array_equal(v, frame[col].to_numpy()[ok], err_msg=col)
        np.testing.assert_allclose(t, frame["time_s"].to_numpy()[ok], atol=1e-6)
    assert "/battery/soc/log" in chunks and "/position/pn_m/log" in chunks and "/world/trajectory/log" in chunks
    assert sorted(os.listdir(tmp_path)) == ["flight.parquet", "flight.rrd"]


def test_view_of_an_ingested_fixture_log(tmp_path):
    from logtools.pipeline import ingest_with_metadata
    from logtools.view import DATASET_KEYS, view
    from tests.logpaths import small_log

    frame, meta = ingest_with_metadata(str(small_log("spark404_log.bin")), 10.0)
    data = tmp_path / "spark.parquet"
    ds.write_parquet(frame, meta, str(data))
    out = tmp_path / "spark.rrd"
    view(str(data), "save", str(out))
    _, bps, chunks, _ = read_rrd(out)
    assert len(bps) == 1
    shown = 0
    for col in ds.DATA_COLUMNS:
        v = frame[col].to_numpy()
        path = entity_path(DATASET_KEYS.get(col, col), "log")
        if np.isfinite(v).any():
            np.testing.assert_array_equal(scalars(chunks, path)[1], v[np.isfinite(v)], err_msg=col)
            shown += 1
        else:
            assert path not in chunks, col
    assert shown >= 10  # position, velocity, attitude, battery
    assert "/world/trajectory/log" in chunks and "/world/track/log" in chunks


def _run_view(*args, timeout=60):
    return subprocess.run([sys.executable, "-m", "logtools.view", *args], capture_output=True, text=True,
                          cwd=REPO, timeout=timeout)


def test_view_cli_saves(tmp_path):
    data = tmp_path / "d.parquet"
    small_dataset(data, n=50)
    out = tmp_path / "d.rrd"
    r = _run_view(str(data), "--rerun-save", str(out))
    assert r.returncode == 0, r.stderr
    assert out.exists() and str(out) in r.stdout


@pytest.mark.parametrize("kind", ["missing", "not_parquet", "not_a_dataset", "bad_out_dir"])
def test_view_cli_bad_input_exit_2_no_file(tmp_path, kind, capsys):
    from logtools.view import view_cmd, add_view_parser
    import argparse

    data = tmp_path / "in.parquet"
    out = tmp_path / "out.rrd"
    if kind == "not_parquet":
        data.write_text("time_s,soc\n0,1\n")
    elif kind == "not_a_dataset":
        pd.DataFrame({"a": [1.0, 2.0]}).to_parquet(data)
    elif kind == "bad_out_dir":
        small_dataset(data, n=20)
        out = tmp_path / "nowhere" / "out.rrd"
    p = argparse.ArgumentParser()
    add_view_parser(p.add_subparsers(dest="command"))
    args = p.parse_args(["view", str(data), "--rerun-save", str(out)])
    assert view_cmd(args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    named = out if kind == "bad_out_dir" else data
    assert str(named) in err
    assert not out.exists()
    assert not [f for f in os.listdir(tmp_path) if f.endswith(".rrd") or f.startswith(".tmp-")]


def test_view_default_spawn_without_display_saves_beside_the_dataset(tmp_path, monkeypatch, capsys):
    import argparse

    from logtools.view import add_view_parser, view_cmd

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    data = tmp_path / "d.parquet"
    small_dataset(data, n=20)
    p = argparse.ArgumentParser()
    add_view_parser(p.add_subparsers(dest="command"))
    assert view_cmd(p.parse_args(["view", str(data)])) == 0
    assert (tmp_path / "d.rrd").exists()
    assert "no display" in capsys.readouterr().err


def test_view_cli_subprocess_missing_file(tmp_path):
    r = _run_view(str(tmp_path / "nope.parquet"), "--rerun-save", str(tmp_path / "x.rrd"))
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "nope.parquet" in r.stderr
    assert os.listdir(tmp_path) == []
