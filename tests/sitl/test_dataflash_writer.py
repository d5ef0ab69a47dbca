"""The DataFlash writer: round trips through pymavlink and our reader, 4.6.2 layouts, atomic files, validation."""

from __future__ import annotations

import math
import os
import pathlib
import re
import subprocess
import sys

import numpy as np
import pytest

from logtools.readers.dataflash import DataFlashLog
from tests.pymavlink_ref import pymavlink_records
from infra.dataflash import MULTS, UNITS
from sitl.flightlog.layouts import FROM_462_LOG, FROM_LOGS_MD, LAYOUTS
from sitl.flightlog.writer import DataFlashWriter
from tests.logpaths import REPO, small_log

os.environ["MAVLINK20"] = "1"  # before pymavlink is imported anywhere below

REAL_462 = "amc_backend_log_80k.bin"
LOGS_MD = REPO.parent / "shared" / "reference" / "LOGS.md"
_SCALE = {"c": 100.0, "C": 100.0, "e": 100.0, "E": 100.0, "L": 1e7}
_FLOAT = {"f": np.float32, "d": np.float64, "g": np.float16}
DURATION_S = 20


# ---------------------------------------------------------------------------------------------------------------
# a synthetic hybrid log
# ---------------------------------------------------------------------------------------------------------------
def _random_column(rng, layout, i, n):
    """Values a vehicle could log for field i, deliberately off the scaled grids so rounding is exercised."""
    ch = layout.format[i]
    col = layout.columns[i]
    if ch == "L":
        return (52.45 if col in ("Lat",) else 10.55) + rng.uniform(-0.01, 0.01, n)
    if ch in "cC":
        return rng.uniform(0 if ch == "C" else -300, 300, n)
    if ch in "eE":
        return rng.uniform(0 if ch == "E" else -1e5, 1e5, n)
    if ch in "fdg":
        v = rng.normal(0, 50, n)
        if col in ("OilP", "RemPct"):  # keep some NaN: the firmware logs NaN for "not available"
            v[::3] = np.nan
        return v
    if ch in "bBM":
        return rng.integers(0, 100, n)
    if ch in "hH":
        return rng.integers(0, 30000, n)
    if ch in "iI":
        return rng.integers(0, 2**31 - 1, n)
    if ch in "qQ":
        return rng.integers(0, 2**62, n)
    if ch == "N":
        return np.array([f"s{k % 97}" for k in range(n)])
    if ch == "Z":
        return np.array([f"text {k}" for k in range(n)])
    raise AssertionError(ch)


def _stream(rng, name, rate_hz, offset_us=0, **fixed):
    """Columns of one stream at ``rate_hz`` over DURATION_S seconds, with fixed values where given."""
    lay = LAYOUTS[name]
    n = int(DURATION_S * rate_hz)
    cols = {"TimeUS": (np.arange(n, dtype=np.uint64) * np.uint64(round(1e6 / rate_hz)) + np.uint64(offset_us + 1000))}
    for i, c in enumerate(lay.columns[1:], start=1):
        cols[c] = fixed[c] if c in fixed else _random_column(rng, lay, i, n)
    return name, cols


def _rows(name, cols):
    n = max(np.size(v) for v in cols.values())
    return [(name, {c: (v[k] if np.ndim(v) else v) for c, v in cols.items()}) for k in range(n)]


