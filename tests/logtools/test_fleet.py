"""Folders of logs on Dask (logtools.fleet, infra.cluster): the fleet table's figures against a known truth, the
same bytes in every output whether run in this process, on ``--workers 1``, ``--workers 2`` or an external
``dask scheduler`` + ``dask worker`` started here; re-runs that keep what is done; a killed run that leaves no
half-written output and no worker behind; worker deaths and reader bugs retried once, then reported; bad logs
named, the rest done, exit 2.

Every process started here binds 127.0.0.1, has a wall-clock bound and is ended by its pid.
"""

from __future__ import annotations

import filecmp
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pyarrow.parquet as pq
import pytest

from logtools import fleet
from logtools.cli import main
from tests.logpaths import REPO, small_log
from tests.logtools.hybrid_logs import write_richenpower

PY = sys.executable
GOOD = ("spark404_log.bin", "uavlogviewer_vtol.tlog", "pyulog_sample_px4_events.ulg", "amc_backend_log_80k.bin")


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    """Two vehicles' folders (each with its own 00000001.BIN, as ArduPilot names them), a hybrid log with a known
    truth, and three bad files: a foreign file, a truncated log, an empty one."""
    root = tmp_path_factory.mktemp("fleet") / "logs"
    (root / "vehicle_a").mkdir(parents=True)
    (root / "vehicle_b").mkdir()
    shutil.copy(small_log(GOOD[0]), root / "vehicle_a" / "00000001.BIN")
    shutil.copy(small_log(GOOD[3]), root / "vehicle_b" / "00000001.BIN")
    shutil.copy(small_log(GOOD[1]), root / "vehicle_b" / "flight.tlog")
    shutil.copy(small_log(GOOD[2]), root / "px4.ulg")
    truth = write_richenpower(str(root / "vehicle_a" / "hybrid.bin"), seed=3, duration_s=120.0)
    (root / "vehicle_a" / "notes.tlog").write_text("pilot notes, not a log\n")
    (root / "vehicle_b" / "cut.bin").write_bytes(small_log("beast_sample.bin").read_bytes()[:3000])
    (root / "empty.ulg").write_bytes(b"")
    (root / "readme.txt").write_text("not a log suffix: ignored")
    return root, truth


BAD = {"vehicle_a/notes.tlog", "vehicle_b/cut.bin", "empty.ulg"}


def _table(path) -> list[dict]:
    return pq.read_table(path).to_pylist()


def _outputs(out) -> list[str]:
    return sorted(os.path.relpath(os.path.join(r, f), out) for r, _, fs in os.walk(out) for f in fs)


