"""Folders of logs: ingest and identify one job per file, on one machine or a Dask cluster, resumable, with a fleet
table.

``logtools ingest DIR... -o OUTDIR`` writes one canonical Parquet per log (the folder tree mirrored under OUTDIR) and
``OUTDIR/fleet.parquet``: one row per log (:data:`FLEET_COLUMNS`), sorted by file, whatever the order the jobs finished
in. ``logtools identify DIR... -o OUTDIR`` writes one params JSON per dataset and ``OUTDIR/identify.parquet``.

Resumable and idempotent: every output carries the sha256 of its source, the tool's version and build (a digest of
the logtools sources) and the options it was made with; a re-run hashes the source and keeps an output whose record
matches (its fleet row is stored in it, so nothing is re-read but the Parquet footer). Outputs are written under a
temporary name and renamed, so a killed run leaves no half-written output; its temporary files are removed by the next
run (only those of processes that no longer exist on this host).

Nothing that is not ours is written over: before any work, every output path is checked (:func:`check_output`): one
that is an input (also through a symlink or a hard link), a folder, or a file we did not write (unless ``force``) is
refused with a LogError, as is an output folder that cannot be created or written in (:func:`prepare_out_dir`).

A job never raises for bad input: it returns a row with ``status`` "error" and the reason. An exception that is not
bad input (a reader bug) or a worker that died is retried once (:mod:`infra.cluster`), then reported as "failed".

Memory: each job holds one log; the client holds one small row per log (about 1 kB: 100 MB at 100 000 logs) and
writes the table in row groups.
"""

from __future__ import annotations

import json
import math
import os
import sys
from typing import Callable

import numpy as np

from infra.errors import LogError
from infra.files import cannot_write_in, file_id, file_ids, remove_stale_temporaries, replacing
from infra.provenance import tool_build as _provenance_build
from logtools.dataset import is_our_dataset, stored_metadata

PLAIN_LOG_SUFFIXES = (".bin", ".tlog", ".ulg")
#: What the readers decompress (logtools.readers.source), as a folder run finds it: ``a.bin.gz``, ``a.tlog.zst`` ...
COMPRESSED_SUFFIXES = (".gz", ".xz", ".zst", ".bz2", ".zip")
LOG_SUFFIXES = PLAIN_LOG_SUFFIXES + tuple(p + c for p in PLAIN_LOG_SUFFIXES for c in COMPRESSED_SUFFIXES)


def stem(name: str) -> str:
    """A file name without its log suffix and compression suffix: ``a.bin.gz`` and ``a.bin`` are both ``a``, so
    their outputs would meet and keep their own suffixes (:func:`output_names`)."""
    root, ext = os.path.splitext(name)
    if ext.lower() in COMPRESSED_SUFFIXES and os.path.splitext(root)[1].lower() in PLAIN_LOG_SUFFIXES:
        root = os.path.splitext(root)[0]
    return root
FLEET_TABLE = "fleet.parquet"
IDENTIFY_TABLE = "identify.parquet"

#: fleet.parquet, in order: (name, pyarrow type name, meaning)
FLEET_COLUMNS = (
    ("file", "string", "the log, relative to the folder given (or as given)"),
    ("output", "string", "its canonical dataset, relative to OUTDIR (null when it failed)"),
    ("status", "string", "ok | error (bad input: reason in error) | failed (crashed twice: reason in error)"),
    ("error", "string", "why it has no output"),
    ("sha256", "string", "of the source file"),
    ("size_bytes", "int64", "source file size"),
    ("format", "string", "dataflash | tlog | ulog"),
    ("vendor", "string", ""), ("vehicle", "string", ""), ("firmware", "string", ""),
    ("start_s", "float64", "first grid time, s since boot"),
    ("duration_s", "float64", "grid span, s"),
    ("rows", "int64", "grid rows"),
    ("distance_m", "float64", "horizontal path length of the EKF position on the grid"),
    ("fuel_used_l", "float64", "fuel used over the log (fuel_used_l counter, else the fall of fuel_l)"),
    ("fuel_used_tank_frac", "float64", "fuel used as a fraction of the tank (the fall of fuel_frac)"),
    ("batt_energy_out_wh", "float64", "energy out of the pack (battery power > 0)"),
    ("batt_energy_in_wh", "float64", "energy into the pack (battery power < 0)"),
    ("gen_energy_wh", "float64", "electrical energy from the generator"),
    ("load_power_mean_w", "float64", ""), ("load_power_peak_w", "float64", ""),
    ("channels", "list<string>", "canonical columns with at least one sample"),
    ("warnings", "list<string>", "what ingest warned about (missing channels, reboots, unit overrides)"),
    ("rate_hz", "float64", "grid rate"),
    ("tool_version", "string", ""),
)


