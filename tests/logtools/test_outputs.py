"""What ``logtools`` writes never destroys anything (issue 13, items 1, 5 and 8).

- An output that IS an input (the same path, another spelling of it, a symlink or a hard link to it; in folder
  mode a dataset or the fleet table that is an input, or an output "folder" that is an input file) is refused before
  any work: exit 2, one line, the input's bytes unchanged.
- An output that cannot be written (a path under /proc or /sys, a parent that is a regular file, a missing parent;
  a write that fails half-way) is exit 2 and one line naming the path and the system's reason, with no traceback and
  no partial or temporary file left.
- Several inputs to a file path (``-o two.parquet``) are refused instead of becoming a folder of that name; an
  existing output that is not ours is refused unless ``--force``; output names in folder mode depend on each input's
  own path and folder, never on the other inputs of the run.

The tests run as root, whom file modes do not stop (``chmod 555`` folders are written to all the same), so
"unwritable" is what really fails for root: /proc (no new files: ENOENT), /sys (EACCES, EPERM for folders), a path
whose parent is a regular file (ENOTDIR). ``chattr +i`` needs a file system that supports it (tmpfs and overlayfs
here do not), so it is not used. Every test checks that the inputs are byte for byte what they were and that the
output folder holds nothing it should not (:func:`snapshot`).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys

import pandas as pd
import pyarrow.parquet as pq
import pytest

from logtools.cli import main
from logtools.dataset import METADATA_KEY, read_parquet
from tests.logpaths import REPO, small_log

ENV = dict(os.environ, PYTHONPATH=str(REPO))
LOG = "amc_backend_log_80k.bin"          # the smallest real DataFlash log of the repository: ingest takes < 1 s
LOG2 = "pymavlink_test.BIN"


def alias(target, out, how: str):
    """Make ``out`` another name of ``target`` as ``how`` says (symlink or hard link; "same"/"spelled": nothing)."""
    if how == "symlink":
        out.symlink_to(target)
    elif how == "hardlink":
        os.link(target, out)
    return out


def snapshot(folder) -> dict[str, str]:
    """``{relative path: sha256}`` of every file under ``folder`` (symlinks as ``-> target``)."""
    out = {}
    for root, dirs, files in os.walk(folder):
        for f in files + [d for d in dirs if os.path.islink(os.path.join(root, d))]:
            p = os.path.join(root, f)
            rel = os.path.relpath(p, folder)
            if os.path.islink(p):
                out[rel] = "-> " + os.readlink(p)
            else:
                with open(p, "rb") as fh:
                    out[rel] = hashlib.sha256(fh.read()).hexdigest()
    return out


def one_error_line(capsys) -> str:
    cap = capsys.readouterr()
    lines = cap.err.strip().splitlines()
    assert len(lines) == 1, cap.err
    assert lines[0].startswith("logtools: ") and "Traceback" not in cap.err
    return lines[0]


def run(*args):
    """The real console entry point in a subprocess: the exit code and stderr a user sees."""
    return subprocess.run([sys.executable, "-m", "logtools.cli", *map(str, args)], capture_output=True, text=True,
                          env=ENV, timeout=120)


@pytest.fixture
def logs(tmp_path):
    d = tmp_path / "logs"
    d.mkdir()
    shutil.copy(small_log(LOG), d / "a.bin")
    shutil.copy(small_log(LOG2), d / "b.bin")
    return d


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """A canonical dataset written by ``logtools ingest`` (ours)."""
    p = tmp_path_factory.mktemp("ds") / "a.parquet"
    assert main(["ingest", str(small_log(LOG)), "-o", str(p), "-q"]) == 0
    return p


# ------------------------------------------------------------------------------------- 1. an output is an input
@pytest.mark.parametrize("how", ["same", "spelled", "symlink", "hardlink"])
def test_ingest_onto_its_own_input_is_refused(logs, capsys, how):
    log = logs / "a.bin"
    out = {"same": log, "spelled": logs / ".." / "logs" / "." / "a.bin", "symlink": logs / "link.parquet",
           "hardlink": logs / "hard.parquet"}[how]
    alias(log, out, how)
    before = snapshot(logs)
    assert main(["ingest", str(log), "-o", str(out)]) == 2
    line = one_error_line(capsys)
    assert line == f"logtools: {out}: is the input log {log} (refusing to write over it)"
    assert snapshot(logs) == before                  # the log, and the link to it, untouched; nothing added


def test_ingest_onto_its_input_as_a_user_runs_it(logs):
    log = logs / "a.bin"
    before = snapshot(logs)
    res = run("ingest", log, "-o", log)
    assert res.returncode == 2
    assert res.stderr.strip().splitlines() == [f"logtools: {log}: is the input log {log} (refusing to write over it)"]
    assert res.stdout == "" and snapshot(logs) == before


def test_folder_mode_never_writes_over_an_input(logs, tmp_path, capsys):
    a, b = logs / "a.bin", logs / "b.bin"
    before = snapshot(logs)
    # the output "folder" is one of the inputs
    assert main(["ingest", str(a), str(b), "-o", str(a)]) == 2
    assert one_error_line(capsys) == f"logtools: {a}: is the input log {a} (refusing to write over it)"
    # a dataset path is a symlink to an input, the fleet table a hard link to one
    out = tmp_path / "out"
    out.mkdir()
    (out / "a.parquet").symlink_to(b)
    assert main(["ingest", str(a), str(b), "-o", str(out)]) == 2
    assert one_error_line(capsys) == f"logtools: {out / 'a.parquet'}: is the input log {b} (refusing to write over it)"
    (out / "a.parquet").unlink()
    os.link(a, out / "fleet.parquet")
    assert main(["ingest", str(a), str(b), "-o", str(out)]) == 2
    assert one_error_line(capsys).startswith(f"logtools: {out / 'fleet.parquet'}: is the input log ")
    assert snapshot(logs) == before and sorted(os.listdir(out)) == ["fleet.parquet"]
    assert snapshot(out)["fleet.parquet"] == before["a.bin"]


def test_folder_mode_into_the_input_folder_writes_beside_the_logs(logs, capsys):
    """``-o`` the input folder itself is allowed: the datasets are .parquet files beside the logs, never a log."""
    before = snapshot(logs)
    assert main(["ingest", str(logs), "-o", str(logs), "-q"]) == 0
    after = snapshot(logs)
    assert {k: after[k] for k in before} == before
    assert sorted(after) == ["a.bin", "a.parquet", "b.bin", "b.parquet", "fleet.parquet"]
    assert main(["ingest", str(logs), "-o", str(logs), "-q"]) == 0          # a re-run keeps them
    assert snapshot(logs) == after


@pytest.mark.parametrize("how", ["same", "symlink", "hardlink"])
def test_identify_onto_its_own_dataset_is_refused(dataset, tmp_path, capsys, how):
    ds = tmp_path / "ds.parquet"
    shutil.copy(dataset, ds)
    out = {"same": ds, "symlink": tmp_path / "p.json", "hardlink": tmp_path / "p.json"}[how]
    alias(ds, out, how)
    before = snapshot(tmp_path)
    assert main(["identify", str(ds), "-o", str(out)]) == 2
    assert one_error_line(capsys) == f"logtools: {out}: is the input dataset {ds} (refusing to write over it)"
    assert snapshot(tmp_path) == before


def test_identify_folder_table_onto_an_input_is_refused(dataset, tmp_path, capsys):
    d = tmp_path / "ds"
    d.mkdir()
    shutil.copy(dataset, d / "identify.parquet")   # a dataset given by name that is where the table would go
    shutil.copy(dataset, d / "b.parquet")
    before = snapshot(d)
    assert main(["identify", str(d / "identify.parquet"), str(d / "b.parquet"), "-o", str(d)]) == 2
    assert one_error_line(capsys).startswith(f"logtools: {d / 'identify.parquet'}: is the input dataset ")
    assert snapshot(d) == before


def test_report_folder_that_holds_its_dataset_is_refused(dataset, tmp_path, capsys):
    """A report folder is replaced whole: one holding the dataset (an earlier report written beside it) would
    take the dataset with it."""
    d = tmp_path / "flight"
    d.mkdir()
    shutil.copy(dataset, d / "a.parquet")
    (d / "report.html").write_text("<html>an earlier report</html>")
    (tmp_path / "alias").symlink_to(d)
    before = snapshot(tmp_path)
    for out in (d, tmp_path / "alias", d / "a.parquet"):
        assert main(["report", str(d / "a.parquet"), "-o", str(out), "-q"]) == 2
        assert one_error_line(capsys) == (f"logtools: {out}: holds the input {d / 'a.parquet'} "
                                          "(the report folder is replaced whole; choose another)")
    assert snapshot(tmp_path) == before


# ------------------------------------------------------------------------------------- 5. unwritable outputs
@pytest.mark.parametrize("where, reason", [("/proc/x.parquet", "No such file or directory"),
                                           ("/sys/x.parquet", "Permission denied")])
def test_ingest_to_a_place_that_takes_no_files(logs, capsys, where, reason):
    before = snapshot(logs)
    assert main(["ingest", str(logs / "a.bin"), "-o", where]) == 2
    assert one_error_line(capsys) == f"logtools: {where}: cannot write here: {reason}"
    assert snapshot(logs) == before and not os.path.exists(where)


def test_unwritable_output_as_a_user_runs_it(logs):
    before = snapshot(logs)
    res = run("ingest", logs / "a.bin", "-o", "/proc/x.parquet")
    assert res.returncode == 2 and res.stdout == ""
    assert res.stderr.strip().splitlines() == ["logtools: /proc/x.parquet: cannot write here: No such file or directory"]
    assert snapshot(logs) == before


def test_ingest_under_a_file_or_a_missing_folder(logs, tmp_path, capsys):
    notes = tmp_path / "notes.txt"
    notes.write_text("a file, not a folder")
    before = snapshot(tmp_path)
    assert main(["ingest", str(logs / "a.bin"), "-o", str(notes / "x.parquet")]) == 2
    assert one_error_line(capsys) == f"logtools: {notes / 'x.parquet'}: output folder {notes} is not a folder"
    assert main(["ingest", str(logs / "a.bin"), "-o", str(tmp_path / "missing" / "x.parquet")]) == 2
    assert one_error_line(capsys) == f"logtools: {tmp_path / 'missing' / 'x.parquet'}: output folder does not exist"
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize("where, reason", [("/proc/out", "cannot create the output folder: No such file or directory"),
                                           ("/sys/out", "cannot create the output folder: Operation not permitted"),
                                           ("/sys", "cannot write in the output folder: Permission denied"),
                                           ("NOTES/out", "cannot create the output folder: Not a directory")])
def test_folder_mode_to_a_place_that_takes_no_files(logs, tmp_path, capsys, where, reason):
    notes = tmp_path / "notes.txt"
    notes.write_text("a file, not a folder")
    where = where.replace("NOTES", str(notes))
    before = snapshot(tmp_path)
    assert main(["ingest", str(logs), "-o", where]) == 2
    assert one_error_line(capsys) == f"logtools: {where}: {reason}"
    assert snapshot(tmp_path) == before


def test_identify_and_report_to_a_place_that_takes_no_files(dataset, tmp_path, capsys):
    ds = tmp_path / "a.parquet"
    shutil.copy(dataset, ds)
    before = snapshot(tmp_path)
    assert main(["identify", str(ds), "-o", "/proc/p.json"]) == 2
    assert one_error_line(capsys) == "logtools: /proc/p.json: cannot write here: No such file or directory"
    assert main(["report", str(ds), "-o", "/sys/rep", "-q"]) == 2
    assert one_error_line(capsys) == "logtools: /sys/rep: cannot write here: Permission denied"
    assert snapshot(tmp_path) == before


def test_a_write_that_fails_half_way_leaves_nothing(logs, tmp_path, capsys, monkeypatch):
    """The disk fills while the dataset is written: one line with the system's reason, no temporary file left."""
    import errno

    def full(table, where, **kw):
        with open(where, "wb") as f:
            f.write(b"PAR1 half")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(pq, "write_table", full)
    out = tmp_path / "out"
    out.mkdir()
    before = snapshot(logs)
    assert main(["ingest", str(logs / "a.bin"), "-o", str(out / "a.parquet"), "-q"]) == 2
    err = capsys.readouterr().err.strip().splitlines()             # the log's warnings came first (work was done)
    assert [e for e in err if ": warning: " not in e] == \
        [f"logtools: {out / 'a.parquet'}: cannot write: No space left on device"]
    assert os.listdir(out) == [] and snapshot(logs) == before