def write_hybrid_log(path, static_ids=True):
    """Write the fixture; returns the records in the order they must appear, as (name, {column: written value})."""
    rng = np.random.default_rng(7)
    expected = []
    with DataFlashWriter(path, static_ids=static_ids) as w:
        w.write("VER", 500, 10, 5013, 4, 6, 2, 255, 515722649, "ArduCopter V4.6.2 (1ebd4d99)", 50, 2, 2)
        expected.append(("VER", dict(zip(LAYOUTS["VER"].columns, (500, 10, 5013, 4, 6, 2, 255, 515722649,
                                                                   "ArduCopter V4.6.2 (1ebd4d99)", 50, 2, 2)))))
        for k, (pname, value, default) in enumerate([("BATT_MONITOR", 4, 0), ("BATT2_MONITOR", 17, 0),
                                                     ("BATT3_MONITOR", 18, 0), ("GEN_TYPE", 3, None),
                                                     ("BATT_CAPACITY", 5000.0, 3300.0), ("EFI_TYPE", 2, 0)]):
            w.param(pname, value, default, time_us=600 + k)
            expected.append(("PARM", {"TimeUS": 600 + k, "Name": pname, "Value": value,
                                      "Default": math.nan if default is None else default}))
        w.message("ArduCopter V4.6.2 (1ebd4d99)", 700)
        expected.append(("MSG", {"TimeUS": 700, "Message": "ArduCopter V4.6.2 (1ebd4d99)"}))
        w.write("MODE", 800, 5, 5, 1)
        expected.append(("MODE", {"TimeUS": 800, "Mode": 5, "ModeNum": 5, "Rsn": 1}))
        w.write("ORGN", 900, 0, 52.4556356, 10.5585815, 49.08)
        expected.append(("ORGN", {"TimeUS": 900, "Type": 0, "Lat": 52.4556356, "Lng": 10.5585815, "Alt": 49.08}))

        batches = [
            _stream(rng, "ATT", 10),
            _stream(rng, "POS", 10, 13),
            _stream(rng, "XKF1", 10, 20, C=0),
            _stream(rng, "XKF1", 10, 20, C=1),  # second EKF core at the same times: ties keep batch order
            _stream(rng, "CTUN", 10, 31),
            _stream(rng, "RCOU", 10, 40),
            _stream(rng, "BAT", 10, 50, Inst=0, H=1),
            _stream(rng, "BAT", 10, 50, Inst=1, H=1),
            _stream(rng, "BAT", 10, 50, Inst=2, H=1, Volt=1.0),
            _stream(rng, "BCL", 2, 55, Instance=0),
            _stream(rng, "GPS", 5, 60, I=0, Status=3, GWk=2360),
            _stream(rng, "IMU", 25, 70, I=0),
            _stream(rng, "GEN", 1, 80, mode=1),
            _stream(rng, "LOEG", 1, 90, I=0),
            _stream(rng, "EFI", 2, 95, IDX=0),
            _stream(rng, "EFI2", 1, 96, ES=2),
            _stream(rng, "ECYL", 1, 97, Inst=0),
            _stream(rng, "IE24", 1, 98),
            _stream(rng, "IEFC", 1, 99),
            _stream(rng, "PSCN", 10, 61), _stream(rng, "PSCE", 10, 62), _stream(rng, "PSCD", 10, 63),
        ]
        w.write_records_interleaved(batches)
        rows = [r for name, cols in batches for r in _rows(name, cols)]
        times = np.array([r[1]["TimeUS"] for r in rows], np.uint64)
        expected.extend(rows[k] for k in np.argsort(times, kind="stable"))
    return expected


@pytest.fixture(scope="module")
def hybrid_log(tmp_path_factory):
    path = tmp_path_factory.mktemp("dfw") / "hybrid.bin"
    expected = write_hybrid_log(path)
    return path, expected


def _data_records(records):
    return [(n, d) for n, d in records if n not in ("FMT", "FMTU", "UNIT", "MULT")]


def assert_value(name, col, ch, written, read):
    """Read-back value equals the written one up to what format character ``ch`` can hold."""
    where = f"{name}.{col}: wrote {written!r}, read {read!r}"
    if ch in _SCALE:
        s = _SCALE[ch]
        assert read == np.rint(float(written) * s) / s, where
        assert abs(read - float(written)) <= 0.5 / s + 1e-12 * abs(float(written)), where
    elif ch in _FLOAT:
        t = _FLOAT[ch]
        assert np.array_equal(t(read), t(written), equal_nan=True), where
    elif ch in "nNZ":
        assert read == written, where
    elif ch == "a":
        assert list(read) == [int(x) for x in written], where
    else:
        assert int(read) == int(written), where