# --------------------------------------------------------------------------------------------- the tool's identity
#: What an output's ``tool_build`` digests: the code that reads logs and the model and mechanisms under it.
TOOL_PACKAGES = ("logtools", "infra", "sitl/model")


def tool_build() -> str:
    """A digest of the sources that make a dataset or an identification (:data:`TOOL_PACKAGES`)."""
    return _provenance_build(*TOOL_PACKAGES)


# --------------------------------------------------------------------------------------------------- the inputs
def discover(paths: list[str], suffixes=LOG_SUFFIXES, exclude=()) -> list[tuple[str, str, str]]:
    """``(label, path, name)`` per input file. A folder stands for the files below it (by suffix, sorted; hidden
    files skipped), labelled and named by their path relative to it, so its tree is mirrored in the output; a file
    is labelled as given and named by its file name."""
    out = []
    for p in paths:
        if os.path.isdir(p):
            for root, dirs, files in os.walk(p):
                dirs.sort()
                dirs[:] = [d for d in dirs if not d.startswith(".")]
                for f in sorted(files):
                    if f.lower().endswith(suffixes) and not f.startswith(".") and f not in exclude:
                        full = os.path.join(root, f)
                        rel = os.path.relpath(full, p)
                        out.append((rel, full, rel))
        else:
            out.append((p, p, os.path.basename(p)))
    return out


def output_names(inputs: list[tuple[str, str, str]], suffix: str, log_suffixes=LOG_SUFFIXES) -> dict[str, str]:
    """Output path (relative to OUTDIR) per input label: its name with the suffix replaced by ``suffix``, unless its
    own folder holds another input of the same stem (``a.bin`` beside ``a.tlog``): then it keeps its own suffix
    (``a.bin.parquet``). So a log's output name depends on its path and its folder only, never on which other
    inputs a run was given or in what order. Two files given from different folders that would still meet on one
    name keep their own suffixes; LogError when they meet even so (the same file name from two folders)."""
    folders: dict[str, dict[str, int]] = {}

    def stems_in(folder: str) -> dict[str, int]:
        if folder not in folders:
            count: dict[str, int] = {}
            try:
                entries = os.listdir(folder or ".")
            except OSError:
                entries = []
            for f in entries:
                if f.lower().endswith(log_suffixes) and not f.startswith("."):
                    st = stem(f)
                    count[st] = count.get(st, 0) + 1
            folders[folder] = count
        return folders[folder]

    names: dict[str, str] = {}
    for label, path, name in inputs:
        base = os.path.basename(path)
        crowded = stems_in(os.path.dirname(path)).get(stem(base), 0) > 1
        names[label] = (name if crowded else os.path.join(os.path.dirname(name), stem(os.path.basename(name)))) \
            + suffix
    if len(names) != len(inputs):
        dup = sorted({lab for lab, _, _ in inputs if [x for x, _, _ in inputs].count(lab) > 1})
        raise LogError(dup[0], "given twice")
    meet: dict[str, list[str]] = {}
    for label, out in names.items():
        meet.setdefault(out, []).append(label)
    full = {label: name + suffix for label, _, name in inputs}
    for members in meet.values():
        if len(members) > 1:
            for label in members:
                names[label] = full[label]
    seen: dict[str, str] = {}
    for label, name in names.items():
        if name in seen:
            raise LogError(label, f"would be written to the same {name} as {seen[name]}; rename one of them")
        seen[name] = label
    return names


# ------------------------------------------------------------------------------------------- the outputs, before work
def is_our_table(path: str) -> bool:
    """A Parquet file whose first columns are those of fleet.parquet and identify.parquet."""
    import pyarrow.parquet as pq
    try:
        return pq.read_schema(path).names[:4] == ["file", "output", "status", "error"]
    except Exception:               # not Parquet, damaged, unreadable: pyarrow's own errors among them
        return False


