"""Ingest of the real fixture logs: schema, grid, metadata, and values checked against pymavlink / pyulog."""

from __future__ import annotations

import hashlib
import os

import numpy as np
import pandas as pd
import pytest

import logtools
from logtools.dataset import COLUMNS, read_parquet
from logtools.pipeline import ingest_to_file
from tests.logpaths import LARGE_BIN, SMALL_BIN, SMALL_ULOG, LARGE_ULOG, any_log

ALL = SMALL_BIN + LARGE_BIN + SMALL_ULOG + LARGE_ULOG


@pytest.mark.parametrize("name", ALL)
def test_schema_grid_and_metadata(name, tmp_path):
    path = any_log(name)
    out = tmp_path / "d.parquet"
    ingest_to_file(path, out)
    df, meta = read_parquet(str(out))
    assert list(df.columns) == list(COLUMNS), "every canonical column, in order, even when empty"
    assert all(df[c].dtype == np.float64 for c in df.columns)
    dt = np.diff(df["time_s"].to_numpy())
    # Uniform 10 Hz grid, to 1 µs (the logs' resolution; one SITL ULog counts from the UNIX epoch, where float64
    # steps are 0.2 µs).
    np.testing.assert_allclose(dt, 0.1, atol=1e-6)
    assert meta["source_sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
    assert meta["source_file"] == os.path.basename(path)
    assert set(meta["sources"]) <= set(COLUMNS)
    for col in ("x_m", "vx_m_s", "roll_rad"):
        assert col in meta["sources"], f"{name}: {col} should be filled"
        assert np.isfinite(df[col]).any()
    for col in meta["missing_columns"]:
        assert df[col].isna().all()
    assert sum(meta["message_counts"].values()) > 0
    assert np.all(np.abs(df["yaw_rad"].dropna()) <= np.pi + 1e-12)


def _pymavlink_series(path, msg, field, cond=None):
    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil

    m = mavutil.mavlink_connection(str(path), zero_time_base=True)
    t, v = [], []
    while True:
        r = m.recv_match(type=msg)
        if r is None:
            break
        if cond and not cond(r):
            continue
        t.append((getattr(r, "TimeUS", None) or r.TimeMS * 1000) * 1e-6)
        v.append(getattr(r, field))
    return np.array(t), np.array(v, float)


@pytest.mark.parametrize("name,ekf,core", [("amc_backend_log_80k.bin", "XKF1", 0), ("spark404_log.bin", "NKF1", None),
                                           ("dronekit_log171.bin", "EKF1", None)])
def test_position_and_attitude_match_pymavlink(name, ekf, core):
    path = any_log(name)
    df = logtools.ingest(path)
    g = df["time_s"].to_numpy()
    cond = (lambda r: r.C == core) if core is not None else None
    t, pn = _pymavlink_series(path, ekf, "PN", cond)
    ok = np.isfinite(df["x_m"].to_numpy())
    # The grid values are linear interpolation of the logged samples (no gaps in these spans).
    np.testing.assert_allclose(df["x_m"].to_numpy()[ok], np.interp(g[ok], t, pn), atol=1e-9)
    t, roll = _pymavlink_series(path, "ATT", "Roll")
    ok = np.isfinite(df["roll_rad"].to_numpy())
    want = np.interp(g[ok], t, np.unwrap(np.deg2rad(roll)))  # angles interpolate the short way round
    err = np.angle(np.exp(1j * (df["roll_rad"].to_numpy()[ok] - want)))
    assert np.max(np.abs(err)) < 1e-9


def test_old_curr_centivolts_are_scaled():
    # ArduCopter 3.3 logs CURR.Volt as int16 centivolts (no FMTU): a 4S pack must read 14-17 V, not 1500.
    df = logtools.ingest(any_log("dronekit_log171.bin"))
    v = df["batt_voltage_v"].dropna()
    assert 13.0 < v.min() and v.max() < 17.0


def test_wrong_longitude_label_is_overridden():
    # The 3.6.4 log labels POS.Lng with 'us'; the override table knows it is longitude.
    from logtools.readers.dataflash import DataFlashLog

    with DataFlashLog(any_log("beast_sample.bin")) as log:
        assert log.units()["POS"]["Lng"][0] == "us"


def test_ulog_attitude_matches_pyulog_quaternions():
    from pyulog import ULog

    path = any_log("pyulog_sample_px4_events.ulg")
    df = logtools.ingest(path)
    u = ULog(str(path), ["vehicle_attitude"])
    d = u.data_list[0].data
    t = d["timestamp"] * 1e-6
    w, x, y, z = (d[f"q[{i}]"] for i in range(4))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    g = df["time_s"].to_numpy()
    ok = np.isfinite(df["yaw_rad"].to_numpy())
    np.testing.assert_allclose(df["yaw_rad"].to_numpy()[ok], np.interp(g[ok], t, np.unwrap(yaw)), atol=1e-6)


def test_rate_option_changes_the_grid():
    df = logtools.ingest(any_log("spark404_log.bin"), rate_hz=2.0)
    np.testing.assert_allclose(np.diff(df["time_s"]), 0.5, atol=1e-9)


def test_force_reconstruction_needs_a_mass():
    path = any_log("spark404_log.bin")
    assert logtools.ingest(path)["fx_n"].isna().all()
    df = logtools.ingest(path, mass_kg=1.5)
    ok = df[["fx_n", "fy_n"]].notna().all(axis=1)
    assert ok.mean() > 0.9
    # A small tilt gives a small horizontal force: |F| ~ m g tan(tilt).
    tilt = np.arccos(np.cos(df["roll_rad"]) * np.cos(df["pitch_rad"]))
    f = np.hypot(df["fx_n"], df["fy_n"])
    assert np.nanmax(np.abs(f - 1.5 * 9.80665 * np.tan(tilt))[ok & (tilt < 0.3)]) < 1.5 * 9.80665 * 0.05