def test_a_folder_becomes_datasets_and_a_fleet_table(logs, tmp_path, capsys):
    root, truth = logs
    out = tmp_path / "out"
    assert main(["ingest", str(root), "-o", str(out), "-q"]) == 2          # three bad files: exit 2 at the end
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(line.startswith("logtools: ") for line in err), err
    for bad in BAD:                                  # each named by its real path, with its reason
        assert sum(str(root / bad) + ": " in line for line in err) == 1, (bad, err)
    assert _outputs(out) == ["fleet.parquet", "px4.parquet", "vehicle_a/00000001.parquet", "vehicle_a/hybrid.parquet",
                             "vehicle_b/00000001.parquet", "vehicle_b/flight.parquet"]
    rows = {r["file"]: r for r in _table(out / "fleet.parquet")}
    assert list(rows) == sorted(rows)                # sorted by file
    assert [c for c, *_ in fleet.FLEET_COLUMNS] == pq.read_schema(out / "fleet.parquet").names
    assert {f for f, r in rows.items() if r["status"] == "error"} == BAD
    for f in BAD:
        assert rows[f]["output"] is None and rows[f]["error"]
    assert rows["empty.ulg"]["size_bytes"] == 0
    # every good log's dataset is the one a single `logtools ingest LOG -o X` writes (same data, same columns)
    for f, r in rows.items():
        if r["status"] != "ok":
            continue
        single = tmp_path / "single.parquet"
        assert main(["ingest", str(root / f), "-o", str(single), "-q"]) == 0
        a, b = pq.read_table(out / r["output"]), pq.read_table(single)
        assert a.drop_columns([]).to_pandas().equals(b.to_pandas()), f
        md = json.loads(a.schema.metadata[b"hybrid_uav"])
        assert md["source_sha256"] == r["sha256"] and md["fleet"]["rows"] == a.num_rows == r["rows"]
    # the hybrid log's figures against the truth it was written from (10 Hz; the grid drops the first sample,
    # 0.1 s of 120 s, so 0.3 % is the tolerance)
    h = rows["vehicle_a/hybrid.bin"]
    e_batt = np.sum(truth["batt_voltage_v"] * truth["batt_current_a"]) * 0.1 / 3600
    e_gen = np.sum(truth["gen_voltage_v"] * truth["gen_current_a"]) * 0.1 / 3600
    path = np.sum(np.hypot(np.diff(truth["x_m"]), np.diff(truth["y_m"])))
    assert h["batt_energy_out_wh"] == pytest.approx(e_batt, rel=3e-3) and h["batt_energy_in_wh"] == 0.0
    assert h["gen_energy_wh"] == pytest.approx(e_gen, rel=3e-3)
    assert h["distance_m"] == pytest.approx(path, rel=3e-3)
    assert h["fuel_used_tank_frac"] == pytest.approx(truth["fuel_frac"][0] - truth["fuel_frac"][-1], abs=5e-4)
    assert h["fuel_used_l"] is None                  # the log gives the tank only as a fraction: no litres
    assert h["duration_s"] == pytest.approx(119.8, abs=0.11) and h["vehicle"] == "ArduCopter"
    assert {"gen_power_w", "gen_rpm", "batt_power_w", "fuel_frac"} <= set(h["channels"])
    assert any("fx_n/fy_n" in w for w in h["warnings"])
    # a log without a generator has no generator figures (null, not zero)
    assert rows["vehicle_a/00000001.BIN"]["gen_energy_wh"] is None


def test_same_bytes_in_process_on_1_and_2_workers_and_an_external_cluster(logs, tmp_path, external_cluster):
    root, _ = logs
    runs = {"inproc": [], "w1": ["--workers", "1"], "w2": ["--workers", "2"], "ext": ["--scheduler", external_cluster]}
    for name, opts in runs.items():
        assert main(["ingest", str(root), "-o", str(tmp_path / name), "-q", *opts]) == 2, name
    ref = _outputs(tmp_path / "inproc")
    assert len(ref) == 6
    for name in runs:
        assert _outputs(tmp_path / name) == ref, name
        for f in ref:                                # bit for bit: data, metadata, the fleet table
            assert filecmp.cmp(tmp_path / "inproc" / f, tmp_path / name / f, shallow=False), (name, f)


def test_a_rerun_keeps_what_is_done_and_redoes_what_changed(logs, tmp_path, capsys):
    root, _ = logs
    src = tmp_path / "logs"
    shutil.copytree(root, src)
    out = tmp_path / "out"
    assert main(["ingest", str(src), "-o", str(out), "--workers", "2"]) == 2
    first = capsys.readouterr().out
    assert "5 ok (0 kept from an earlier run), 3 bad input" in first, first
    mtimes = {f: os.stat(out / f).st_mtime_ns for f in _outputs(out) if f != "fleet.parquet"}
    table = (out / "fleet.parquet").read_bytes()
    assert main(["ingest", str(src), "-o", str(out), "--workers", "2"]) == 2
    again = capsys.readouterr().out
    assert "5 ok (5 kept from an earlier run), 3 bad input" in again, again
    assert {f: os.stat(out / f).st_mtime_ns for f in mtimes} == mtimes      # nothing rewritten
    assert (out / "fleet.parquet").read_bytes() == table                    # the same table
    # one log changes (a new download of it): only that one is redone
    with open(src / "vehicle_b" / "flight.tlog", "ab") as f:
        f.write(b"\x00" * 16)
    assert main(["ingest", str(src), "-o", str(out), "-q"]) == 2
    changed = [f for f in mtimes if os.stat(out / f).st_mtime_ns != mtimes[f]]
    assert changed == ["vehicle_b/flight.parquet"]
    rows = {r["file"]: r for r in _table(out / "fleet.parquet")}
    assert rows["vehicle_b/flight.tlog"]["size_bytes"] == os.path.getsize(src / "vehicle_b" / "flight.tlog")
    # other options (another grid rate) are another result: everything is redone
    assert main(["ingest", str(src), "-o", str(out), "-q", "--rate", "5"]) == 2
    assert all(os.stat(out / f).st_mtime_ns != mtimes[f] for f in mtimes if f != "vehicle_b/flight.parquet")
    assert {r["rate_hz"] for r in _table(out / "fleet.parquet")} == {5.0}