def assert_same(expected, got):
    assert [n for n, _ in got] == [n for n, _ in expected]
    for k, ((name, want), (gname, have)) in enumerate(zip(expected, got)):
        lay = LAYOUTS[name]
        for i, col in enumerate(lay.columns):
            assert_value(name, col, lay.format[i], want[col], have[col])


# ---------------------------------------------------------------------------------------------------------------
# round trips
# ---------------------------------------------------------------------------------------------------------------
def test_pymavlink_reads_back_every_record_in_order(hybrid_log):
    path, expected = hybrid_log
    got = _data_records(pymavlink_records(path))
    assert len(got) == len(expected)
    assert_same(expected, got)


def test_our_reader_reads_back_every_record(hybrid_log):
    path, expected = hybrid_log
    with DataFlashLog(path) as log:
        assert log.skipped_bytes == 0 and not log.truncated
        got = _data_records([(name, d) for _, name, d in log.records()])
        assert_same(expected, got)
        bat = log.read("BAT")
        assert sorted(set(bat.columns["Inst"].tolist())) == [0, 1, 2]
        parm = log.read("PARM")
        values = dict(zip(parm.columns["Name"], parm.columns["Value"]))
        assert values["BATT2_MONITOR"] == 17 and values["BATT3_MONITOR"] == 18
        assert math.isnan(dict(zip(parm.columns["Name"], parm.columns["Default"]))["GEN_TYPE"])


def test_records_are_in_time_order_after_the_preamble(hybrid_log):
    path, _ = hybrid_log
    with DataFlashLog(path) as log:
        t = [d["TimeUS"] for _, name, d in log.records() if name not in ("FMT", "FMTU", "UNIT", "MULT")]
    assert all(int(a) <= int(b) for a, b in zip(t, t[1:]))


def test_units_read_back_equal_the_layout_table(hybrid_log):
    path, expected = hybrid_log
    with DataFlashLog(path) as log:
        units = log.units()
    for name in {n for n, _ in expected} | {"FMT", "FMTU", "UNIT", "MULT"}:
        lay = LAYOUTS[name]
        want = {col: (UNITS[u], None if MULTS[m] == 0 else MULTS[m])
                for col, u, m in zip(lay.columns, lay.units, lay.mults)}
        assert units[name] == want, name


def test_preamble_and_lazy_formats(hybrid_log):
    path, expected = hybrid_log
    with DataFlashLog(path) as log:
        recs = log.records()
    names = [n for _, n, _ in recs]
    first = recs[0][2]
    assert (recs[0][0], names[0]) == (0, "FMT")
    assert (int(first["Type"]), int(first["Length"]), first["Name"], first["Format"], first["Columns"]) == \
        (128, 89, "FMT", "BBnNZ", "Type,Length,Name,Format,Columns")
    assert [recs[k][2]["Name"] for k in (1, 2, 3)] == ["FMTU", "UNIT", "MULT"]
    assert names[4:4 + len(UNITS)] == ["UNIT"] * len(UNITS)
    k = 4 + len(UNITS)
    assert names[k:k + len(MULTS)] == ["MULT"] * len(MULTS)
    k += len(MULTS)
    assert [int(recs[j][2]["FmtType"]) for j in range(k, k + 4)] == [128, 118, 119, 120]
    # Every other type: FMT, then its FMTU, then its first record; and an id used once.
    ids = {}
    for j, (_, name, d) in enumerate(recs):
        if name == "FMT" and d["Name"] not in ("FMT", "FMTU", "UNIT", "MULT"):
            assert names[j + 1] == "FMTU" and int(recs[j + 1][2]["FmtType"]) == int(d["Type"])
            assert names[j + 2] == d["Name"], f"{d['Name']} is defined right before its first record"
            assert d["Name"] not in names[:j], f"{d['Name']} appears before its FMT"
            ids[d["Name"]] = int(d["Type"])
    assert set(ids) == {n for n, _ in expected}
    assert len(set(ids.values())) == len(ids)
    assert not set(ids.values()) & {128, 118, 119, 120}
    for name, tid in ids.items():
        if LAYOUTS[name].type_id is not None:
            assert tid == LAYOUTS[name].type_id, f"{name} keeps its 4.6.2 id"
    assert min(ids[n] for n in ids if n in FROM_LOGS_MD) > 200  # dynamic ids count down from 254