def is_our_params(path: str) -> bool:
    """A JSON object as ``logtools identify`` writes it (its model and its parameters)."""
    try:
        with open(path, encoding="utf-8") as f:
            d = json.load(f)
    except (OSError, ValueError):
        return False
    return isinstance(d, dict) and d.get("model") in ("hybrid", "thesis") and isinstance(d.get("params"), dict)


def check_output(path: str, inputs: dict, ours: Callable[[str], bool], force: bool = False,
                 what: str = "input") -> None:
    """LogError, before any work, when writing ``path`` would destroy something: it is one of the ``inputs``
    (``{(st_dev, st_ino): path}``, :func:`infra.files.file_ids`; so also through a symlink or a hard link), it is a
    folder, or it exists and is not an output of ours (``ours(path)`` False), unless ``force``."""
    fid = file_id(path)
    if fid is not None and fid in inputs:
        raise LogError(path, f"is the {what} {inputs[fid]} (refusing to write over it)")
    if not os.path.lexists(path):
        return
    if os.path.isdir(path):
        raise LogError(path, "exists and is a folder")
    if not force and not ours(path):
        raise LogError(path, "exists and was not written by logtools (remove it, or give --force to replace it)")


def prepare_out_dir(out_dir: str, inputs: dict, what: str = "input", file_suffix: str = "") -> None:
    """Create the output folder (and its parents) and make sure files can be created in it: LogError naming it and
    the system's reason otherwise (a file where the folder should be, /proc, a read-only file system). A path that
    does not exist yet and ends in ``file_suffix`` (``-o two.parquet``) names a file, not a folder: refused."""
    fid = file_id(out_dir)
    if fid is not None and fid in inputs:
        raise LogError(out_dir, f"is the {what} {inputs[fid]} (refusing to write over it)")
    if os.path.lexists(out_dir) and not os.path.isdir(out_dir):
        raise LogError(out_dir, "exists and is not a folder; several inputs need an output folder")
    if file_suffix and not os.path.isdir(out_dir) and out_dir.lower().endswith(file_suffix) \
            and not out_dir.endswith(os.sep):
        n = f"{len(inputs)} inputs need" if len(inputs) > 1 else "a folder of inputs needs"
        raise LogError(out_dir, f"{n} an output folder, not a {file_suffix} file")
    try:
        os.makedirs(out_dir, exist_ok=True)
    except OSError as e:
        raise LogError(out_dir, f"cannot create the output folder: {e.strerror or e}") from None
    problem = cannot_write_in(out_dir)
    if problem:
        raise LogError(out_dir, f"cannot write in the output folder: {problem}")


def _check_folder_outputs(jobs, table: str, inputs: dict, ours: Callable, force: bool, what: str) -> None:
    check_output(table, inputs, is_our_table, force, what)
    for _, args in jobs:
        check_output(args[2], inputs, ours, force, what)
        sub = os.path.dirname(args[2])
        if os.path.exists(sub) and not os.path.isdir(sub):
            raise LogError(sub, "exists and is not a folder")


# --------------------------------------------------------------------------------------------- one log (worker side)
def _finite(a: np.ndarray) -> np.ndarray:
    return a[np.isfinite(a)]


def fleet_row_of(frame, meta: dict) -> dict:
    """The per-log figures of fleet.parquet from a canonical dataset and its metadata."""
    from logtools.dataset import DATA_COLUMNS

    t = frame["time_s"].to_numpy(np.float64)
    dt = 1.0 / float(meta["rate_hz"])
    col = {c: frame[c].to_numpy(np.float64) for c in DATA_COLUMNS}

    def energy_wh(p: np.ndarray, sign: float) -> float:
        v = _finite(p)
        return float(np.sum(np.clip(sign * v, 0.0, None)) * dt / 3600.0) if v.size else math.nan

    x, y = col["x_m"], col["y_m"]
    ok = np.isfinite(x) & np.isfinite(y)
    step_ok = ok[1:] & ok[:-1]
    distance = float(np.sum(np.hypot(np.diff(x), np.diff(y))[step_ok])) if ok.any() else math.nan
    used = _finite(col["fuel_used_l"])
    left = _finite(col["fuel_l"])
    fuel = float(used[-1] - used[0]) if used.size else (float(left[0] - left[-1]) if left.size else math.nan)
    frac = _finite(col["fuel_frac"])
    load = _finite(col["load_power_w"])
    gen = _finite(col["gen_power_w"])
    return {
        "format": meta.get("format"), "vendor": meta.get("vendor"), "vehicle": meta.get("vehicle"),
        "firmware": meta.get("firmware"),
        "start_s": float(t[0]) if t.size else math.nan,
        "duration_s": float(t[-1] - t[0]) if t.size else 0.0,
        "rows": int(t.size),
        "distance_m": distance, "fuel_used_l": fuel,
        "fuel_used_tank_frac": float(frac[0] - frac[-1]) if frac.size else math.nan,
        "batt_energy_out_wh": energy_wh(col["batt_power_w"], 1.0),
        "batt_energy_in_wh": energy_wh(col["batt_power_w"], -1.0),
        "gen_energy_wh": float(np.sum(gen) * dt / 3600.0) if gen.size else math.nan,
        "load_power_mean_w": float(np.mean(load)) if load.size else math.nan,
        "load_power_peak_w": float(np.max(load)) if load.size else math.nan,
        "channels": [c for c in DATA_COLUMNS if np.isfinite(col[c]).any()],
        "warnings": [str(w) for w in meta.get("warnings", [])],
    }


