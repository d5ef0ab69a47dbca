"""What a log can come as (issue 13, item 7): compressed (gzip, xz, zstd, bzip2, a zip of one file, recognised by
content), from standard input (``-``), and what is refused at once (a FIFO, a device, a socket, a directory where a
file is expected), never waited on. Every nasty file is written here, in the test.

A hang must fail the test, not hang the suite: whatever could block runs as a subprocess with a timeout, or in a
thread that the test releases itself.
"""

from __future__ import annotations

import bz2
import gzip
import hashlib
import io
import json
import lzma
import os
import socket
import subprocess
import sys
import tarfile
import threading
import zipfile

import pandas as pd
import pytest
import zstandard

from infra.errors import LogError
from logtools import pipeline
from logtools.cli import main
from logtools.dataset import read_parquet
from logtools.readers import detect_format, source
from tests.logpaths import REPO, small_log

ENV = dict(os.environ, PYTHONPATH=str(REPO))
TIMEOUT_S = 20

#: One small log per format, each ingesting to a dataset of a few hundred rows or more.
LOGS = ["spark404_log.bin", "uavlogviewer_vtol.tlog", "pyulog_sample_appended_multiple.ulg"]


def _zip(data: bytes, name: str) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr(name, data)
    return buf.getvalue()


#: compression name -> (file suffix, compress(bytes, member name))
COMPRESSORS = {
    "gzip": (".gz", lambda b, n: gzip.compress(b)),
    "xz": (".xz", lambda b, n: lzma.compress(b)),
    "zstd": (".zst", lambda b, n: zstandard.ZstdCompressor(write_checksum=True).compress(b)),  # as the zstd CLI
    "bzip2": (".bz2", lambda b, n: bz2.compress(b)),
    "zip": (".zip", _zip),
}


def compressed(tmp_path, name: str, kind: str, as_name: str | None = None):
    """``name`` from tests/data/logs compressed as ``kind``, written under tmp_path."""
    suffix, compress = COMPRESSORS[kind]
    p = tmp_path / (as_name or name + suffix)
    p.write_bytes(compress(small_log(name).read_bytes(), name))
    return p


def run(*args, stdin=None, env=None):
    """The real console entry point in a subprocess, bounded in time: a hang is a failed test."""
    return subprocess.run([sys.executable, "-m", "logtools.cli", *map(str, args)], capture_output=True,
                          env=env or ENV, timeout=TIMEOUT_S, stdin=stdin if stdin is not None else subprocess.DEVNULL)


class Result:
    def __init__(self, returncode: int, stdout: str, stderr: str):
        self.returncode, self.stdout, self.stderr = returncode, stdout, stderr


def cli(capsys, *args) -> Result:
    """The command line in this process (for what cannot block: faster than a subprocess)."""
    capsys.readouterr()
    rc = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return Result(rc, out, err)


def assert_refused(res, path, *words):
    """Exit 2, one line on stderr naming the file and the problem, no traceback."""
    err = res.stderr.decode(errors="replace") if isinstance(res.stderr, bytes) else res.stderr
    assert res.returncode == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert str(path) in lines[0], lines[0]
    for w in words:
        assert w in lines[0], lines[0]
    assert "Traceback" not in err


def _comparable(meta: dict) -> dict:
    """Metadata without what names the source file and how it came (which differ between the forms of one log)."""
    skip = {"source_file", "source_sha256", "source_size_bytes", "compression", "notes"}
    return {k: v for k, v in meta.items() if k not in skip}


def _plain_notes(notes: dict) -> dict:
    return {k: v for k, v in notes.items() if k not in ("compression", "decompressed_bytes", "compressed_member")}


@pytest.fixture
def private_tmpdir(tmp_path, monkeypatch):
    """$TMPDIR for this test only, so the test can see that every temporary copy is gone afterwards."""
    d = tmp_path / "tmpdir"
    d.mkdir()
    monkeypatch.setattr("tempfile.tempdir", str(d))
    return d