def test_dynamic_ids_only_change_ids(tmp_path, hybrid_log):
    path, expected = hybrid_log
    other = tmp_path / "dyn.bin"
    write_hybrid_log(other, static_ids=False)
    with DataFlashLog(other) as log:
        fmts = {n: f[0] for n, f in log.formats_by_name().items()}
        got = _data_records([(name, d) for _, name, d in log.records()])
    assert fmts["ATT"].type_id != LAYOUTS["ATT"].type_id
    assert_same(expected, got)


def test_mavlogdump_can_dump_it(hybrid_log):
    path, expected = hybrid_log
    script = pathlib.Path(sys.executable).parent / "mavlogdump.py"
    if not script.exists():
        pytest.skip(f"{script} not installed")
    env = dict(os.environ, MAVLINK20="1")
    res = subprocess.run([sys.executable, str(script), "--types", "GEN,BAT", str(path)], capture_output=True,
                         text=True, timeout=120, env=env)
    assert res.returncode == 0, res.stderr
    gen = [ln for ln in res.stdout.splitlines() if "GEN {" in ln]
    assert len(gen) == sum(n == "GEN" for n, _ in expected)
    assert "rpm :" in gen[0] and "ovolt :" in gen[0]
    assert sum("BAT {" in ln for ln in res.stdout.splitlines()) == sum(n == "BAT" for n, _ in expected)


# ---------------------------------------------------------------------------------------------------------------
# layouts against the real 4.6.2 log and LOGS.md
# ---------------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def real_log():
    with DataFlashLog(small_log(REAL_462)) as log:
        yield log


def test_standard_layouts_equal_the_real_462_log(real_log):
    fmts = {n: f[0] for n, f in real_log.formats_by_name().items()}
    t = real_log.read("FMT")
    defined = {t.columns["Name"][k]: (int(t.columns["Type"][k]), int(t.columns["Length"][k]),
                                      t.columns["Format"][k], t.columns["Columns"][k]) for k in range(len(t))}
    units = real_log.units()
    for name in sorted(FROM_462_LOG):
        lay = LAYOUTS[name]
        tid, length, fmt, cols = defined[name]
        assert (tid, length, fmt, cols) == (lay.type_id, lay.length, lay.format, lay.columns_text), name
        want = {col: (UNITS[u], None if MULTS[m] == 0 else MULTS[m])
                for col, u, m in zip(lay.columns, lay.units, lay.mults)}
        assert units[name] == want, name
        if name in fmts:
            assert fmts[name].format == lay.format
    fu = real_log.read("FMTU")
    ids = {int(a): (u, m) for a, u, m in zip(fu.columns["FmtType"], fu.columns["UnitIds"], fu.columns["MultIds"])}
    for name in FROM_462_LOG:
        assert ids[LAYOUTS[name].type_id] == (LAYOUTS[name].units, LAYOUTS[name].mults), name