def _wait_for_outputs(out, n: int, timeout_s: float = 60.0) -> None:
    """Until ``n`` datasets stand under their own names in ``out`` (a run in progress); fail after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if out.exists() and len([f for f in os.listdir(out) if f.endswith(".parquet") and not f.startswith(".")]) >= n:
            return
        time.sleep(0.01)
    pytest.fail(f"no {n} outputs within {timeout_s:g} s")


def test_a_killed_run_leaves_no_half_written_file_and_no_worker(tmp_path):
    """SIGKILL to ``logtools ingest --workers 2`` while it works through 40 logs: every output present is complete
    (it equals a clean run's file), no worker outlives it, and the next run removes its temporaries, does the rest
    and ends with the clean run's table."""
    import psutil

    src = tmp_path / "logs"
    src.mkdir()
    for k in range(40):
        shutil.copy(small_log("uavlogviewer_vtol.tlog" if k % 2 else "spark404_log.bin"),
                    src / f"{k:08d}.{'tlog' if k % 2 else 'BIN'}")
    clean = tmp_path / "clean"
    assert main(["ingest", str(src), "-o", str(clean), "-q"]) == 0
    out = tmp_path / "out"
    proc = subprocess.Popen([PY, "-m", "logtools.cli", "ingest", str(src), "-o", str(out), "--workers", "2", "-q"],
                            cwd=REPO, env=dict(os.environ), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    children = []
    try:
        _wait_for_outputs(out, 3)                    # kill once the first outputs are in place
        children = psutil.Process(proc.pid).children(recursive=True)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    gone, alive = psutil.wait_procs(children, timeout=10)
    for c in alive:
        c.kill()
    assert children and not alive, f"workers left running: {[c.pid for c in alive]}"
    done = [f for f in os.listdir(out) if f.endswith(".parquet") and not f.startswith(".")]
    assert "fleet.parquet" not in done and 3 <= len(done) < 40
    for f in done:                                   # whatever is there under an output name is complete
        assert filecmp.cmp(out / f, clean / f, shallow=False), f
    assert main(["ingest", str(src), "-o", str(out), "-q"]) == 0
    assert [f for f in os.listdir(out) if f.startswith(".")] == []          # the killed run's temporaries removed
    assert _outputs(out) == _outputs(clean)
    for f in _outputs(clean):
        assert filecmp.cmp(out / f, clean / f, shallow=False), f


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP])
def test_a_stop_signal_ends_a_folder_run_cleanly(tmp_path, sig):
    """SIGTERM/SIGHUP to ``logtools ingest --workers 2`` mid-run (issue 14): one line, exit 128 + N, no worker left,
    every output present complete (equal to a clean run's), and the next run finishes the job."""
    import psutil

    src = tmp_path / "logs"
    src.mkdir()
    for k in range(30):
        shutil.copy(small_log("spark404_log.bin"), src / f"{k:08d}.BIN")
    clean = tmp_path / "clean"
    assert main(["ingest", str(src), "-o", str(clean), "-q"]) == 0
    out = tmp_path / "out"
    proc = subprocess.Popen([PY, "-m", "logtools.cli", "ingest", str(src), "-o", str(out), "--workers", "2", "-q"],
                            cwd=REPO, env=dict(os.environ), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True)
    try:
        _wait_for_outputs(out, 3)
        children = psutil.Process(proc.pid).children(recursive=True)
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    assert proc.returncode == 128 + sig, err
    assert err.strip().splitlines()[-1] == f"logtools: stopped by {signal.Signals(sig).name}", err
    assert "Traceback" not in err
    gone, alive = psutil.wait_procs(children, timeout=10)
    for c in alive:
        c.kill()
    assert not alive, "workers left running"
    for f in [f for f in os.listdir(out) if f.endswith(".parquet") and not f.startswith(".")]:
        assert filecmp.cmp(out / f, clean / f, shallow=False), f
    assert main(["ingest", str(src), "-o", str(out), "-q"]) == 0
    assert _outputs(out) == _outputs(clean)