def _empty_row(label: str) -> dict:
    row = {name: None for name, _, _ in FLEET_COLUMNS}
    row.update(file=label, channels=[], warnings=[], tool_version=None)
    return row


def ingest_job(path: str, label: str, out_path: str, output_rel: str, rate_hz: float,
               mass_kg: float | None, reuse_only: bool = False) -> dict | None:
    """Ingest one log to ``out_path`` (unless an output for the same source, tool and options is there) and return
    its fleet row, with ``reused`` True when the existing output was kept. Bad input gives an "error" row.
    ``reuse_only``: return the kept output's row, or None when there is work to do."""
    from logtools.dataset import write_parquet
    from logtools.pipeline import TOOL_VERSION, ingest_with_metadata, sha256_of_log

    row = _empty_row(label)
    row.update(tool_version=TOOL_VERSION, rate_hz=float(rate_hz))
    try:
        row["size_bytes"] = os.path.getsize(path)
        sha = sha256_of_log(path)          # a FIFO or a device is an error row, never a read that blocks
    except (OSError, LogError) as e:
        if reuse_only:
            return None
        row.update(status="error", error=e.problem if isinstance(e, LogError) else (e.strerror or str(e)))
        return {**row, "reused": False}
    row["sha256"] = sha
    stored = stored_metadata(out_path) if os.path.exists(out_path) else None
    if stored and stored.get("source_sha256") == sha and stored.get("tool_version") == TOOL_VERSION \
            and stored.get("tool_build") == tool_build() and stored.get("rate_hz") == float(rate_hz) \
            and stored.get("mass_kg") == mass_kg and isinstance(stored.get("fleet"), dict):
        row.update(stored["fleet"], status="ok", error=None, output=output_rel)
        return {**row, "reused": True}
    if reuse_only:
        return None
    try:
        frame, meta = ingest_with_metadata(path, rate_hz, mass_kg, source_sha256=sha)
        figures = fleet_row_of(frame, meta)
        meta["tool_build"] = tool_build()
        meta["fleet"] = figures
        os.makedirs(os.path.dirname(out_path) or ".", exist_ok=True)
        write_parquet(frame, meta, out_path)
    except LogError as e:
        row.update(status="error", error=e.problem)
        return {**row, "reused": False}
    row.update(figures, status="ok", error=None, output=output_rel)
    return {**row, "reused": False}


# ------------------------------------------------------------------------------------------------ running the jobs
def kept_outputs(fn: Callable, jobs: list[tuple[str, tuple]], threads: int | None = None):
    """The client's own pass over the jobs whose output exists: ``fn(*args, reuse_only=True)`` in threads (hashing
    releases the GIL), so a re-run of a finished folder starts no cluster at all. Returns ``(kept, todo)``:
    ``[(key, row)]`` for outputs that stand, and the jobs left to run."""
    from concurrent.futures import ThreadPoolExecutor

    candidates = [(k, a) for k, a in jobs if os.path.exists(a[2])]
    if not candidates:
        return [], list(jobs)
    with ThreadPoolExecutor(max_workers=threads or min(8, os.cpu_count() or 1)) as ex:
        rows = list(ex.map(lambda job: fn(*job[1], reuse_only=True), candidates))
    kept = {k: r for (k, _), r in zip(candidates, rows) if r is not None}
    return list(kept.items()), [(k, a) for k, a in jobs if k not in kept]