def test_unit_and_mult_tables_equal_the_real_462_log(real_log, tmp_path):
    unit = real_log.read("UNIT")
    assert {chr(int(i)): lab for i, lab in zip(unit.columns["Id"], unit.columns["Label"])} == UNITS
    assert [chr(int(i)) for i in unit.columns["Id"]] == list(UNITS)
    mult = real_log.read("MULT")
    logged = {chr(int(i)): float(m) for i, m in zip(mult.columns["Id"], mult.columns["Mult"])}
    assert list(logged) == list(MULTS)
    assert logged == {k: float(np.float32(v)) for k, v in MULTS.items()}  # floats widened to double, as 4.6.2
    path = tmp_path / "m.bin"
    with DataFlashWriter(path):
        pass
    with DataFlashLog(path) as ours:
        m2 = ours.read("MULT")
        assert m2.columns["Mult"].tolist() == mult.columns["Mult"].tolist()


def test_payload_bytes_equal_the_real_462_records(real_log, tmp_path):
    """Values read from real 4.6.2 records, written again, give the very same bytes."""
    buf = np.fromfile(small_log(REAL_462), np.uint8)
    names = [n for n in sorted(FROM_462_LOG) if n not in ("FMT", "FMTU", "UNIT", "MULT")
             and real_log.read(n) is not None]
    assert {"ATT", "POS", "XKF1", "CTUN", "RCOU", "BAT", "GPS", "IMU", "PARM", "MSG", "MODE", "VER"} <= set(names)
    path = tmp_path / "again.bin"
    with DataFlashWriter(path) as w:
        for n in names:
            t = real_log.read(n)
            w.write_columns(n, t.columns)
    with DataFlashLog(path) as ours:
        obuf = np.fromfile(path, np.uint8)
        for n in names:
            a, b = real_log.read(n), ours.read(n)
            L = LAYOUTS[n].length
            real = buf[a.offsets[:, None] + np.arange(L)]
            mine = obuf[b.offsets[:, None] + np.arange(L)]
            assert np.array_equal(real, mine), n


def _logs_md_b1():
    if not LOGS_MD.exists():
        pytest.skip(f"{LOGS_MD} not found")
    text = LOGS_MD.read_text(encoding="utf-8")
    section = text[text.index("### B.1"):text.index("### B.2")]
    out = {}
    # "**NAME** (notes, maybe with `code`): `columns | format | units | mults`"; the layout is the first
    # backquoted text with a '|' before the next bold name.
    for m in re.finditer(r"\*\*([A-Z0-9]{2,4})\*\*(?:(?!\*\*).)*?`([^`|]*\|[^`]*)`", section, re.S):
        out.setdefault(m.group(1), [p.strip() for p in m.group(2).split("|")])
    return out


def test_hybrid_layouts_follow_logs_md():
    doc = _logs_md_b1()
    for name in sorted(FROM_LOGS_MD):
        lay = LAYOUTS[name]
        src = doc.get("GEN" if name == "RICH" else name)  # RICH: GEN renamed, fields presumed unchanged
        assert src is not None, f"{name} is not in LOGS.md B.1"
        cols, fmt, units, mults = (src + [""] * 4)[:4]
        assert (lay.columns_text, lay.format) == (cols, fmt), name
        if units.startswith("all"):
            # EFI2: LOGS.md says all "-"; we keep s/F on TimeUS, as every TimeUS has.
            assert lay.units == "s" + "-" * (len(fmt) - 1) and lay.mults == "F" + "-" * (len(fmt) - 1)
        else:
            assert (lay.units, lay.mults) == (units, mults), name


# ---------------------------------------------------------------------------------------------------------------
# files
# ---------------------------------------------------------------------------------------------------------------
def _one_att(w, t=1000):
    w.write("ATT", t, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 3)


def test_file_appears_only_on_close(tmp_path):
    path = tmp_path / "a.bin"
    w = DataFlashWriter(path)
    assert list(tmp_path.iterdir()) == []  # the constructor does no I/O
    w.open()
    _one_att(w)
    assert not path.exists()
    assert [p.parent for p in tmp_path.iterdir()] == [tmp_path]  # the temporary file sits beside path
    w.close()
    assert path.exists() and [p.name for p in tmp_path.iterdir()] == ["a.bin"]
    with DataFlashLog(path) as log:
        assert log.counts()["ATT"] == 1