def test_a_reader_bug_is_retried_once_then_reported_and_the_rest_goes_on(logs, tmp_path, monkeypatch, capsys):
    import logtools.pipeline

    root, _ = logs
    calls = []
    real = logtools.pipeline.ingest_with_metadata

    def buggy(path, *a, **kw):
        if path.endswith("flight.tlog"):
            calls.append(path)
            raise IndexError("index 7 is out of bounds")
        return real(path, *a, **kw)

    monkeypatch.setattr(logtools.pipeline, "ingest_with_metadata", buggy)
    out = tmp_path / "out"
    assert main(["ingest", str(root), "-o", str(out), "-q"]) == 2
    assert len(calls) == 2                           # tried, retried once, then reported
    err = capsys.readouterr().err
    assert f"{root / 'vehicle_b' / 'flight.tlog'}: IndexError: index 7 is out of bounds" in err
    rows = {r["file"]: r for r in _table(out / "fleet.parquet")}
    assert rows["vehicle_b/flight.tlog"]["status"] == "failed" and rows["vehicle_b/flight.tlog"]["output"] is None
    assert sum(r["status"] == "ok" for r in rows.values()) == 4          # the other good logs


def test_worker_deaths_are_retried_once_and_one_job_runs_per_worker(tmp_path):
    """Real worker processes killed by their job (os._exit): a job that kills its worker once succeeds on the
    retry; one that always does is reported after two deaths; the others are unharmed; no worker ever runs two jobs
    at once (one log in memory per worker)."""
    from infra.cluster import Cluster, JobFailure
    from tests.logtools import fleet_jobs

    got = {}
    with Cluster(workers=2) as c:
        # one at a time here; two workers dying at once: test_two_workers_killed_in_the_same_instant_lose_no_job
        for k in range(2):
            stats = c.map(fleet_jobs.die_once, [(f"once{k}", (str(tmp_path), f"once{k}"))], got.__setitem__)
            assert stats.done == 1 and stats.retried == 1 and got[f"once{k}"] == f"once{k}"
        got.clear()
        jobs = [("always", ("always",))] + [(f"b{k}", (f"b{k}", 0.05)) for k in range(12)]
        stats = c.map(fleet_jobs.die_or_busy, jobs, got.__setitem__)
        assert isinstance(got["always"], JobFailure) and got["always"].attempts == 2
        assert "worker process died" in got["always"].error
        assert stats.failed == 1 and stats.done == 12
        spans: dict[int, list] = {}
        for k in range(12):
            pid, t0, t1 = got[f"b{k}"]
            spans.setdefault(pid, []).append((t0, t1))
        for pid, s in spans.items():
            s.sort()
            assert all(a[1] <= b[0] for a, b in zip(s, s[1:])), f"worker {pid} ran two jobs at once"
        got.clear()
        stats = c.map(fleet_jobs.raise_always, [("r", ("r",))], got.__setitem__)
        assert got["r"].error == "RuntimeError: reader bug on r" and stats.retried == 1


#: Two deaths this close: the first job's retry reaches the scheduler while the second worker, still taken for alive
#: (and busy), is the only one there, so the retry is queued on it and dies with it.
GAP_S = 0.1