def run_jobs(fn: Callable, jobs: list[tuple[str, tuple]], on_result: Callable, workers: int | None,
             scheduler: str | None, dashboard: str | None = None):
    """``fn(*args)`` per job: in this process when neither ``workers`` nor ``scheduler`` is given, else on Dask
    (:class:`infra.cluster.Cluster`). In this process a job that raises is retried once too. Outputs that stand
    are found first (:func:`kept_outputs`); no cluster is started when nothing is left to do."""
    from infra.cluster import Cluster, JobFailure, RunStats, describe_job_failure

    kept, jobs = kept_outputs(fn, jobs)
    for key, row in kept:
        on_result(key, row)

    if workers is None and scheduler is None:
        stats = RunStats(workers=1)
        for key, args in jobs:
            for attempt in (1, 2):
                try:
                    result = fn(*args)
                except (KeyboardInterrupt, SystemExit):
                    raise
                except Exception as e:       # a bug in a reader: once more, then reported, and the rest goes on
                    if attempt == 1:
                        stats.retried += 1
                        continue
                    stats.failed += 1
                    result = JobFailure(key, describe_job_failure(e), attempt)
                    stats.failures.append(result)
                else:
                    stats.done += 1
                on_result(key, result)
                break
        stats.done += len(kept)
        return stats
    if not jobs:
        return RunStats(done=len(kept))
    with Cluster(workers=workers, scheduler=scheduler, dashboard=dashboard) as cluster:
        stats = cluster.map(fn, jobs, on_result)
    stats.done += len(kept)
    return stats