# ------------------------------------------------------------------------------------------------ compressed logs
@pytest.mark.parametrize("kind", sorted(COMPRESSORS))
@pytest.mark.parametrize("name", LOGS)
def test_each_compressed_form_ingests_to_the_same_dataset(tmp_path, private_tmpdir, name, kind):
    plain, plain_meta = pipeline.ingest_with_metadata(small_log(name))
    p = compressed(tmp_path, name, kind)
    frame, meta = pipeline.ingest_with_metadata(p)
    pd.testing.assert_frame_equal(frame, plain, check_exact=True)
    assert meta["compression"] == kind and plain_meta["compression"] is None
    # the source is the file given: its name, size and digest are those of the compressed bytes
    assert meta["source_file"] == p.name
    assert meta["source_size_bytes"] == p.stat().st_size
    assert meta["source_sha256"] == hashlib.sha256(p.read_bytes()).hexdigest() != plain_meta["source_sha256"]
    assert _comparable(meta) == _comparable(plain_meta)
    assert meta["notes"]["compression"] == kind
    assert meta["notes"]["decompressed_bytes"] == str(small_log(name).stat().st_size)
    assert _plain_notes(meta["notes"]) == plain_meta["notes"]
    if kind == "zip":
        assert meta["notes"]["compressed_member"] == name
    assert detect_format(p) == detect_format(small_log(name))
    assert os.listdir(private_tmpdir) == [], "the decompressed copy is deleted"


def test_the_compressed_dataset_written_by_the_cli_names_its_compression(tmp_path, capsys):
    p = compressed(tmp_path, "spark404_log.bin", "zstd")
    out = tmp_path / "d.parquet"
    res = cli(capsys, "ingest", p, "-o", out)
    assert res.returncode == 0, res.stderr
    frame, meta = read_parquet(str(out))
    pd.testing.assert_frame_equal(frame, pipeline.ingest(small_log("spark404_log.bin")), check_exact=True)
    assert meta["compression"] == "zstd" and meta["format"] == "dataflash"
    assert meta["source_sha256"] == hashlib.sha256(p.read_bytes()).hexdigest()


def test_a_log_compressed_in_pieces_reads_whole(tmp_path):
    """Concatenated gzip members and zstd frames (what appending to a compressed log gives) are one stream."""
    data = small_log("spark404_log.bin").read_bytes()
    plain = pipeline.ingest(small_log("spark404_log.bin"))
    half = len(data) // 2
    cctx = zstandard.ZstdCompressor()
    for kind, blob in (("gzip", gzip.compress(data[:half]) + gzip.compress(data[half:])),
                       ("zstd", cctx.compress(data[:half]) + cctx.compress(data[half:]))):
        p = tmp_path / f"pieces.{kind}"
        p.write_bytes(blob)
        frame, meta = pipeline.ingest_with_metadata(p)
        pd.testing.assert_frame_equal(frame, plain, check_exact=True)
        assert meta["compression"] == kind


def test_a_folder_run_finds_compressed_logs_and_names_them_by_their_log(tmp_path, capsys):
    """Folder mode picks up ``.bin.gz``, ``.tlog.xz``, ``.ulg.zst`` ... beside the plain logs; a compressed log's
    output drops both suffixes (``a.bin.gz`` -> ``a.parquet``), unless the plain log of the same stem is beside it,
    when each keeps its own (``c.bin.parquet``, ``c.bin.zst.parquet``); every dataset equals the plain log's."""
    logs = tmp_path / "logs"
    logs.mkdir()
    a = compressed(logs, "spark404_log.bin", "gzip", as_name="a.bin.gz")
    b = compressed(logs, "uavlogviewer_vtol.tlog", "xz", as_name="b.tlog.xz")
    u = compressed(logs, "pyulog_sample_appended_multiple.ulg", "zstd", as_name="u.ulg.zst")
    (logs / "c.bin").write_bytes(small_log("spark404_log.bin").read_bytes())
    cz = compressed(logs, "spark404_log.bin", "zstd", as_name="c.bin.zst")
    (logs / "notes.gz").write_bytes(gzip.compress(b"not a log, and not named as one"))  # no log suffix: not an input
    out = tmp_path / "out"
    res = cli(capsys, "ingest", logs, "-o", out, "-q")
    assert res.returncode == 0, res.stderr
    expect = {"a.parquet": ("spark404_log.bin", a), "b.parquet": ("uavlogviewer_vtol.tlog", b),
              "u.parquet": ("pyulog_sample_appended_multiple.ulg", u),
              "c.bin.parquet": ("spark404_log.bin", logs / "c.bin"), "c.bin.zst.parquet": ("spark404_log.bin", cz)}
    assert sorted(f for f in os.listdir(out) if f != "fleet.parquet") == sorted(expect)
    for name, (plain, given) in expect.items():
        frame, meta = read_parquet(str(out / name))
        pd.testing.assert_frame_equal(frame, pipeline.ingest(small_log(plain)), check_exact=True)
        assert meta["source_file"] == given.name
    table = pd.read_parquet(out / "fleet.parquet")
    assert sorted(table["file"]) == sorted(["a.bin.gz", "b.tlog.xz", "u.ulg.zst", "c.bin", "c.bin.zst"])
    assert (table["status"] == "ok").all()


