"""Several logs in one file (concatenated downloads, archives): each boot session is found, read on its own with its
own FMT layouts, and equals the same log ingested alone, value for value; the ArduCopter 3.1 FMT of FMT is a record.

The nasty files are written here: a 3.1-style log built byte by byte, and concatenations of the small fixture logs
(two different logs, a log with itself so that the boot times overlap, a 3.1-style log before a 3.6 one, a second
log whose header was lost so that only the boot clock going back tells it apart).
"""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
from collections import Counter

import numpy as np
import pytest

from logtools.dataset import read_parquet
from logtools.pipeline import info, ingest_columns, ingest_sessions
from logtools.readers import dataflash
from logtools.readers.dataflash import DataFlashLog
from logtools.readers.dataflash_walk import walk_sequential, walk_vectorised
from tests.logpaths import REPO, shared_log, small_log
from tests.pymavlink_ref import pymavlink_records

ENV = dict(os.environ, PYTHONPATH=str(REPO), MAVLINK20="1")
SPARK = "spark404_log.bin"    # no MSG/VER, NKF era, 108 s
BEAST = "beast_sample.bin"    # ArduCopter V3.6.4, 700 s


# ------------------------------------------------------------------------------------------ a 3.1-style log, by hand
def _fmt_record(type_id: int, length: int, name: str, fmt: str, cols: str) -> bytes:
    return (bytes([0xA3, 0x95, 128, type_id, length]) + name.encode().ljust(4, b"\0") + fmt.encode().ljust(16, b"\0")
            + cols.encode().ljust(64, b"\0"))


# name: (id, struct layout of the body, DataFlash format, columns). GPS is the layout of the 3.1 era (TimeMS is GPS
# time of week there, T the boot clock); ATT and CURR are 3.1-style layouts of our own with a TimeMS boot clock.
LAYOUTS_31 = {
    "PARM": (129, "<16sf", "Nf", "Name,Value"),
    "MSG": (132, "<64s", "Z", "Message"),
    "GPS": (130, "<BIHBhiiiiIifI", "BIHBcLLeeEefI", "Status,TimeMS,Week,NSats,HDop,Lat,Lng,RelAlt,Alt,Spd,GCrs,VZ,T"),
    "ATT": (135, "<IhhhhHH", "IccccCC", "TimeMS,RollIn,Roll,PitchIn,Pitch,YawIn,Yaw"),
    "CURR": (136, "<IhIhhhf", "IhIhhhf", "TimeMS,Thr,ThrInt,Volt,Curr,Vcc,CurrTot"),
}


def write_31(path, seed: int = 0, duration_s: float = 30.0, t0_ms: int = 5000):
    """A log as ArduCopter 3.1 wrote them: it opens with the FMT of FMT whose Columns field is unnamed (four names
    for five fields), then the FMTs, the firmware MSG, a few PARMs and 10 Hz ATT/CURR, 5 Hz GPS, all timed in ms."""
    rng = np.random.default_rng(seed)
    out = bytearray(_fmt_record(128, 89, "FMT", "BBnNZ", "Type,Length,Name,Format"))
    for name, (tid, st, fmt, cols) in LAYOUTS_31.items():
        out += _fmt_record(tid, 3 + struct.calcsize(st), name, fmt, cols)

    def rec(name, *vals):
        tid, st = LAYOUTS_31[name][:2]
        out.extend(bytes([0xA3, 0x95, tid]) + struct.pack(st, *vals))

    rec("MSG", b"ArduCopter V3.1.3 (7cd3a2ba)")
    for k, v in (("FRAME", 5.0), ("BATT_MONITOR", 4.0), ("BATT_CAPACITY", 5000.0)):
        rec("PARM", k.encode(), v)
    for i in range(int(duration_s * 10)):
        ms = t0_ms + 100 * i
        ang = rng.normal(0, 500, 4).astype(int).tolist()
        rec("ATT", ms, *ang, int(rng.integers(0, 36000)), int(rng.integers(0, 36000)))
        rec("CURR", ms + 3, int(rng.integers(0, 1000)), i * 7, int(1480 + rng.integers(-20, 20)),
            int(1500 + rng.integers(-100, 100)), 5000, float(i * 0.4))
        if i % 2 == 0:
            rec("GPS", 3, 302400000 + 100 * i, 1790, 9, 150, int(-353632620 + rng.integers(-50, 50)),
                int(1491652370 + rng.integers(-50, 50)), int(rng.integers(0, 3000)), int(rng.integers(0, 3000)),
                int(rng.integers(0, 500)), int(rng.integers(0, 36000)), float(rng.normal(0, 1)), ms + 7)
    with open(path, "wb") as f:
        f.write(out)
    return path