def test_two_workers_killed_in_the_same_instant_lose_no_job(tmp_path):
    """Both workers SIGKILLed back to back while each holds a job: the retries wait until the scheduler has live
    workers again (the nanny restarts them), so neither retry goes to a worker that is already dead, and both jobs
    are done (issue 14, item 5). Repeated 3 times: the race this closes was one in a few."""
    import threading

    from infra.cluster import Cluster
    from tests.logtools import fleet_jobs

    with Cluster(workers=2) as c:
        for rep in range(3):
            d = tmp_path / f"rep{rep}"
            d.mkdir()
            keys = [f"a{rep}", f"b{rep}"]

            def kill_both():
                deadline = time.monotonic() + 60
                while time.monotonic() < deadline and not all((d / k).exists() for k in keys):
                    time.sleep(0.01)
                pids = [int((d / k).read_text()) for k in keys]
                os.kill(pids[0], signal.SIGKILL)
                time.sleep(GAP_S)                         # what "the same instant" is to a power cut or an OOM kill
                os.kill(pids[1], signal.SIGKILL)

            killer = threading.Thread(target=kill_both, daemon=True)
            killer.start()
            got = {}
            stats = c.map(fleet_jobs.hold_first_time, [(k, (str(d), k)) for k in keys], got.__setitem__)
            killer.join(10)
            assert stats.workers == 2, "each round starts with the cluster whole (Cluster.map revives it)"
            assert stats.failed == 0 and stats.done == 2 and stats.retried == 2, (rep, got)
            assert sorted(got) == keys and all(got[k][0] == k for k in keys)