def test_standard_input_among_several_inputs_is_refused_before_any_work(tmp_path):
    out = tmp_path / "out"
    with open(small_log("spark404_log.bin"), "rb") as stdin:
        res = run("ingest", "-", small_log("beast_sample.bin"), "-o", out, stdin=stdin)
    assert_refused(res, "-", "standard input", "single-file")
    assert not out.exists(), "nothing written, not even the other input's dataset"


def test_compression_is_recognised_by_content_not_by_name(tmp_path):
    """A .bin that is really gzip is read (and said to be gzip); a .gz that is really a plain log is read as plain."""
    fake = compressed(tmp_path, "spark404_log.bin", "gzip", as_name="spark404_log.bin")
    frame, meta = pipeline.ingest_with_metadata(fake)
    pd.testing.assert_frame_equal(frame, pipeline.ingest(small_log("spark404_log.bin")), check_exact=True)
    assert meta["compression"] == "gzip"
    honest = tmp_path / "plain.bin.gz"
    honest.write_bytes(small_log("spark404_log.bin").read_bytes())
    assert pipeline.ingest_with_metadata(honest)[1]["compression"] is None


def test_info_on_a_compressed_log(tmp_path, capsys):
    p = compressed(tmp_path, "uavlogviewer_vtol.tlog", "xz")
    res = cli(capsys, "info", p, "--json")
    assert res.returncode == 0, res.stderr
    d = json.loads(res.stdout)
    want = pipeline.info(small_log("uavlogviewer_vtol.tlog"))
    assert d["file"] == str(p) and d["size_bytes"] == p.stat().st_size
    assert d["format"] == "tlog" and d["compression"] == "xz" and want["compression"] is None
    assert d["channels"] == want["channels"] and d["message_counts"] == want["message_counts"]
    assert d["notes"]["compression"] == "xz"
    res = cli(capsys, "info", p)
    assert res.returncode == 0, res.stderr
    assert "compression: xz" in res.stdout


# ---------------------------------------------------------------------------------------- bad compressed data
def test_a_zip_of_two_files_is_refused(tmp_path, capsys):
    p = tmp_path / "two.zip"
    with zipfile.ZipFile(p, "w") as zf:
        zf.writestr("a.bin", small_log("spark404_log.bin").read_bytes())
        zf.writestr("b.bin", small_log("amc_backend_log_80k.bin").read_bytes())
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    res = cli(capsys, "ingest", p, "-o", out_dir / "d.parquet")
    assert_refused(res, p, "a zip of 2 files", "a.bin", "b.bin")
    assert os.listdir(out_dir) == []
    empty = tmp_path / "empty.zip"
    with zipfile.ZipFile(empty, "w"):
        pass
    assert_refused(cli(capsys, "info", empty), empty, "no file")