# ------------------------------------------------------------------------------------- 8. several inputs, names, foreign files
def test_several_inputs_to_a_file_path_are_refused(logs, tmp_path, capsys):
    before = snapshot(tmp_path)
    two = tmp_path / "two.parquet"
    assert main(["ingest", str(logs / "a.bin"), str(logs / "b.bin"), "-o", str(two)]) == 2
    assert one_error_line(capsys) == f"logtools: {two}: 2 inputs need an output folder, not a .parquet file"
    assert main(["ingest", str(logs), "-o", str(two)]) == 2
    assert one_error_line(capsys) == f"logtools: {two}: 2 inputs need an output folder, not a .parquet file"
    assert snapshot(tmp_path) == before and not two.exists()
    # an existing file as the output folder of several inputs
    notes = tmp_path / "notes"
    notes.write_text("mine")
    assert main(["ingest", str(logs / "a.bin"), str(logs / "b.bin"), "-o", str(notes)]) == 2
    assert one_error_line(capsys) == (f"logtools: {notes}: exists and is not a folder; several inputs need an "
                                      "output folder")
    assert notes.read_text() == "mine"
    # a folder that happens to be named like a file is a folder: used as one
    named = tmp_path / "named.parquet"
    named.mkdir()
    assert main(["ingest", str(logs / "a.bin"), str(logs / "b.bin"), "-o", str(named), "-q"]) == 0
    assert sorted(os.listdir(named)) == ["a.parquet", "b.parquet", "fleet.parquet"]


