"""``logtools ingest FOLDER -o OUTDIR --workers N`` on a folder of multi-hour hybrid DataFlash logs.

Anchor (measured in the same run, on the same folder, page cache warm): ``ingest_fleet(folder, out, workers=1)``,
a Dask LocalCluster of one worker process, into a fresh OUTDIR. Ours: ``workers=2`` into a fresh OUTDIR, and a
re-run of ``workers=2`` on the finished OUTDIR (every output reused: sources hashed, footers read). For information,
the in-process run (``workers=None``, no Dask). Each wall time is taken around the whole call, cluster start-up and
shut-down included, as a user experiences it; each is the best of ``--repeat`` runs, each on a fresh OUTDIR.

Prints the folder (MB, hours of flight), a table (wall s, MB/s, logs/s, hours of flight ingested per core-minute),
the speed-up of workers=2 over workers=1 (goal >= 1.5x on 2 cores) and the re-run as % of the first workers=2 run
(goal < 30 %). Checks that the per-log Parquet files and fleet.parquet are byte-identical between the workers=1 and
workers=2 runs; exit code 1 if they differ or any log is not "ok".

Run: ``.venv/bin/python -m bench.bench_fleet [--logs N] [--hours H] [--repeat R]`` (default 12 logs of 2 h, about
480 MB).
"""

from __future__ import annotations

import argparse
import filecmp
import glob
import hashlib
import json
import os
import shutil
import tempfile
import time

os.environ.setdefault("MAVLINK20", "1")

DISTINCT = 3            # distinct logs written (seeds 0..2); the rest are copies


def build_folder(root: str, n_logs: int, hours: float) -> list[str]:
    """``root/vehicle_a/00000001.BIN ...`` and ``root/vehicle_b/...``: n_logs files, copies of DISTINCT logs."""
    from bench.longlog import write_long_log

    src_dir = os.path.join(os.path.dirname(root), "sources")
    os.makedirs(src_dir, exist_ok=True)
    sources = []
    for seed in range(min(DISTINCT, n_logs)):
        p = os.path.join(src_dir, f"seed{seed}.bin")
        write_long_log(p, hours, seed=seed)
        sources.append(p)
    files = []
    half = (n_logs + 1) // 2
    for i in range(n_logs):
        sub = "vehicle_a" if i < half else "vehicle_b"
        k = i if i < half else i - half
        d = os.path.join(root, sub)
        os.makedirs(d, exist_ok=True)
        dst = os.path.join(d, f"{k + 1:08d}.BIN")
        shutil.copyfile(sources[i % len(sources)], dst)
        files.append(dst)
    shutil.rmtree(src_dir)
    return files


def run(folder: str, out: str, workers):
    from logtools.fleet import ingest_fleet

    t = time.perf_counter()
    rows, counts = ingest_fleet([folder], out, workers=workers, quiet=True)
    return time.perf_counter() - t, rows, counts


def best_fresh(folder: str, work: str, tag: str, workers, repeat: int):
    """Best of ``repeat`` runs, each into a fresh OUTDIR; returns (best s, rows, counts, OUTDIR of the best run)."""
    best = None
    for r in range(repeat):
        out = os.path.join(work, f"out_{tag}_{r}")
        wall, rows, counts = run(folder, out, workers)
        if best is None or wall < best[0]:
            if best is not None:
                shutil.rmtree(best[3], ignore_errors=True)
            best = (wall, rows, counts, out)
        else:
            shutil.rmtree(out, ignore_errors=True)
    return best


def outputs_of(out_dir: str) -> list[str]:
    rel = []
    for root, dirs, files in os.walk(out_dir):
        dirs.sort()
        for f in sorted(files):
            if f.endswith(".parquet"):
                rel.append(os.path.relpath(os.path.join(root, f), out_dir))
    return sorted(rel)


def sources_digest() -> str:
    """A digest of the logtools sources, read now: an output made by other code carries another ``tool_build``."""
    import logtools

    root = os.path.dirname(os.path.abspath(logtools.__file__))
    h = hashlib.sha256()
    for p in sorted(glob.glob(os.path.join(root, "**", "*.py"), recursive=True)):
        h.update(os.path.relpath(p, root).encode())
        with open(p, "rb") as f:
            h.update(f.read())
    return h.hexdigest()[:16]


def _why_differ(a: str, b: str) -> str:
    """Which metadata keys and data columns differ between two canonical datasets."""
    import pyarrow.parquet as pq

    from logtools.dataset import METADATA_KEY

    ta, tb = pq.read_table(a), pq.read_table(b)
    ma = json.loads((ta.schema.metadata or {}).get(METADATA_KEY, b"{}"))
    mb = json.loads((tb.schema.metadata or {}).get(METADATA_KEY, b"{}"))
    keys = sorted(k for k in set(ma) | set(mb) if ma.get(k) != mb.get(k))
    if ta.column_names != tb.column_names:
        return f"metadata {keys}, columns {ta.column_names} vs {tb.column_names}"
    cols = [c for c in ta.column_names if not ta[c].equals(tb[c])]
    return f"metadata keys {keys or 'none'}, data columns {cols or 'none'}"


def compare_outputs(a: str, b: str) -> tuple[int, list[str]]:
    """(files compared, problems) between two OUTDIRs: same set of .parquet files, each byte-identical."""
    fa, fb = outputs_of(a), outputs_of(b)
    problems = []
    if fa != fb:
        problems.append(f"different file sets: {sorted(set(fa) ^ set(fb))}")
    for rel in sorted(set(fa) & set(fb)):
        pa_, pb_ = os.path.join(a, rel), os.path.join(b, rel)
        if not filecmp.cmp(pa_, pb_, shallow=False):
            why = "" if os.path.basename(rel) == "fleet.parquet" else f" ({_why_differ(pa_, pb_)})"
            problems.append(f"{rel} differs{why}")
    return len(set(fa) & set(fb)), problems