def test_bad_options_and_empty_folders(tmp_path, capsys):
    (tmp_path / "none").mkdir()
    assert main(["ingest", str(tmp_path / "none"), "-o", str(tmp_path / "o")]) == 2
    assert "no .bin, .tlog or .ulg files" in capsys.readouterr().err
    assert main(["ingest", str(small_log(GOOD[0])), str(small_log(GOOD[1])), "-o", str(tmp_path / "o"),
                 "--workers", "0"]) == 2
    assert "--workers must be at least 1" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:              # argparse: not both
        main(["ingest", str(tmp_path), "-o", str(tmp_path / "o"), "--workers", "1", "--scheduler", "tcp://x:1"])
    assert e.value.code == 2
    # the same file name from two places would overwrite: refused before any work
    (tmp_path / "a").mkdir()
    shutil.copy(small_log(GOOD[0]), tmp_path / "a" / "x.bin")
    shutil.copy(small_log(GOOD[0]), tmp_path / "x.bin")
    capsys.readouterr()
    assert main(["ingest", str(tmp_path / "a" / "x.bin"), str(tmp_path / "x.bin"), "-o", str(tmp_path / "o2")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "same x.bin.parquet as" in err[0]
    assert not (tmp_path / "o2").exists()
    # same stem, two formats: both kept, each under its own suffix
    shutil.copy(small_log(GOOD[1]), tmp_path / "a" / "x.tlog")
    assert main(["ingest", str(tmp_path / "a"), "-o", str(tmp_path / "o3"), "-q"]) == 0
    assert _outputs(tmp_path / "o3") == ["fleet.parquet", "x.bin.parquet", "x.tlog.parquet"]


def test_no_dashboard_unless_asked_and_then_on_127_0_0_1():
    """``--dask-dashboard HOST:PORT`` serves the local cluster's dashboard there (Dask's own page asks for bokeh when
    it is not installed, as here); without it nothing listens there."""
    import socket
    import urllib.request

    from infra.cluster import Cluster

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()

    def answers() -> bool:
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/health", timeout=5) as r:
                return r.status == 200 and r.read() == b"ok"
        except OSError:
            return False

    with Cluster(workers=1):
        assert not answers()
    with Cluster(workers=1, dashboard=f"127.0.0.1:{port}"):
        assert answers()
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/status", timeout=5) as r:
            page = r.read().decode()
        assert r.status == 200 and ("bokeh" in page or "Dask" in page)


def test_an_unreachable_scheduler_is_one_line_and_exit_2(tmp_path, capsys):
    from tests.net import free_port
    port = free_port()                               # nothing listens there
    code = main(["ingest", str(small_log(GOOD[0])), str(small_log(GOOD[1])), "-o", str(tmp_path / "o"),
                 "--scheduler", f"tcp://127.0.0.1:{port}"])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"logtools: --scheduler tcp://127.0.0.1:{port}: cannot reach it"), err
    assert not (tmp_path / "o" / "fleet.parquet").exists()


def test_progress_plain_lines_off_a_terminal_and_a_bar_on_one():
    import io

    from infra.cluster import Progress

    s = io.StringIO()
    p = Progress(2, "logtools ingest", stream=s)
    p.step("a.bin", "ok")
    p.step("b.bin", "error")
    p.close()
    assert s.getvalue() == "logtools ingest: [1/2] a.bin ok\nlogtools ingest: [2/2] b.bin error\n"

    class Tty(io.StringIO):
        def isatty(self):
            return True

    t = Tty()
    p = Progress(2, "logtools ingest", stream=t)
    p.step("a.bin", "ok")
    p.step("b.bin", "ok")
    p.close()
    assert "\r" in t.getvalue() and "2/2" in t.getvalue() and "[1/2]" not in t.getvalue()


# ------------------------------------------------------------------------------------------------ identify a fleet
@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    """Three simulated hybrid datasets (sitl.model.hybrid, seeded noise; 5 min each), one dataset without the fuel
    and force channels (a PX4 log's), and a file that is not Parquet at all."""
    from logtools.dataset import write_parquet
    from tests.logtools.simdata_hybrid import hybrid_dataset, param_sets

    root = tmp_path_factory.mktemp("datasets")
    (root / "vehicle_a").mkdir()
    p = param_sets()["plant"]
    for k, where in enumerate(("vehicle_a/f1", "vehicle_a/f2", "f3")):
        write_parquet(hybrid_dataset(p, seed=10 + k, duration_s=300.0), {"source_sha256": f"sim{k}"},
                      str(root / f"{where}.parquet"))
    assert main(["ingest", str(small_log(GOOD[2])), "-o", str(root / "px4.parquet"), "-q"]) == 0
    (root / "broken.parquet").write_bytes(b"PAR1 but no more")
    return root


def test_identify_a_folder_same_bytes_in_process_and_on_2_workers_and_resumable(datasets, tmp_path, capsys):
    runs = {"inproc": [], "w2": ["--workers", "2"]}
    for name, opts in runs.items():
        assert main(["identify", str(datasets), "-o", str(tmp_path / name), "-q", *opts]) == 2, name
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 4 and all(("px4.parquet: " in e) or ("broken.parquet: " in e) for e in err), err
    ref = _outputs(tmp_path / "inproc")
    assert ref == ["f3.json", "identify.parquet", "vehicle_a/f1.json", "vehicle_a/f2.json"]
    for f in ref:
        assert filecmp.cmp(tmp_path / "inproc" / f, tmp_path / "w2" / f, shallow=False), f
    rows = {r["file"]: r for r in _table(tmp_path / "w2" / fleet.IDENTIFY_TABLE)}
    px4 = rows["px4.parquet"]              # no mass given at ingest: no force inputs, named as such
    assert px4["status"] == "error" and "no data in the columns fx_n, fy_n" in px4["error"] \
        and "--mass-kg" in px4["error"], px4["error"]
    assert rows["broken.parquet"]["status"] == "error" and "not a Parquet dataset" in rows["broken.parquet"]["error"]
    for f in ("f3.parquet", "vehicle_a/f1.parquet", "vehicle_a/f2.parquet"):
        r = rows[f]
        js = json.loads((tmp_path / "w2" / r["output"]).read_text())
        assert r["status"] == "ok" and r["model"] == "hybrid" and r["samples"] == js["samples"]
        for k, v in js["params"].items():           # the table holds each parameter and its std
            assert r[k] == v["value"] and r[f"{k}_std"] == v["std"]
        assert r["b_x"] > 0 and r["gamma"] > 0
    # a re-run keeps every result (the dataset files, tool and options are unchanged)
    mt = {f: os.stat(tmp_path / "w2" / f).st_mtime_ns for f in ref if f.endswith(".json")}
    assert main(["identify", str(datasets), "-o", str(tmp_path / "w2"), "--workers", "2"]) == 2
    assert "3 ok (3 kept from an earlier run)" in capsys.readouterr().out
    assert {f: os.stat(tmp_path / "w2" / f).st_mtime_ns for f in mt} == mt