def test_abort_leaves_nothing(tmp_path):
    path = tmp_path / "a.bin"
    w = DataFlashWriter(path).open()
    _one_att(w)
    w.abort()
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(ValueError, match="not open"):
        _one_att(w)


def test_exception_in_context_aborts_and_existing_log_survives(tmp_path):
    path = tmp_path / "a.bin"
    path.write_bytes(b"old")
    with pytest.raises(RuntimeError):
        with DataFlashWriter(path) as w:
            _one_att(w)
            raise RuntimeError("simulated crash")
    assert path.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["a.bin"]


# ---------------------------------------------------------------------------------------------------------------
# validation and consistency
# ---------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("call, match", [
    (lambda w: w.write("NOPE", 1), "unknown message 'NOPE'"),
    (lambda w: w.write("ATT", 1, 2.0), "ATT takes 8 values"),
    (lambda w: w.write("ATT", 1, 0, 0, 0, 0, 0, 0, 256), r"ATT\.AEKF: value 256 does not fit uint8"),
    (lambda w: w.write("XKF1", 1, 0, 400.0, *[0] * 13), r"XKF1\.Roll: value 400\.0 does not fit int16"),
    (lambda w: w.write("GEN", -1, 0, 0, 0, 0, 0, 0, 0), r"GEN\.TimeUS: value -1 does not fit uint64"),
    (lambda w: w.write("GEN", 1, 0, 0, 0, math.nan, 0, 0, 0), r"GEN\.rpm"),
    (lambda w: w.write("GEN", 1, 0, 0, 0, "4800", 0, 0, 0), r"GEN\.rpm: expected a number"),
    (lambda w: w.write("ATT", 1, 1e39, 0, 0, 0, 0, 0, 0), r"ATT\.DesRoll: value 1e\+39 is out of range"),
    (lambda w: w.param("A_NAME_LONGER_THAN_16", 1.0), r"PARM\.Name: .* the field holds 16"),
    (lambda w: w.message("température", 1), "ASCII"),
    (lambda w: w.write("FMT", 1, 2, "X", "B", "a"), "written by the writer itself"),
    (lambda w: w.write_columns("GEN", {"TimeUS": [1, 2]}), "GEN: missing runTime"),
    (lambda w: w.write_columns("MSG", {"TimeUS": [1], "Message": ["a"], "Extra": [1]}), "unknown Extra"),
    (lambda w: w.write_columns("MSG", {"TimeUS": [1, 2], "Message": ["a", "b", "c"]}), "3 rows"),
    (lambda w: w.write_columns("BAT", {**{c: 0 for c in LAYOUTS["BAT"].columns}, "Inst": [0, 1, 300]}),
     r"BAT\.Inst: value 300 \(row 2\) does not fit uint8"),
    (lambda w: w.write_columns("POS", {**{c: 0.0 for c in LAYOUTS["POS"].columns}, "Lat": [1.0, 215.0]}),
     r"POS\.Lat: value 215\.0 \(row 1\) does not fit int32"),
    (lambda w: w.write_columns("CTUN", {**{c: 0.0 for c in LAYOUTS["CTUN"].columns}, "CRt": [np.nan]}),
     r"CTUN\.CRt"),
    (lambda w: w.write_records_interleaved([("GEN", {"TimeUS": [1]})]), "GEN: missing"),
])
def test_invalid_input_raises_value_error_and_writes_nothing(tmp_path, call, match):
    with DataFlashWriter(tmp_path / "v.bin") as w:
        before = (w.bytes_written, w.records_written)
        with pytest.raises(ValueError, match=match):
            call(w)
        assert (w.bytes_written, w.records_written) == before


