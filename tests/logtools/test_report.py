"""``logtools.report.render_report``: PNG figures and an HTML page from a real ingested log and from a
thesis-simulated dataset with identified parameters; skipped channels, atomic output, clean errors."""

from __future__ import annotations

import html
import io
import json
import os
import re
import struct

import numpy as np
import pytest

from logtools.dataset import write_parquet
from infra.errors import LogError
from logtools.report import Progress, render_report
from logtools.report.figures import envelope, simulate_open_loop
from sitl.model.thesis import THESIS_TABLE_6_1 as P
from tests.logpaths import small_log
from tests.logtools.simdata import thesis_dataset

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def png_size(path):
    """(width, height) in pixels from the IHDR chunk, after checking the signature and that the image decodes."""
    import matplotlib.image

    with open(path, "rb") as f:
        head = f.read(24)
    assert head[:8] == PNG_SIGNATURE, f"{path} is not a PNG"
    assert head[12:16] == b"IHDR"
    w, h = struct.unpack(">II", head[16:24])
    img = matplotlib.image.imread(path)  # the whole file decodes, not just the header
    assert img.shape[:2] == (h, w)
    # Not a blank canvas: a figure with axes and lines has many distinct pixel values.
    assert np.unique(img.reshape(-1, img.shape[-1]), axis=0).shape[0] > 20
    return w, h


def assert_sensible_png(path):
    w, h = png_size(path)
    assert 600 <= w <= 3000 and 250 <= h <= 3000, (path, w, h)
    assert os.path.getsize(path) > 5_000


def referenced_images(html_text):
    return set(re.findall(r'<img src="([^"]+)"', html_text))


@pytest.fixture(scope="module")
def real_dataset(tmp_path_factory):
    from logtools.pipeline import ingest_with_metadata

    d = tmp_path_factory.mktemp("real")
    frame, meta = ingest_with_metadata(str(small_log("spark404_log.bin")), 10.0, None)
    path = d / "spark404.parquet"
    write_parquet(frame, meta, str(path))
    return path


@pytest.fixture(scope="module")
def sim_dataset(tmp_path_factory):
    from logtools.identify import identify

    d = tmp_path_factory.mktemp("sim")
    df = thesis_dataset(P, seed=1, duration_s=300.0)
    path = d / "sim.parquet"
    write_parquet(df, {"sources": {}}, str(path))
    res = identify(df, model="thesis")
    params = d / "params.json"
    params.write_text(json.dumps(res, default=float))
    return path, params, df, res


def test_real_log_report_has_its_figures_and_lists_missing_channels(real_dataset, tmp_path):
    # Also checks that logtools.ingest's frame is what the report reads (same columns as the written dataset).
    import logtools

    assert list(logtools.ingest(small_log("spark404_log.bin")).columns)[:3] == ["time_s", "x_m", "y_m"]
    out = tmp_path / "rep"
    r = render_report(str(real_dataset), out_dir=str(out), progress=False)
    assert r["out_dir"] == str(out) and os.path.isfile(r["html"])
    expected = {"trajectory", "velocity", "attitude", "power", "current", "voltage", "soc", "volatility"}
    assert set(r["figures"]) == expected
    for stem in expected:
        assert_sensible_png(out / f"{stem}.png")
    # No fuel, no generator, no force inputs in this log: no empty plots of them.
    assert not (out / "fuel.png").exists() and not (out / "forces.png").exists()
    page = (out / "report.html").read_text()
    pngs = {p for p in os.listdir(out) if p.endswith(".png")}
    assert referenced_images(page) == pngs == {f"{s}.png" for s in expected}
    skipped = {c for c, _ in r["skipped_channels"]}
    assert {"fuel_l", "gen_power_w", "fx_n", "fy_n"} <= skipped and "x_m" not in skipped
    section = page.split("<h2>Channels without data</h2>")[1].split("<h2>")[0]
    for c in skipped:
        assert f"<code>{c}</code>" in section
    assert "spark404_log.bin" in page  # the source log from the dataset's metadata
    assert "Identification" not in page  # no params given


def test_simulated_dataset_with_params_shows_identification_and_time_scales(sim_dataset, tmp_path):
    path, params, df, res = sim_dataset
    out = tmp_path / "rep"
    r = render_report(str(path), str(params), out_dir=str(out), progress=False)
    for stem in ("trajectory", "velocity", "forces", "power", "fuel", "volatility", "params", "fit", "timescales"):
        assert stem in r["figures"], stem
        assert_sensible_png(out / f"{stem}.png")
    page = (out / "report.html").read_text()
    assert referenced_images(page) == {p for p in os.listdir(out) if p.endswith(".png")}
    ts = r["timescale"]
    assert ts["verdict"] == "justified"
    assert ts["epsilon"]["x"] == pytest.approx(0.023, rel=0.05)
    assert ts["summary"] in html.unescape(page)
    # Parameter table: every parameter with its value, and the disagreement list as identify reported it.
    for k, v in res["params"].items():
        assert f"<td>{k}</td><td class=num>{v['value']:.4g}</td>" in page
    dis = res["filter_vs_output_error_disagree"]
    if dis:
        assert "disagree (by more than 3 combined σ) on:" in page
        for k in dis:
            assert f"<b>{k}</b>" in page
    else:
        assert "agree on every parameter" in page
    skipped = {c for c, _ in r["skipped_channels"]}
    assert {"roll_rad", "batt_soc", "gen_rpm"} <= skipped and "fuel_l" not in skipped