def cat(out, *parts, cut_first=0):
    """``cat parts > out``; ``cut_first`` drops that many bytes from the head of every part after the first."""
    data = b"".join(p.read_bytes()[cut_first if i else 0:] for i, p in enumerate(parts))
    out.write_bytes(data)
    return out


def assert_same_dataset(got, want):
    """Two ingests give the same dataset: every column equal value for value (NaN where NaN), same sources."""
    (cols_a, meta_a), (cols_b, meta_b) = got, want
    assert list(cols_a) == list(cols_b)
    for k in cols_a:
        a, b = np.asarray(cols_a[k]), np.asarray(cols_b[k])
        assert a.shape == b.shape, k
        if a.dtype.kind == "f":
            assert np.array_equal(a, b, equal_nan=True), k
        else:
            assert np.array_equal(a, b), k
    assert meta_a["sources"] == meta_b["sources"]
    assert meta_a["firmware"] == meta_b["firmware"]


def run(*args):
    return subprocess.run([sys.executable, "-m", "logtools.cli", *map(str, args)], capture_output=True, text=True,
                          env=ENV, timeout=300)


# ------------------------------------------------------------------------------------------------- the 3.1 FMT of FMT
def test_31_fmt_of_fmt_is_a_record_and_the_log_reads_as_pymavlink_reads_it(tmp_path):
    p = write_31(tmp_path / "copter31.bin")
    ref = pymavlink_records(p)
    with DataFlashLog(p) as log:
        assert log.skipped_bytes == 0 and not log.truncated
        assert log.counts() == dict(sorted(Counter(n for n, _ in ref).items()))
        ours = log.records()
    assert len(ours) == len(ref)
    for (_, name, d), (rname, rd) in zip(ours, ref):
        assert name == rname
        # pymavlink reads the later FMTs with the 3.1 FMT of FMT's four names: the fields both name are compared.
        keys = [k for k in rd if k != "mavpackettype"]
        assert keys and all(k in d for k in keys)
        for k in keys:
            assert d[k] == rd[k], (name, k)
    assert ours[0][1] == "FMT" and ours[0][2]["Type"] == 128
    buf = np.fromfile(p, np.uint8)
    fast, slow = walk_vectorised(buf), walk_sequential(buf)
    assert np.array_equal(fast.offsets, slow.offsets) and np.array_equal(fast.fmt_index, slow.fmt_index)
    assert fast.skipped_bytes == slow.skipped_bytes == 0


def test_a_corrupt_fmt_of_fmt_is_still_refused(tmp_path):
    # Only the FMT of FMT layouts firmware writes are records; another length for FMT is skipped (its 3 header bytes
    # and the 86 after them: 89 bytes) and the log reads on.
    p = write_31(tmp_path / "copter31.bin")
    data = bytearray(p.read_bytes())
    data[4] = 90
    bad = tmp_path / "bad.bin"
    bad.write_bytes(bytes(data))
    with DataFlashLog(bad) as log:
        assert log.skipped_bytes == 89
        assert log.counts()["ATT"] == 300