def test_write_and_write_columns_give_identical_bytes(tmp_path):
    rng = np.random.default_rng(3)
    batches = [_stream(rng, n, 1) for n in ("GPS", "BAT", "XKF1", "LOEG", "IEFC", "PARM", "MSG", "RCOU")]
    a, b = tmp_path / "a.bin", tmp_path / "b.bin"
    with DataFlashWriter(a) as w:
        for name, cols in batches:
            for _, row in _rows(name, cols):
                w.write(name, *row.values())
    with DataFlashWriter(b) as w:
        for name, cols in batches:
            w.write_columns(name, cols)
    assert a.read_bytes() == b.read_bytes()


def test_record_buffer_flushes_in_time_order(tmp_path):
    path = tmp_path / "buf.bin"
    with DataFlashWriter(path) as w:
        buf = w.buffer()
        for s in range(5):  # a vehicle loop: ATT at 10 Hz in blocks, GEN once a second, BAT per sample
            t = np.arange(10, dtype=np.uint64) * 100_000 + s * 1_000_000
            buf.add_columns("ATT", {c: (t if c == "TimeUS" else 0) for c in LAYOUTS["ATT"].columns})
            buf.add("GEN", s * 1_000_000 + 50_000, s, 100, 0, 4800, 48.0, 10.0, 1)
            for inst in range(3):
                buf.add("BAT", s * 1_000_000 + 500_000, inst, 50, 50, 10, 100, 5, 25, 0.01, 90, 1, 100)
            if s == 2:
                n = buf.flush(until_us=2_000_000)  # keep the newest second buffered
                assert n == 20 + 2 + 6 and len(buf) == 10 + 1 + 3
        assert len(buf) == 14 + 2 * 14
    # close() flushed the rest
    with DataFlashLog(path) as log:
        recs = [(n, d) for _, n, d in log.records() if n in ("ATT", "GEN", "BAT")]
    assert len(recs) == 5 * 14
    times = [int(d["TimeUS"]) for _, d in recs]
    assert times == sorted(times)
    bats = [int(d["Inst"]) for n, d in recs if n == "BAT"]
    assert bats == [0, 1, 2] * 5  # equal times keep the order they were added in