def write_table(rows: list[dict], columns, path: str, row_group: int = 10_000) -> None:
    """Rows (dicts) as Parquet with the given ``(name, type)`` columns, sorted by ``file``, atomically."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    types = {"string": pa.string(), "int64": pa.int64(), "float64": pa.float64(), "bool": pa.bool_(),
             "list<string>": pa.list_(pa.string())}
    schema = pa.schema([(name, types[typ]) for name, typ, *_ in columns])
    rows = sorted(rows, key=lambda r: r["file"])
    with replacing(path, ".parquet") as tmp, pq.ParquetWriter(tmp, schema, compression="zstd") as w:
        for i in range(0, max(len(rows), 1), row_group):
            chunk = rows[i:i + row_group]
            arrays = [pa.array([_cell(r.get(name), typ) for r in chunk], type=schema.field(name).type)
                      for name, typ, *_ in columns]
            w.write_table(pa.Table.from_arrays(arrays, schema=schema))


def _cell(v, typ):
    if v is None:
        return None
    if typ == "float64":
        v = float(v)
        return None if math.isnan(v) else v          # null: not in this log
    if typ == "int64":
        return int(v)
    return v


def _progress(total: int, label: str, quiet: bool):
    from infra.cluster import Progress
    return Progress(total, label, enabled=not quiet)


def _check_workers(workers, scheduler):
    if workers is not None and scheduler is not None:
        raise LogError(None, "give --workers or --scheduler, not both")
    if workers is not None and workers < 1:
        raise LogError(None, f"--workers must be at least 1, got {workers}")


def _run_folder(label: str, fn: Callable, jobs, inputs, failed_row: Callable, workers, scheduler, quiet: bool,
                stderr, dashboard: str | None = None) -> tuple[list[dict], dict]:
    """Run the jobs of a folder (:func:`run_jobs`) with progress; each non-ok row named on ``stderr`` by its real
    path. Returns the rows (completion order) and the counts ``{"ok", "reused", "error", "failed", "wall_s",
    "stats"}``."""
    import time

    from infra.cluster import JobFailure

    rows: list[dict] = []
    counts = {"ok": 0, "reused": 0, "error": 0, "failed": 0}
    bar = _progress(len(jobs), label, quiet)
    path_of = {lab: path for lab, path, _ in inputs}

    def done(key: str, result) -> None:
        if isinstance(result, JobFailure):
            row = failed_row(key, result.error)
        else:
            row = dict(result)
            if row.pop("reused", False):
                counts["reused"] += 1
        counts[row["status"]] += 1
        if row["status"] != "ok":
            stderr.write(f"logtools: {path_of[key]}: {row['error']}\n")
        rows.append(row)
        bar.step(key, row["status"])

    t0 = time.perf_counter()
    try:
        counts["stats"] = run_jobs(fn, jobs, done, workers, scheduler, dashboard)
    finally:
        bar.close()
    counts["wall_s"] = time.perf_counter() - t0
    return rows, counts


# ------------------------------------------------------------------------------------------------------- ingest
def ingest_fleet(paths: list[str], out_dir: str, rate_hz: float = 10.0, mass_kg: float | None = None,
                 workers: int | None = None, scheduler: str | None = None, quiet: bool = False,
                 stderr=None, dashboard: str | None = None, force: bool = False) -> tuple[list[dict], dict]:
    """Ingest every log under ``paths`` into ``out_dir`` and write ``out_dir/fleet.parquet``.

    Refused before any work (LogError) when an output would be an input, a folder, or a file that is not ours
    (unless ``force``), and when the folder cannot be written (:func:`check_output`, :func:`prepare_out_dir`).

    Returns the fleet rows (sorted by file) and a summary ``{"ok", "reused", "error", "failed", "wall_s",
    "stats"}``. Each bad log is named on ``stderr`` with its reason as it is found.
    """
    stderr = stderr or sys.stderr
    _check_workers(workers, scheduler)
    inputs = discover(paths)
    if not inputs:
        raise LogError(paths[0], "no .bin, .tlog or .ulg files in this folder")
    names = output_names(inputs, ".parquet")
    jobs = [(lab, (path, lab, os.path.join(out_dir, names[lab]), names[lab], float(rate_hz), mass_kg))
            for lab, path, _ in inputs]
    ids = file_ids(path for _, path, _ in inputs)
    prepare_out_dir(out_dir, ids, "input log", ".parquet")
    _check_folder_outputs(jobs, os.path.join(out_dir, FLEET_TABLE), ids, is_our_dataset, force, "input log")
    remove_stale_temporaries(out_dir)
    def failed(key, error):
        row = _empty_row(key)
        row.update(status="failed", error=error)
        return row

    rows, counts = _run_folder("logtools ingest", ingest_job, jobs, inputs, failed, workers, scheduler, quiet, stderr,
                               dashboard)
    write_table(rows, FLEET_COLUMNS, os.path.join(out_dir, FLEET_TABLE))
    return sorted(rows, key=lambda r: r["file"]), counts


# ----------------------------------------------------------------------------------------------------- identify
IDENTIFY_BASE_COLUMNS = (
    ("file", "string"), ("output", "string"), ("status", "string"), ("error", "string"),
    ("dataset_sha256", "string"), ("source_sha256", "string"), ("model", "string"), ("samples", "int64"),
    ("segment_start_s", "float64"), ("segment_end_s", "float64"), ("tool_version", "string"),
)


def _identify_options(model: str, dry_mass_kg, segment) -> dict:
    return {"model": model, "dry_mass_kg": dry_mass_kg, "segment": list(segment) if segment else None}


def identify_one(dataset_path: str, model: str = "hybrid", dry_mass_kg: float | None = None, segment=None) -> dict:
    """``logtools identify`` on one dataset: the params.json content (LogError naming the dataset on bad input)."""
    from logtools.dataset import read_parquet
    from logtools.identify import identify

    df, meta = read_parquet(dataset_path)
    mass = meta.get("mass_kg") if any("thrust from attitude" in str(v) for v in meta.get("sources", {}).values()) \
        else None
    try:
        kw = {"dry_mass_kg": dry_mass_kg} if model == "hybrid" and dry_mass_kg else {}
        result = identify(df, model=model, segment=segment, mass_known_kg=mass, **kw)
    except LogError as e:
        raise LogError(dataset_path, e.problem) from None
    result["dataset_source_sha256"] = meta.get("source_sha256")
    return result


def write_json(obj, path: str) -> None:
    """JSON, atomically (temporary name, then rename), with the user's file mode."""
    with replacing(path, ".json") as tmp, open(tmp, "w") as f:
        json.dump(obj, f, indent=2, default=float)