def test_several_datasets_to_a_json_path_are_refused(dataset, tmp_path, capsys):
    d = tmp_path / "ds"
    d.mkdir()
    shutil.copy(dataset, d / "a.parquet")
    shutil.copy(dataset, d / "b.parquet")
    before = snapshot(tmp_path)
    assert main(["identify", str(d / "a.parquet"), str(d / "b.parquet"), "-o", str(tmp_path / "p.json")]) == 2
    assert one_error_line(capsys) == f"logtools: {tmp_path / 'p.json'}: 2 inputs need an output folder, not a .json file"
    assert snapshot(tmp_path) == before


def test_output_names_depend_on_each_inputs_own_path(tmp_path, capsys):
    """Before: ``a/x.bin`` was ``x.parquet`` alone and ``x.bin.parquet`` once ``a/x.tlog`` was given with it, so
    the same log's dataset changed name with the company it was run in. Now a log keeps its own suffix exactly when
    its own folder holds another log of the same stem, whatever the run was given, in whatever order."""
    a = tmp_path / "a"
    a.mkdir()
    shutil.copy(small_log(LOG), a / "x.bin")
    shutil.copy(small_log(LOG2), a / "y.bin")
    shutil.copy(small_log("uavlogviewer_vtol.tlog"), a / "x.tlog")
    before = snapshot(a)
    runs = {"alone": [a / "x.bin"], "with_y": [a / "x.bin", a / "y.bin"], "folder": [a],
            "reversed": [a / "y.bin", a / "x.tlog", a / "x.bin"]}
    names = {}
    for k, inputs in runs.items():
        out = tmp_path / f"o_{k}"
        out.mkdir()
        assert main(["ingest", *map(str, inputs), "-o", str(out), "-q"]) == 0, capsys.readouterr().err
        names[k] = sorted(os.listdir(out))
    assert names["alone"] == ["fleet.parquet", "x.bin.parquet"]
    assert names["with_y"] == ["fleet.parquet", "x.bin.parquet", "y.parquet"]
    assert names["folder"] == names["reversed"] == ["fleet.parquet", "x.bin.parquet", "x.tlog.parquet", "y.parquet"]
    assert snapshot(a) == before