def test_importing_the_writer_needs_numpy_only():
    code = ("import sys, sitl.flightlog.writer; "
            "print(sorted({m.split('.')[0] for m in sys.modules} & {'pymavlink', 'pandas', 'rerun', 'dask'}))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=REPO)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "[]"


def test_early_timestamps_do_not_trip_pymavlink(tmp_path):
    """Records stamped 0..255 us (a simulator clock starting at 0) still read in pymavlink and mavlogdump.

    pymavlink's record-by-record reader takes an FMTU's first field (TimeUS) for FmtType, so FMTU stamps equal to a
    defined id (CTUN is 0, ATT 72 in 4.6.2) would crash it; the writer keeps FMTU stamps at 256 us or later.
    """
    path = tmp_path / "early.bin"
    with DataFlashWriter(path) as w:  # preamble stamped 0
        w.write("CTUN", 0, *[0.0] * 12)
        w.write("ATT", 72, 0, 0, 0, 0, 0, 0, 3)
        w.write("GEN", 100, 1, 2, 0, 4800, 48.0, 10.0, 1)
    with DataFlashLog(path) as log:
        stamps = log.read("FMTU").columns["TimeUS"]
        assert int(stamps.min()) >= 256
        assert [int(t) for t in log.read("ATT").columns["TimeUS"]] == [72]
    got = [n for n, _ in _data_records(pymavlink_records(path))]
    assert got == ["CTUN", "ATT", "GEN"]
    script = pathlib.Path(sys.executable).parent / "mavlogdump.py"
    if script.exists():
        res = subprocess.run([sys.executable, str(script), str(path)], capture_output=True, text=True, timeout=120,
                             env=dict(os.environ, MAVLINK20="1"))
        assert res.returncode == 0, res.stderr
        assert "GEN {" in res.stdout


def test_custom_layout_with_every_format_character(tmp_path):
    from sitl.flightlog.layouts import Layout

    lay = Layout("TST", "QabgdqnhMiIeEC", ("TimeUS", "Arr", "Sb", "Half", "Dbl", "Big", "Tag", "Sh", "Mode", "I32",
                                         "U32", "E", "EU", "CU"),
                 "s" + "-" * 13, "F" + "-" * 13)
    arr = np.arange(64, dtype=np.int16).reshape(2, 32) - 16
    cols = {"TimeUS": [1000, 2000], "Arr": arr, "Sb": [-128, 127], "Half": [1.5, 65504.0], "Dbl": [math.pi, -1e300],
            "Big": [-(2**63), 2**63 - 1], "Tag": ["ab", "wxyz"], "Sh": [-32768, 32767], "Mode": [0, 127],
            "I32": [-(2**31), 2**31 - 1], "U32": [0, 2**32 - 1], "E": [-21474836.48, 21474836.47],
            "EU": [0.0, 42949672.95], "CU": [0.01, 655.35]}
    path = tmp_path / "custom.bin"
    with DataFlashWriter(path, layouts={**LAYOUTS, "TST": lay}) as w:
        w.write_columns("TST", cols)
        with pytest.raises(ValueError, match=r"TST\.Half: value 70000\.0 \(row 0\) is out of range for float16"):
            w.write_columns("TST", {**cols, "Half": [70000.0, 1.0]})
    expected = [("TST", {c: (v[k]) for c, v in cols.items()}) for k in range(2)]
    got = _data_records(pymavlink_records(path))
    assert len(got) == 2
    for (_, want), (_, have) in zip(expected, got):
        for i, col in enumerate(lay.columns):
            assert_value("TST", col, lay.format[i], want[col], have[col])
    with DataFlashLog(path) as log:
        t = log.read("TST")
        assert np.array_equal(t.columns["Arr"], arr)
        assert t.columns["Big"].tolist() == cols["Big"] and t.columns["Tag"].tolist() == cols["Tag"]


@pytest.mark.parametrize("kwargs, match", [
    (dict(name="TOOLONG"), "1-4 ASCII"),
    (dict(format="Qx"), "unknown format character"),
    (dict(units="s"), "1 units for 2 format characters"),
    (dict(mults="F~"), "unknown multiplier id"),
    (dict(columns=("TimeUS", "TimeUS")), "distinct"),
])
def test_bad_layouts_are_refused(kwargs, match):
    from sitl.flightlog.layouts import Layout

    args = dict(name="TST", format="Qf", columns=("TimeUS", "V"), units="s-", mults="F-")
    with pytest.raises(ValueError, match=match):
        Layout(**{**args, **kwargs})


def test_mode_character_takes_0_to_127_and_reads_back_the_same_everywhere(tmp_path):
    """The M rule (infra.dataflash): ArduPilot stores M as uint8, pymavlink reads it as int8, so the writer accepts
    0..127 only; every value in that range reads back equal with pymavlink's DFReader and with our reader."""
    path = tmp_path / "modes.bin"
    modes = np.arange(128)
    with DataFlashWriter(path) as w:
        for bad in (128, 255):
            fits = re.escape("does not fit uint8 ('M', 0..127)")
            with pytest.raises(ValueError, match=rf"MODE\.Mode: value {bad} {fits}"):
                w.write("MODE", 1000, bad, 0, 1)
            with pytest.raises(ValueError, match=rf"MODE\.Mode: value {bad} \(row 1\) {fits}"):
                w.write_columns("MODE", {"TimeUS": [1000, 1001], "Mode": [0, bad], "ModeNum": 0, "Rsn": 1})
        w.write_columns("MODE", {"TimeUS": 1000 + modes, "Mode": modes, "ModeNum": modes, "Rsn": 1})
    got = [d["Mode"] for n, d in pymavlink_records(path) if n == "MODE"]
    assert got == modes.tolist()  # the refused calls wrote nothing
    with DataFlashLog(path) as log:
        assert log.read("MODE").columns["Mode"].tolist() == modes.tolist()