@pytest.mark.parametrize("kind", ["gzip", "xz", "zstd", "bzip2", "zip"])
def test_truncated_compressed_data_is_refused(tmp_path, private_tmpdir, capsys, kind):
    whole = compressed(tmp_path, "spark404_log.bin", kind)
    p = tmp_path / ("cut_" + whole.name)
    p.write_bytes(whole.read_bytes()[: whole.stat().st_size // 2])
    tmpdir = private_tmpdir
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    res = cli(capsys, "ingest", p, "-o", out_dir / "d.parquet")
    # a zip cut in half has lost its central directory, so it is not recognisable as a whole zip: corrupt
    assert_refused(res, p, "corrupt" if kind == "zip" else "truncated", kind)
    assert os.listdir(out_dir) == [] and os.listdir(tmpdir) == [], "no output, no temporary copy left"
    assert_refused(cli(capsys, "info", p), p, kind)


@pytest.mark.parametrize("kind", ["gzip", "xz", "zstd", "bzip2"])
def test_corrupt_compressed_data_is_refused(tmp_path, capsys, kind):
    """Bytes flipped inside the stream: caught by the format's own check (CRC, checksum)."""
    b = bytearray(compressed(tmp_path, "spark404_log.bin", kind).read_bytes())
    mid = len(b) // 2
    b[mid:mid + 64] = bytes(x ^ 0x5A for x in b[mid:mid + 64])
    p = tmp_path / f"flipped.{kind}"
    p.write_bytes(bytes(b))
    assert_refused(cli(capsys, "info", p), p, "corrupt", kind)


def test_a_zip_bomb_is_refused_at_the_limit(tmp_path, private_tmpdir, monkeypatch):
    """Decompression stops at MAX_DECOMPRESSED_BYTES (lowered here): refused, and the copy is gone."""
    monkeypatch.setattr(source, "MAX_DECOMPRESSED_BYTES", 1 << 20)
    bomb = tmp_path / "bomb.bin.gz"
    bomb.write_bytes(gzip.compress(bytes(64 << 20), 9))        # 64 MiB of zeros in about 64 kB
    with pytest.raises(LogError, match=r"decompresses to more than 1048576 bytes, the limit") as e:
        pipeline.ingest(bomb)
    assert e.value.path == str(bomb)
    assert os.listdir(private_tmpdir) == []
    # a zip says its size up front: refused before a byte is written
    z = tmp_path / "bomb.zip"
    with zipfile.ZipFile(z, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("big.bin", bytes(4 << 20))
    with pytest.raises(LogError, match="more than"):
        pipeline.info(z)
    # and the real limit lets a real log through
    monkeypatch.setattr(source, "MAX_DECOMPRESSED_BYTES", small_log("spark404_log.bin").stat().st_size)
    assert pipeline.ingest_with_metadata(compressed(tmp_path, "spark404_log.bin", "gzip"))[1]["compression"] == "gzip"


def test_the_limit_is_stated_and_generous():
    assert source.MAX_DECOMPRESSED_BYTES == 8 << 30


def test_only_one_layer_is_read(tmp_path, capsys):
    twice = tmp_path / "twice.bin.gz.gz"
    twice.write_bytes(gzip.compress(gzip.compress(small_log("spark404_log.bin").read_bytes())))
    assert_refused(cli(capsys, "info", twice), twice, "gzip data inside gzip data", "only one layer")
    tgz = tmp_path / "logs.tar.gz"
    with tarfile.open(tgz, "w:gz") as tf:
        tf.add(small_log("spark404_log.bin"), arcname="spark404_log.bin")
    assert_refused(cli(capsys, "info", tgz), tgz, "a tar archive")


# ----------------------------------------------------------------------------------------- not regular files
def test_a_fifo_is_refused_at_once(tmp_path):
    fifo = tmp_path / "flight.bin"
    os.mkfifo(fifo)
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    assert_refused(run("ingest", fifo, "-o", out_dir / "d.parquet"), fifo, "not a regular file (a FIFO)")
    assert os.listdir(out_dir) == []
    assert_refused(run("info", fifo), fifo, "not a regular file (a FIFO)")


def test_a_fifo_in_folder_mode_is_an_error_row_and_the_rest_is_ingested(tmp_path):
    # the fleet hashes each input before reading it; that hash must refuse a FIFO as the readers do, or the whole
    # folder run waits for a writer that never comes
    logs = tmp_path / "logs"
    logs.mkdir()
    good = logs / "good.bin"
    good.write_bytes(small_log("spark404_log.bin").read_bytes())
    os.mkfifo(logs / "pipe.bin")
    out_dir = tmp_path / "out"
    r = run("ingest", logs, "-o", out_dir)
    assert r.returncode == 2, r.stderr
    assert "pipe.bin" in r.stderr.decode() and "not a regular file (a FIFO)" in r.stderr.decode(), r.stderr
    table = pd.read_parquet(out_dir / "fleet.parquet").set_index("file")
    assert table.loc["pipe.bin", "status"] == "error" and "FIFO" in table.loc["pipe.bin", "error"]
    assert table.loc["good.bin", "status"] == "ok"
    assert (out_dir / "good.parquet").is_file() and not (out_dir / "pipe.parquet").exists()


def test_the_readers_refuse_a_fifo_without_waiting_for_a_writer(tmp_path):
    """Each way in (format detection, the mapped readers, the ULog reader, the digest), in a thread this test
    releases itself (by opening the FIFO for writing) if it blocks, so a regression fails instead of hanging."""
    from logtools.readers.dataflash import DataFlashLog
    from logtools.readers.tlog import TlogLog
    from logtools.readers.ulog import open_ulog

    fifo = tmp_path / "pipe.ulg"
    os.mkfifo(fifo)
    calls = {"detect_format": lambda: detect_format(fifo), "DataFlashLog": lambda: DataFlashLog(fifo).open(),
             "TlogLog": lambda: TlogLog(fifo).open(), "open_ulog": lambda: open_ulog(fifo),
             "sha256_of_log": lambda: pipeline.sha256_of_log(fifo), "ingest": lambda: pipeline.ingest(fifo)}
    for what, call in calls.items():
        got = []

        def target():
            try:
                call()
                got.append("no error")
            except LogError as e:
                got.append(e.problem)

        t = threading.Thread(target=target, daemon=True)
        t.start()
        t.join(5)
        blocked = t.is_alive()
        if blocked:                             # let it go, then fail
            fd = os.open(fifo, os.O_WRONLY | os.O_NONBLOCK)
            os.close(fd)
            t.join(5)
        assert not blocked, f"{what} waited on the FIFO"
        assert got == ["not a regular file (a FIFO)"], (what, got)


def test_dev_zero_is_refused_not_read_for_ever(tmp_path):
    assert_refused(run("info", "/dev/zero"), "/dev/zero", "not a regular file (a character device)")
    link = tmp_path / "zero.bin"
    link.symlink_to("/dev/zero")
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    assert_refused(run("ingest", link, "-o", out_dir / "d.parquet"), link, "a character device")
    assert os.listdir(out_dir) == []


def test_a_socket_is_refused(tmp_path):
    path = tmp_path / "s.bin"
    if len(os.fsencode(path)) > 100:
        pytest.skip("the temporary path is too long for a Unix socket")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        s.bind(str(path))
        assert_refused(run("info", path), path, "not a regular file (a socket)")
    finally:
        s.close()


def test_a_directory_where_a_log_is_expected(tmp_path, capsys):
    """``info`` takes one log: a directory is refused. ``ingest`` takes a directory as a folder of logs (folder
    mode), and keeps doing so."""
    d = tmp_path / "logs"
    d.mkdir()
    assert_refused(cli(capsys, "info", d), d, "is a directory")
    with pytest.raises(LogError, match="is a directory"):
        pipeline.ingest(d)
    (d / "a.bin").write_bytes(small_log("spark404_log.bin").read_bytes())
    out = tmp_path / "out"
    res = cli(capsys, "ingest", d, "-o", out, "-q")
    assert res.returncode == 0, res.stderr
    assert (out / "a.parquet").exists()


def test_a_missing_file_still_says_so(tmp_path, capsys):
    assert_refused(cli(capsys, "info", tmp_path / "nope.bin"), tmp_path / "nope.bin", "no such file")


# ------------------------------------------------------------------------------------------------ standard input
def test_dash_reads_standard_input(tmp_path):
    gz = compressed(tmp_path, "spark404_log.bin", "gzip")
    out = tmp_path / "d.parquet"
    tmpdir = tmp_path / "tmpdir"
    tmpdir.mkdir()
    with open(gz, "rb") as f:
        res = run("ingest", "-", "-o", out, "-q", stdin=f, env=dict(ENV, TMPDIR=str(tmpdir)))
    assert res.returncode == 0, res.stderr
    plain_out = tmp_path / "plain.parquet"          # the same code as the run above: a subprocess too
    assert run("ingest", small_log("spark404_log.bin"), "-o", plain_out, "-q").returncode == 0
    frame, meta = read_parquet(str(out))
    pd.testing.assert_frame_equal(frame, read_parquet(str(plain_out))[0], check_exact=True)
    assert meta["source_file"] == "<stdin>" and meta["compression"] == "gzip"
    assert meta["source_sha256"] == hashlib.sha256(gz.read_bytes()).hexdigest()
    assert meta["source_size_bytes"] == gz.stat().st_size
    assert os.listdir(tmpdir) == [], "the copy of standard input is deleted"
    with open(small_log("pyulog_sample_appended_multiple.ulg"), "rb") as f:
        res = run("info", "-", "--json", stdin=f)
    assert res.returncode == 0, res.stderr
    d = json.loads(res.stdout)
    assert d["file"] == "<stdin>" and d["format"] == "ulog" and d["compression"] is None


def test_empty_or_bad_standard_input_is_refused(tmp_path):
    res = run("info", "-", stdin=subprocess.DEVNULL)
    assert_refused(res, "<stdin>", "empty file")
    junk = tmp_path / "junk"
    junk.write_bytes(gzip.compress(b"not a log at all " * 100))
    with open(junk, "rb") as f:
        assert_refused(run("info", "-", stdin=f), "<stdin>", "not a flight log")


def test_a_terminal_on_standard_input_is_refused_not_waited_on():
    import pty

    master, slave = pty.openpty()
    try:
        with os.fdopen(os.dup(slave), "rb") as tty:
            assert_refused(run("info", "-", stdin=tty), "<stdin>", "is a terminal")
    finally:
        os.close(master)
        os.close(slave)