# --------------------------------------------------------------------------------------------------- the sessions
@pytest.mark.parametrize("name", [SPARK, BEAST, "pymavlink_test.BIN", "amc_backend_log_80k.bin"])
def test_a_plain_log_is_one_session_and_says_so(name):
    p = small_log(name)
    with DataFlashLog(p) as log:
        ss = log.sessions()
        assert len(ss) == 1 and ss[0].records == (0, sum(log.counts().values()))
    cols, meta = ingest_columns(p)
    assert meta["notes"]["session"] == "1" and meta["notes"]["sessions"] == "1"
    assert not any("boot sessions" in w for w in meta["warnings"])


def test_two_different_logs_in_one_file_are_two_sessions_each_equal_to_the_log_alone(tmp_path):
    a, b = small_log(SPARK), small_log(BEAST)
    both = cat(tmp_path / "both.bin", a, b)
    with DataFlashLog(both) as log:
        ss = log.sessions()
        assert [s.cause for s in ss] == ["start of file", "new header"]
        assert (ss[0].start_offset, ss[0].end_offset, ss[1].end_offset) == (0, a.stat().st_size,
                                                                            both.stat().st_size)
        with DataFlashLog(a) as la, DataFlashLog(b) as lb:
            assert [s.records[1] - s.records[0] for s in ss] == [sum(la.counts().values()),
                                                                 sum(lb.counts().values())]
            log.select_session(2)
            assert log.counts() == lb.counts()
            assert log.units() == lb.units()
    for k, alone in ((1, a), (2, b)):
        got = ingest_columns(both, session=k)
        assert_same_dataset(got, ingest_columns(alone))
        assert got[1]["notes"]["session"] == str(k) and got[1]["notes"]["sessions"] == "2"
        assert f"2 boot sessions in this log; the dataset holds session {k} (" in " ".join(got[1]["warnings"])
    # By default the longest: the 700 s flight, not the 51 s one.
    cols, meta = ingest_columns(both)
    assert meta["notes"]["session"] == "2"
    assert_same_dataset((cols, meta), ingest_columns(b))
    w = [x for x in meta["warnings"] if "boot sessions" in x]
    assert len(w) == 1 and "session 2 (208.7..909.3 s), the longest" in w[0]


def test_a_log_with_itself_overlapping_boot_times_is_never_interleaved(tmp_path):
    a = small_log(SPARK)
    twice = cat(tmp_path / "twice.bin", a, a)
    alone = ingest_columns(a)
    runs = ingest_sessions(twice)
    assert [k for k, _, _ in runs] == [1, 2]
    for _, cols, meta in runs:
        assert_same_dataset((cols, meta), alone)
    # The default dataset is one copy (the first of two equally long): each boot time once, in order.
    t = ingest_columns(twice)[0]["time_s"]
    assert np.all(np.diff(t) > 0) and len(t) == len(alone[0]["time_s"])


def test_a_31_log_then_a_36_log_each_decodes_with_its_own_layouts(tmp_path):
    old = write_31(tmp_path / "copter31.bin")
    new = small_log(BEAST)
    both = cat(tmp_path / "both.bin", old, new)
    with DataFlashLog(both) as log:
        assert log.skipped_bytes == 0
        log.select_session(1)
        assert "TimeMS" in log.read("ATT").columns and "TimeUS" not in log.read("ATT").columns
        assert len(log.read("ATT")) == 300
        log.select_session(2)
        assert "TimeUS" in log.read("ATT").columns and "TimeMS" not in log.read("ATT").columns
    # Before sessions this exited 1 with KeyError('no time field'): the two ATT layouts share no time column.
    assert_same_dataset(ingest_columns(both, session=1), ingest_columns(old))
    assert_same_dataset(ingest_columns(both, session=2), ingest_columns(new))
    d = info(both)
    assert [(s["index"], s["firmware"]) for s in d["sessions"]] == [(1, "ArduCopter V3.1.3 (7cd3a2ba)"),
                                                                   (2, "ArduCopter V3.6.4 (6c4da9e3)")]
    assert d["sessions"][0]["start_s"] == pytest.approx(5.003, abs=1e-9)   # CURR's first TimeMS, ms storage
    assert d["sessions"][0]["end_s"] == pytest.approx(34.903, abs=1e-9)


