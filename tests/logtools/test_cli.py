"""``logtools`` on the command line: exit codes, one-line errors, no partial output, summaries."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from logtools.cli import main
from logtools.dataset import read_parquet
from tests.logpaths import REPO, small_log

ENV = dict(os.environ, PYTHONPATH=str(REPO))


def run(*args):
    """The real console entry point in a subprocess (so exit codes and stderr are what a user sees)."""
    return subprocess.run([sys.executable, "-m", "logtools.cli", *map(str, args)], capture_output=True, text=True,
                          env=ENV, timeout=120)


def assert_clean_error(res, path):
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    assert str(path) in lines[0]
    assert "Traceback" not in res.stderr


def test_ingest_writes_parquet_and_prints_a_summary(tmp_path):
    out = tmp_path / "d.parquet"
    res = run("ingest", small_log("spark404_log.bin"), "-o", out)
    assert res.returncode == 0, res.stderr
    assert "x_m" in res.stdout and "NKF1.PN" in res.stdout
    df, meta = read_parquet(str(out))
    assert len(df) > 100 and meta["vendor"] == "ArduPilot"
    # A log without generator data still ingests, with a warning naming what is missing.
    assert "warning" in res.stderr and "gen_power_w" in res.stderr


@pytest.mark.parametrize("kind", ["missing", "empty", "random", "text", "directory", "truncated_head"])
def test_bad_input_exits_2_with_one_line_and_no_output(tmp_path, kind):
    bad = tmp_path / f"bad_{kind}.bin"
    if kind == "empty":
        bad.write_bytes(b"")
    elif kind == "random":
        bad.write_bytes(np.random.default_rng(7).integers(0, 256, 50_000, dtype=np.uint8).tobytes())
    elif kind == "text":
        bad = tmp_path / "notes.txt"
        bad.write_text("a flight log? no.\n" * 100)
    elif kind == "directory":
        bad = tmp_path / "adir"
        bad.mkdir()
    elif kind == "truncated_head":
        bad.write_bytes(small_log("amc_backend_log_80k.bin").read_bytes()[:60])  # cut inside the first FMT
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    out = out_dir / "d.parquet"
    res = run("ingest", bad, "-o", out)
    assert_clean_error(res, bad)
    assert os.listdir(out_dir) == [], "no output and no temporary file left behind"
    res = run("info", bad)
    assert_clean_error(res, bad)


def test_usage_errors_exit_2():
    res = run("ingest")
    assert res.returncode == 2 and "Traceback" not in res.stderr
    res = run("ingest", small_log("spark404_log.bin"), "-o", "/nonexistent-dir/x.parquet")
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1
    res = run("ingest", small_log("spark404_log.bin"), "-o", "x.parquet", "--rate", "-1")
    assert res.returncode == 2 and "--rate" in res.stderr


def test_several_logs_into_a_folder_keep_going_past_a_bad_one(tmp_path, capsys):
    bad = tmp_path / "bad.bin"
    bad.write_bytes(b"\x00" * 100)
    out = tmp_path / "many"
    code = main(["ingest", str(small_log("spark404_log.bin")), str(bad), str(small_log("pyulog_sample_px4_events.ulg")),
                 "-o", str(out), "-q"])
    assert code == 2
    assert sorted(os.listdir(out)) == ["fleet.parquet", "pyulog_sample_px4_events.parquet", "spark404_log.parquet"]
    err = capsys.readouterr().err
    assert f"{bad}:" in err


def test_info_lists_messages_and_channels(capsys):
    assert main(["info", str(small_log("amc_backend_log_80k.bin"))]) == 0
    out = capsys.readouterr().out
    assert "ArduCopter V4.6.2" in out and "XKF1:10" in out and "x_m" in out and "BATT_MONITOR=4" in out


LOGS = {n: small_log(n).read_bytes() for n in ("amc_backend_log_80k.bin", "uavlogviewer_vtol.tlog",
                                                "pyulog_sample_appended_multiple.ulg")}


@settings(max_examples=int(os.environ.get("HYBRID_UAV_EXAMPLES", "25")), deadline=None,
          derandomize="HYBRID_UAV_EXPLORE" not in os.environ,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(name=st.sampled_from(sorted(LOGS)), frac=st.floats(0.0, 1.0), flips=st.lists(st.floats(0, 1), max_size=5))
def test_any_truncation_or_corruption_is_ingested_or_cleanly_refused(name, frac, flips, tmp_path):
    data = bytearray(LOGS[name][: int(frac * len(LOGS[name]))])
    for f in flips:
        if data:
            data[min(int(f * len(data)), len(data) - 1)] ^= 0x5A
    path = tmp_path / ("cut" + os.path.splitext(name)[1])
    path.write_bytes(bytes(data))
    out = tmp_path / "o.parquet"
    if out.exists():
        out.unlink()
    code = main(["ingest", str(path), "-o", str(out), "-q"])
    assert code in (0, 2)
    if code == 2:
        assert not out.exists()
    else:
        df, _ = read_parquet(str(out))
        assert list(df.columns)[0] == "time_s"
    assert [f for f in os.listdir(tmp_path) if f.startswith(".tmp-")] == []


def test_a_folder_stands_for_its_logs(tmp_path):
    import shutil

    src = tmp_path / "logs" / "day1"
    src.mkdir(parents=True)
    shutil.copy(small_log("spark404_log.bin"), src / "a.bin")
    shutil.copy(small_log("uavlogviewer_vtol.tlog"), src / "b.tlog")
    (src / "notes.txt").write_text("not a log")
    out = tmp_path / "out"
    assert main(["ingest", str(tmp_path / "logs"), "-o", str(out), "-q"]) == 0
    # the folder tree is mirrored (two vehicles' 00000001.BIN must not collide), plus the fleet table
    assert sorted(os.listdir(out)) == ["day1", "fleet.parquet"]
    assert sorted(os.listdir(out / "day1")) == ["a.parquet", "b.parquet"]