def test_an_existing_output_that_is_not_ours_is_refused_unless_forced(logs, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    foreign = {"notes.parquet": None, "plain.parquet": None}
    (out / "notes.parquet").write_text("someone's notes")
    pd.DataFrame({"a": [1.0, 2.0]}).to_parquet(out / "plain.parquet")     # Parquet, but not a hybrid-uav dataset
    for name in foreign:
        foreign[name] = snapshot(out)[name]
    before = snapshot(logs)
    for name in foreign:
        target = out / name
        assert main(["ingest", str(logs / "a.bin"), "-o", str(target), "-q"]) == 2
        assert one_error_line(capsys) == (f"logtools: {target}: exists and was not written by logtools (remove it, "
                                          "or give --force to replace it)")
    assert snapshot(out) == foreign
    # with --force: replaced by a dataset; and an output of ours is replaced without it, as always
    assert main(["ingest", str(logs / "a.bin"), "-o", str(out / "plain.parquet"), "-q", "--force"]) == 0
    assert main(["ingest", str(logs / "b.bin"), "-o", str(out / "plain.parquet"), "-q"]) == 0
    assert read_parquet(str(out / "plain.parquet"))[1]["source_file"].endswith("b.bin")
    assert sorted(os.listdir(out)) == ["notes.parquet", "plain.parquet"]
    assert snapshot(logs) == before


def test_folder_mode_refuses_foreign_files_before_any_work(logs, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "b.parquet").write_text("not a dataset")
    before = snapshot(logs)
    assert main(["ingest", str(logs), "-o", str(out), "-q"]) == 2
    assert one_error_line(capsys) == (f"logtools: {out / 'b.parquet'}: exists and was not written by logtools "
                                      "(remove it, or give --force to replace it)")
    assert sorted(os.listdir(out)) == ["b.parquet"]                        # no a.parquet, no table: no work done
    (out / "fleet.parquet").write_text("not a fleet table")
    (out / "b.parquet").unlink()
    assert main(["ingest", str(logs), "-o", str(out), "-q"]) == 2
    assert one_error_line(capsys).startswith(f"logtools: {out / 'fleet.parquet'}: exists and was not written by")
    assert sorted(os.listdir(out)) == ["fleet.parquet"]
    assert main(["ingest", str(logs), "-o", str(out), "-q", "--force"]) == 0
    assert sorted(os.listdir(out)) == ["a.parquet", "b.parquet", "fleet.parquet"]
    md = json.loads(pq.read_schema(out / "a.parquet").metadata[METADATA_KEY])
    assert md["source_sha256"]
    mtimes = {f: os.stat(out / f).st_mtime_ns for f in os.listdir(out)}
    assert main(["ingest", str(logs), "-o", str(out), "-q"]) == 0           # ours: kept (resumable) without --force
    assert {f: os.stat(out / f).st_mtime_ns for f in ("a.parquet", "b.parquet")} == \
        {f: mtimes[f] for f in ("a.parquet", "b.parquet")}
    assert snapshot(logs) == before


def test_identify_refuses_a_foreign_params_file(dataset, tmp_path, capsys):
    ds = tmp_path / "a.parquet"
    shutil.copy(dataset, ds)
    p = tmp_path / "params.json"
    p.write_text(json.dumps({"my": "settings"}))
    before = snapshot(tmp_path)
    assert main(["identify", str(ds), "-o", str(p)]) == 2
    assert one_error_line(capsys) == (f"logtools: {p}: exists and was not written by logtools (remove it, or give "
                                      "--force to replace it)")
    assert snapshot(tmp_path) == before