def test_a_33_log_then_a_36_log_keeps_the_first_logs_sources(tmp_path):
    a = shared_log("dronekit_log171.bin")   # ArduCopter V3.3-dev: EKF1, CURR
    b = small_log(BEAST)
    both = cat(tmp_path / "both.bin", a, b)
    got = ingest_columns(both, session=1)
    assert got[1]["sources"]["x_m"].startswith("EKF1.")
    assert np.isfinite(got[0]["x_m"]).mean() > 0.9
    assert_same_dataset(got, ingest_columns(a))


@pytest.mark.parametrize("samples", [None, 50, 7])
def test_a_second_log_without_its_header_is_found_by_its_clock_going_back(tmp_path, monkeypatch, samples):
    # samples: the clock is first looked at on that many records (the default sees every IMU record of this log).
    if samples is not None:
        monkeypatch.setattr(dataflash, "CLOCK_SAMPLES", samples)
    a = small_log(SPARK)
    # The second copy loses its first record (the FMT of FMT, 89 bytes): no new header, only the clock tells.
    both = cat(tmp_path / "headless.bin", a, a, cut_first=89)
    size = a.stat().st_size
    with DataFlashLog(a) as la:
        # The most frequent timed message: IMU and IMU2 have 1258 records each, a tie goes to the later name.
        imu = la.read("IMU2").offsets
        n_imu = len(imu)
        every = np.sort(np.concatenate([la.read(n).offsets for n in la.names()]))
    with DataFlashLog(both) as log:
        ss = log.sessions()
        assert [s.cause for s in ss] == ["start of file", "time went back"]
        # The cut is just after copy 1's last IMU2 record, whatever the sampling.
        after = every[every > imu[-1]]
        assert ss[1].start_offset == (int(after[0]) if after.size else size)
        assert ss[1].start_offset <= size + int(imu[0]) - 89
        for k in (1, 2):
            log.select_session(k)
            assert len(log.read("IMU2")) == n_imu
        assert ss[0].start_s == ss[1].start_s and ss[0].end_s == ss[1].end_s


def test_a_log_written_one_instance_after_another_is_one_session(tmp_path):
    # Our hybrid writer puts all of XKF1 core 0, then all of core 1 (and BAT instance by instance): the clock of a
    # message with an instance column goes back between instances without any reboot.
    from tests.logtools import hybrid_logs

    p = tmp_path / "loeg.bin"
    hybrid_logs.write_loweheiser(p)
    with DataFlashLog(p) as log:
        xkf1 = log.read("XKF1")
        t = xkf1.columns["TimeUS"].astype(float) * 1e-6
        assert np.min(np.diff(t)) < -dataflash.BOOT_BACKSTEP_S  # the trap is there
        assert len(log.sessions()) == 1
    _, meta = ingest_columns(p)
    assert meta["notes"]["sessions"] == "1"


def test_ulog_with_itself_is_reported_and_each_copy_reads_as_the_log_alone(tmp_path):
    a = small_log("pyulog_sample_appended_multiple.ulg")
    twice = cat(tmp_path / "twice.ulg", a, a)
    alone = ingest_columns(a)
    cols, meta = ingest_columns(twice)
    w = [x for x in meta["warnings"] if "boot sessions" in x]
    assert len(w) == 1 and "the dataset holds session 1 (" in w[0]
    assert meta["notes"]["session"] == "1" and meta["notes"]["sessions"] == "2"
    assert_same_dataset((cols, meta), alone)
    assert_same_dataset(ingest_columns(twice, session=2), alone)
    d = info(twice)
    size = a.stat().st_size
    assert [(s["start_offset"], s["end_offset"]) for s in d["sessions"]] == [(0, size), (size, 2 * size)]
    assert d["sessions"][0]["firmware"] == d["sessions"][1]["firmware"] is not None