def test_open_loop_fit_of_the_identified_model_tracks_the_measurement(sim_dataset):
    _, _, df, res = sim_dataset
    t, meas, sim = simulate_open_loop(df, res)
    assert t.size == len(df)
    rms = np.sqrt(np.mean((sim - meas) ** 2, axis=0))
    # Velocity and fuel are stable states: open loop they stay within a few sensor-noise sigmas (0.02) of the data.
    assert rms[2] < 0.1 and rms[3] < 0.1, rms
    assert rms[4] < 0.5, rms
    # With wrong damping the same simulation is visibly off: the comparison can fail.
    bad = json.loads(json.dumps(res, default=float))
    bad["params"]["b_x"]["value"] *= 1.5
    _, _, sim_bad = simulate_open_loop(df, bad)
    assert np.sqrt(np.mean((sim_bad[:, 2] - meas[:, 2]) ** 2)) > 5 * rms[2]


def test_bad_params_fail_cleanly_and_write_nothing(sim_dataset, tmp_path):
    path, _, _, res = sim_dataset
    cases = {"not_json.json": "{ nope", "foreign.json": json.dumps({"weights": [1, 2, 3]}),
             "other_model.json": json.dumps(dict(json.loads(json.dumps(res, default=float)), model="hybrid"))}
    for name, text in cases.items():
        bad = tmp_path / name
        bad.write_text(text)
        out = tmp_path / f"rep_{name}"
        with pytest.raises(LogError) as e:
            render_report(str(path), str(bad), out_dir=str(out), progress=False)
        line = e.value.line()
        assert str(bad) in line and "\n" not in line
        assert not out.exists()
    with pytest.raises(LogError, match="no such file"):
        render_report(str(path), str(tmp_path / "absent.json"), out_dir=str(tmp_path / "r"), progress=False)
    assert not [p for p in os.listdir(tmp_path) if p.startswith(".tmp-report-")]


def test_bad_dataset_fails_cleanly(tmp_path):
    import pandas as pd

    junk = tmp_path / "junk.parquet"
    junk.write_bytes(b"PAR1 definitely not parquet")
    with pytest.raises(LogError, match="not a Parquet dataset"):
        render_report(str(junk), out_dir=str(tmp_path / "r1"), progress=False)
    foreign = tmp_path / "foreign.parquet"
    pd.DataFrame({"a": [1.0, 2.0]}).to_parquet(foreign)
    with pytest.raises(LogError, match="not a hybrid-uav dataset") as e:
        render_report(str(foreign), out_dir=str(tmp_path / "r2"), progress=False)
    assert str(foreign) in e.value.line()
    assert not (tmp_path / "r1").exists() and not (tmp_path / "r2").exists()


def test_output_is_replaced_whole_and_foreign_folders_are_refused(real_dataset, tmp_path):
    out = tmp_path / "rep"
    render_report(str(real_dataset), out_dir=str(out), progress=False)
    (out / "stale.png").write_bytes(b"old")
    render_report(str(real_dataset), out_dir=str(out), progress=False)
    assert not (out / "stale.png").exists() and (out / "report.html").exists()
    precious = tmp_path / "home"
    precious.mkdir()
    (precious / "thesis.tex").write_text("keep me")
    with pytest.raises(LogError, match="not a report folder"):
        render_report(str(real_dataset), out_dir=str(precious), progress=False)
    assert (precious / "thesis.tex").read_text() == "keep me" and len(os.listdir(precious)) == 1
    assert not [p for p in os.listdir(tmp_path) if p.startswith((".tmp-report-", ".old-report-"))]


def test_default_output_folder_sits_beside_the_dataset(real_dataset):
    r = render_report(str(real_dataset), progress=False)
    assert r["out_dir"] == os.path.splitext(str(real_dataset))[0] + "_report"
    assert os.path.isfile(r["html"])


def test_progress_is_a_bar_on_a_terminal_and_lines_otherwise():
    class Tty(io.StringIO):
        def isatty(self):
            return True

    plain, tty = io.StringIO(), Tty()
    for stream in (plain, tty):
        p = Progress(3, stream=stream)
        for what in ("a", "b", "c"):
            p.step(what)
        p.close()
    assert "\r" not in plain.getvalue() and plain.getvalue().splitlines()[:3] == [
        "report: 1/3 a", "report: 2/3 b", "report: 3/3 c"]
    assert tty.getvalue().count("\r") == 4 and tty.getvalue().endswith("\n") and "[" in tty.getvalue()
    quiet = io.StringIO()
    p = Progress(2, stream=quiet, enabled=False)
    p.step("x")
    p.close()
    assert quiet.getvalue() == ""


def test_envelope_keeps_spikes_and_gaps():
    t = np.arange(200_000) * 0.1
    y = np.sin(t / 50.0)
    y[123_457] = 40.0
    y[50_000:60_000] = np.nan
    tt, yy = envelope(t, y)
    assert tt.size <= 4000 and np.nanmax(yy) == 40.0
    assert np.all(np.diff(tt) > 0)
    assert np.isnan(yy[(tt > 5_100) & (tt < 5_900)]).all()


def test_yaw_through_south_is_unwrapped_for_plotting():
    from logtools.report.figures import unwrap_measured

    yaw = np.array([3.0, 3.1, -3.1, -3.0, np.nan, -2.9])
    u = unwrap_measured(yaw)
    assert np.all(np.abs(np.diff(u[:4])) < 0.3) and np.isnan(u[4]) and u[5] == pytest.approx(-2.9 + 2 * np.pi)