def _peak_rss_mb() -> float:
    import resource
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def worker_memory(folder: str, work: str) -> tuple[list[float], float]:
    """Peak RSS (MB) of each worker of a 2-worker cluster after ingesting the whole folder, and the largest log's
    size (MB): one log at a time per worker keeps a worker's peak near one log's own, however many logs there are."""
    from logtools import fleet
    from infra.cluster import Cluster

    inputs = fleet.discover([folder])
    names = fleet.output_names(inputs, ".parquet")
    out = os.path.join(work, "mem")
    jobs = [(lab, (path, lab, os.path.join(out, names[lab]), names[lab], 10.0, None)) for lab, path, _ in inputs]
    with Cluster(workers=2) as c:
        c.map(fleet.ingest_job, jobs, lambda k, r: None)
        peaks = sorted(c.client.run(_peak_rss_mb).values())
    return peaks, max(os.path.getsize(p) for _, p, _ in inputs) / 1e6


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--logs", type=int, default=12)
    ap.add_argument("--hours", type=float, default=2.0)
    ap.add_argument("--repeat", type=int, default=2)
    args = ap.parse_args(argv)
    repeat = max(1, args.repeat)
    code = 0

    with tempfile.TemporaryDirectory(prefix="bench_fleet_") as work:
        folder = os.path.join(work, "logs")
        os.makedirs(folder)
        t = time.perf_counter()
        files = build_folder(folder, args.logs, args.hours)
        t_build = time.perf_counter() - t
        mb = sum(os.path.getsize(f) for f in files) / 1e6
        flight_h = args.logs * args.hours
        print(f"folder: {args.logs} logs of {args.hours:g} h ({min(DISTINCT, args.logs)} distinct, the rest copies) "
              f"in vehicle_a/ and vehicle_b/: {mb:.1f} MB, {flight_h:g} h of flight (written in {t_build:.1f} s); "
              f"{os.cpu_count()} cores, best of {repeat}", flush=True)

        digest0 = sources_digest()
        # anchor, then ours; the in-process run last, for information
        w1 = best_fresh(folder, work, "w1", 1, repeat)
        w2 = best_fresh(folder, work, "w2", 2, repeat)
        rerun = None
        for _ in range(repeat):
            r = run(folder, w2[3], 2)
            if rerun is None or r[0] < rerun[0]:
                rerun = r
        inproc = best_fresh(folder, work, "inproc", None, repeat)

        modes = [("workers=1 (anchor)", w1, 1), ("workers=2", w2, 2), ("workers=2 re-run", rerun, 2),
                 ("in-process", inproc, 1)]
        print(f"{'mode':<20} {'wall s':>8} {'MB/s':>8} {'logs/s':>8} {'h flight/core-min':>18}  ok/reused/error/failed")
        for name, res, cores in modes:
            wall, rows, counts = res[0], res[1], res[2]
            print(f"{name:<20} {wall:8.2f} {mb / wall:8.1f} {args.logs / wall:8.2f} "
                  f"{flight_h / (wall / 60.0) / cores:18.1f}  "
                  f"{counts['ok']}/{counts['reused']}/{counts['error']}/{counts['failed']}")
            bad = [r for r in rows if r["status"] != "ok"]
            if bad or counts["ok"] != args.logs:
                code = 1
                for r in bad[:5]:
                    print(f"  FAIL {name}: {r['file']}: {r['status']}: {r['error']}")
        if rerun[2]["reused"] != args.logs:
            print(f"note: the re-run reused {rerun[2]['reused']} of {args.logs} outputs")

        speedup = w1[0] / w2[0]
        pct = 100.0 * rerun[0] / w2[0]
        print(f"speed-up workers=2 over workers=1: {speedup:5.2f}x   (goal >= 1.5x)"
              f"{'' if speedup >= 1.5 else '   BELOW GOAL'}")
        print(f"re-run (all reused) vs first workers=2 run: {pct:5.1f} %   (goal < 30 %)"
              f"{'' if pct < 30.0 else '   ABOVE GOAL'}")
        print(f"in-process vs workers=1: {w1[0] / inproc[0]:5.2f}x (Dask cost at one worker: "
              f"{w1[0] - inproc[0]:+.2f} s)")

        peaks, largest = worker_memory(folder, work)
        print(f"peak RSS per worker after all {args.logs} logs: {', '.join(f'{p:.0f}' for p in peaks)} MB "
              f"(largest log {largest:.0f} MB: {max(peaks) / largest:.1f}x it; one log per worker at a time)")

        n, problems = compare_outputs(w1[3], w2[3])
        if sources_digest() != digest0:
            print("WARNING: the logtools sources changed during this run (outputs made by other code carry another "
                  "tool_build, and are not reused): figures and the comparison below are not meaningful; run again")
        if problems:
            code = 1
            print(f"outputs workers=1 vs workers=2: NOT identical ({len(problems)} problems of {n} files)")
            for p in problems[:10]:
                print(f"  {p}")
        else:
            print(f"outputs workers=1 vs workers=2: {n} .parquet files (per-log + fleet.parquet) byte-identical")
    return code


if __name__ == "__main__":
    raise SystemExit(main())