# ---------------------------------------------------------------------------------------------- the command line
def test_cli_session_n_and_all_write_each_session(tmp_path):
    a, b = small_log(SPARK), small_log(BEAST)
    both = cat(tmp_path / "both.bin", a, b)
    out = tmp_path / "one.parquet"
    res = run("ingest", both, "-o", out, "--session", "1", "-q")
    assert res.returncode == 0, res.stderr
    assert "2 boot sessions in this log; the dataset holds session 1" in res.stderr
    df, meta = read_parquet(str(out))
    cols, _ = ingest_columns(a)
    assert np.array_equal(df["x_m"].to_numpy(), cols["x_m"], equal_nan=True)
    assert meta["notes"]["session"] == "1"

    res = run("ingest", both, "-o", tmp_path / "all.parquet", "--session", "all", "-q")
    assert res.returncode == 0, res.stderr
    assert sorted(p.name for p in tmp_path.glob("all*")) == ["all.s1.parquet", "all.s2.parquet"]
    for k, alone in ((1, a), (2, b)):
        df, meta = read_parquet(str(tmp_path / f"all.s{k}.parquet"))
        cols, _ = ingest_columns(alone)
        assert np.array_equal(df["time_s"].to_numpy(), cols["time_s"])
        assert np.array_equal(df["yaw_rad"].to_numpy(), cols["yaw_rad"], equal_nan=True)
        assert meta["notes"]["session"] == str(k)


@pytest.mark.parametrize("arg", ["3", "0", "-1", "two"])
def test_cli_bad_session_is_one_line_exit_2_and_no_output(tmp_path, arg):
    both = cat(tmp_path / "both.bin", small_log(SPARK), small_log(BEAST))
    out = tmp_path / "d.parquet"
    res = run("ingest", both, "-o", out, "--session", arg)
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in res.stderr, res.stderr
    assert (str(both) in lines[0]) if arg == "3" else ("--session" in lines[0])
    assert not out.exists() and not list(tmp_path.glob("d*"))


def test_cli_session_with_several_logs_is_refused(tmp_path):
    res = run("ingest", small_log(SPARK), small_log(BEAST), "-o", tmp_path / "out", "--session", "1")
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1 and "--session" in res.stderr
    assert not (tmp_path / "out").exists()


def test_cli_info_lists_the_sessions(tmp_path):
    old = write_31(tmp_path / "copter31.bin")
    both = cat(tmp_path / "both.bin", old, small_log(BEAST))
    res = run("info", both)
    assert res.returncode == 0, res.stderr
    assert "boot sessions (2" in res.stdout
    assert "1: 5.003 .. 34.903 s (29.9 s)" in res.stdout and "firmware ArduCopter V3.1.3" in res.stdout
    assert "firmware ArduCopter V3.6.4 (6c4da9e3) (new header)" in res.stdout
    d = json.loads(run("info", both, "--json").stdout)
    assert len(d["sessions"]) == 2 and d["notes"]["session"] == "2"
    assert d["sessions"][1]["duration_s"] == pytest.approx(700.64, abs=0.01)  # beast's IMU span


def test_cli_session_on_a_ulog_holding_two_logs(tmp_path):
    a, b = small_log("pyulog_sample_appended_multiple.ulg"), small_log("pyulog_sample_px4_events.ulg")
    both = cat(tmp_path / "both.ulg", a, b)
    res = run("ingest", both, "-o", tmp_path / "first.parquet", "--session", "1", "-q")
    assert res.returncode == 0, res.stderr
    df, meta = read_parquet(str(tmp_path / "first.parquet"))
    cols, _ = ingest_columns(a)
    assert np.array_equal(df["roll_rad"].to_numpy(), cols["roll_rad"], equal_nan=True)
    assert meta["notes"]["session"] == "1" and meta["notes"]["sessions"] == "2"
    # The default is the longer flight (31 s against 10 s on their clocks), the second.
    res = run("ingest", both, "-o", tmp_path / "d.parquet", "-q")
    assert res.returncode == 0 and "the dataset holds session 2" in res.stderr and "the longest" in res.stderr
    res = run("ingest", both, "-o", tmp_path / "x.parquet", "--session", "3")
    assert res.returncode == 2 and "no boot session 3" in res.stderr and not (tmp_path / "x.parquet").exists()