def identify_job(dataset_path: str, label: str, out_path: str, output_rel: str, model: str,
                 dry_mass_kg: float | None, segment, reuse_only: bool = False) -> dict | None:
    """Identify one dataset into ``out_path`` unless a result for the same dataset file, tool and options is there;
    returns its identify.parquet row (``params`` as ``{name: (value, std)}``). ``reuse_only``: the kept result's
    row, or None when there is work to do."""
    from logtools.pipeline import TOOL_VERSION, sha256_of_log

    opts = _identify_options(model, dry_mass_kg, segment)
    row = {"file": label, "output": None, "status": None, "error": None, "tool_version": TOOL_VERSION,
           "model": model, "params": {}}
    try:
        file_sha = sha256_of_log(dataset_path)   # regular files only, as for logs: a FIFO never blocks the run
    except (OSError, LogError) as e:
        if reuse_only:
            return None
        row.update(status="error", error=e.problem if isinstance(e, LogError) else (e.strerror or str(e)))
        return {**row, "reused": False}
    reused = False
    result = None
    if os.path.exists(out_path):
        try:
            with open(out_path) as f:
                old = json.load(f)
            run = old.get("fleet_run", {})
            if run.get("dataset_file_sha256") == file_sha and run.get("tool_version") == TOOL_VERSION \
                    and run.get("tool_build") == tool_build() and run.get("options") == opts:
                result, reused = old, True
        except (OSError, ValueError):
            pass
    if result is None and reuse_only:
        return None
    if result is None:
        try:
            result = identify_one(dataset_path, model, dry_mass_kg, segment)
        except LogError as e:
            row.update(status="error", error=e.problem)
            return {**row, "reused": False}
        result["fleet_run"] = {"dataset_file_sha256": file_sha, "tool_version": TOOL_VERSION,
                               "tool_build": tool_build(), "options": opts}
        os.makedirs(os.path.dirname(out_path) or ".", exist_ok=True)
        write_json(result, out_path)
    seg = result.get("segment_s") or [None, None]
    row.update(status="ok", output=output_rel, dataset_sha256=result.get("dataset_sha256"),
               source_sha256=result.get("dataset_source_sha256"), samples=result.get("samples"),
               segment_start_s=seg[0], segment_end_s=seg[1],
               params={k: (v.get("value"), v.get("std")) for k, v in result.get("params", {}).items()})
    return {**row, "reused": reused}


def identify_fleet(paths: list[str], out_dir: str, model: str = "hybrid", dry_mass_kg: float | None = None,
                   segment=None, workers: int | None = None, scheduler: str | None = None, quiet: bool = False,
                   stderr=None, dashboard: str | None = None, force: bool = False) -> tuple[list[dict], dict]:
    """Identify every dataset under ``paths`` (``*.parquet``, the fleet tables excepted) into ``out_dir`` (one
    ``.json`` each) and write ``out_dir/identify.parquet`` (one row per dataset: the parameters and their std)."""
    stderr = stderr or sys.stderr
    _check_workers(workers, scheduler)
    inputs = discover(paths, suffixes=(".parquet",), exclude=(FLEET_TABLE, IDENTIFY_TABLE))
    if not inputs:
        raise LogError(paths[0], "no .parquet datasets in this folder")
    names = output_names(inputs, ".json", (".parquet",))
    seg = tuple(segment) if segment else None
    jobs = [(lab, (path, lab, os.path.join(out_dir, names[lab]), names[lab], model, dry_mass_kg, seg))
            for lab, path, _ in inputs]
    ids = file_ids(path for _, path, _ in inputs)
    prepare_out_dir(out_dir, ids, "input dataset", ".json")
    _check_folder_outputs(jobs, os.path.join(out_dir, IDENTIFY_TABLE), ids, is_our_params, force, "input dataset")
    remove_stale_temporaries(out_dir)
    rows, counts = _run_folder("logtools identify", identify_job, jobs, inputs,
                               lambda key, error: {"file": key, "status": "failed", "error": error, "params": {}},
                               workers, scheduler, quiet, stderr, dashboard)
    param_names = sorted({k for r in rows for k in r.get("params", {})})
    columns = list(IDENTIFY_BASE_COLUMNS)
    for k in param_names:
        columns += [(k, "float64"), (f"{k}_std", "float64")]
    flat = []
    for r in rows:
        f = {k: v for k, v in r.items() if k != "params"}
        for k, (val, std) in r.get("params", {}).items():
            f[k], f[f"{k}_std"] = val, std
        flat.append(f)
    write_table(flat, columns, os.path.join(out_dir, IDENTIFY_TABLE))
    return sorted(flat, key=lambda r: r["file"]), counts
