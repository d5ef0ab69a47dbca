"""``logtools`` command line, one subcommand per job:

    logtools ingest LOG... -o OUT.parquet|OUTDIR [--rate HZ] [--mass-kg KG]   logs (.bin .tlog .ulg) to datasets
    logtools info LOG [--json]                                                what a log holds
    logtools identify DATASET... -o params.json|OUTDIR [--model hybrid|thesis] [--segment T0:T1] [--dry-mass-kg KG]
    logtools report DATASET [params.json] [-o DIR]                            PNG figures and report.html
    logtools view DATASET [--rerun-save F.rrd | --rerun-connect [URL] | --rerun-spawn]   the Rerun dashboard

``ingest`` and ``identify`` take one input to one file, or several inputs (or folders, whose tree is mirrored) into
an output folder with a table of every job (``fleet.parquet``, ``identify.parquet``: :mod:`logtools.fleet`); a
folder run goes on past a bad input and can run on Dask (``--workers N`` locally, ``--scheduler ADDR``,
``--dask-dashboard HOST:PORT``; :mod:`infra.cluster`).

Outputs never destroy anything: an output that is an input (also through a symlink or a hard link), an existing
file that logtools did not write (unless ``--force``), several inputs to a file path, and an output that cannot be
written are refused before any work, with one line and exit 2.

Exit codes (DESIGN.md): 0 done; 2 bad input or usage, with one line on stderr naming the file and the problem and no
partial output (a folder run: 2 when any input was bad or failed); 128 + N stopped by signal N (130 Ctrl-C, 143
SIGTERM, 129 SIGHUP: the output in progress is removed, the workers closed, what is done stays); 1 a bug.
"""

from __future__ import annotations

import json
import math
import os
import sys

from infra.cli import Stopped, UsageParser, parse_args_or_exit, stop_signals
from infra.errors import LogError


def _parser() -> UsageParser:
    p = UsageParser(prog="logtools", description="Flight logs to the canonical hybrid-uav dataset.")
    sub = p.add_subparsers(dest="command", required=True, parser_class=UsageParser)
    ing = sub.add_parser("ingest", help="logs (.bin, .tlog, .ulg) to canonical Parquet datasets")
    ing.add_argument("logs", nargs="+", metavar="LOG_OR_DIR")
    ing.add_argument("-o", "--out", required=True,
                     help="output .parquet file (one log) or folder (one .parquet per log)")
    ing.add_argument("--rate", type=float, default=10.0, metavar="HZ", help="grid rate (default 10 Hz)")
    ing.add_argument("--mass-kg", type=float, default=None,
                     help="vehicle mass, to reconstruct the force inputs fx_n/fy_n from attitude")
    ing.add_argument("--session", default=None, metavar="N|all",
                     help="one log holding several boot sessions (concatenated logs): write session N (from 1), or "
                          "all of them, session k to OUT.sk.parquet (default: the longest, with a warning)")
    ing.add_argument("-q", "--quiet", action="store_true", help="no summary on stdout, no progress on stderr")
    _force_option(ing, "dataset")
    _cluster_options(ing)
    idf = sub.add_parser("identify", help="identify the flight-and-fuel model from a dataset")
    idf.add_argument("dataset", nargs="+", metavar="DATASET_OR_DIR",
                     help="a dataset (.parquet), several, or folders of them (e.g. an ingest OUTDIR)")
    idf.add_argument("-o", "--out", required=True, metavar="params.json|OUTDIR",
                     help="params.json for one dataset; a folder (one .json each + identify.parquet) for several")
    idf.add_argument("--model", choices=["thesis", "hybrid"], default="hybrid")
    idf.add_argument("--dry-mass-kg", type=float, default=None,
                     help="hybrid model: the vehicle's mass without fuel, when the forces come from attitude")
    idf.add_argument("--segment", default=None, metavar="T0:T1", help="use only this time span (s since boot)")
    idf.add_argument("-q", "--quiet", action="store_true",
                     help="several datasets: no progress on stderr, no summary on stdout")
    _force_option(idf, "params file")
    _cluster_options(idf)
    rep = sub.add_parser("report", help="PNG figures and report.html for a dataset (and its identified model)")
    rep.add_argument("dataset", metavar="DATASET.parquet")
    rep.add_argument("params", nargs="?", default=None, metavar="params.json")
    rep.add_argument("-o", "--out", default=None, metavar="DIR", help="default: DATASET_report beside it")
    rep.add_argument("-q", "--quiet", action="store_true")
    inf = sub.add_parser("info", help="what a log holds")
    inf.add_argument("log", metavar="LOG")
    inf.add_argument("--json", action="store_true", help="machine-readable output")
    from logtools.view import add_view_parser
    add_view_parser(sub)
    return p


def _force_option(p, what: str) -> None:
    p.add_argument("--force", action="store_true",
                   help=f"replace an existing output file that is not a logtools {what} (never an input)")


def _cluster_options(p) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("--workers", type=int, default=None, metavar="N",
                   help="several inputs: run on a local Dask cluster of N processes (127.0.0.1, no dashboard)")
    g.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                   help="several inputs: run on an existing Dask cluster")
    p.add_argument("--dask-dashboard", default=None, metavar="HOST:PORT",
                   help="with --workers: serve the local cluster's Dask dashboard there (needs bokeh)")


def _many(inputs: list[str], out: str) -> bool:
    """Folder mode: several inputs, a folder among them, or an output folder (several inputs to a path that names a
    file are refused by :mod:`logtools.fleet`, rather than turned into a folder of that name)."""
    return len(inputs) > 1 or any(os.path.isdir(p) for p in inputs) or os.path.isdir(out) or out.endswith(os.sep)


def _check_output_file(out: str, source: str, what: str, ours, force: bool) -> None:
    """Before any work: ``out`` is not the input (also through a symlink or a hard link), its folder exists and
    takes new files, and a file already there is ours (unless ``--force``). LogError naming ``out`` otherwise."""
    from infra.files import cannot_write_in, same_file

    if same_file(out, source) or os.path.abspath(out) == os.path.abspath(source):
        raise LogError(out, f"is the {what} {source} (refusing to write over it)")
    folder = os.path.dirname(os.path.abspath(out))
    if not os.path.isdir(folder):
        raise LogError(out, "output folder does not exist" if not os.path.lexists(folder)
                       else f"output folder {folder} is not a folder")
    if os.path.isdir(out):
        raise LogError(out, "exists and is a folder")
    if os.path.lexists(out) and not force and not ours(out):
        raise LogError(out, "exists and was not written by logtools (remove it, or give --force to replace it)")
    problem = cannot_write_in(folder)
    if problem:
        raise LogError(out, f"cannot write here: {problem}")


def _written(write, out: str, inputs=()):
    """``write()``, with a failure of the system to write ``out`` (disk full, gone read-only) as a LogError naming
    ``out`` (the atomic writers leave nothing behind); one on reading one of ``inputs`` names that input."""
    try:
        return write()
    except OSError as e:
        read = [p for p in inputs if e.filename and os.path.realpath(e.filename) == os.path.realpath(p)]
        if read:
            raise LogError(read[0], e.strerror or str(e)) from None
        raise LogError(out, f"cannot write: {e.strerror or e}") from None


def _fleet_summary(kind: str, counts: dict, table: str) -> str:
    n = counts["ok"] + counts["error"] + counts["failed"]
    return (f"{n} {kind}: {counts['ok']} ok ({counts['reused']} kept from an earlier run), {counts['error']} bad "
            f"input, {counts['failed']} failed; {counts['wall_s']:.1f} s; table {table}")


def _summary(path: str, out: str, meta: dict, frame_rows: int) -> str:
    lines = [f"{path} -> {out}",
             f"  {meta.get('vendor')} {meta.get('vehicle') or ''} {meta.get('firmware') or ''}".rstrip(),
             f"  {frame_rows} rows at {meta['rate_hz']:g} Hz"]
    for col, src in sorted(meta["sources"].items()):
        lines.append(f"  {col:<15} <- {src}")
    if meta["missing_columns"]:
        lines.append("  no data: " + ", ".join(meta["missing_columns"]))
    for o in meta["unit_overrides"]:
        lines.append(f"  unit override: {o}")
    return "\n".join(lines)


def _ingest(args) -> int:
    from logtools.pipeline import ingest_columns
    from logtools.dataset import write_parquet

    if not (args.rate > 0 and math.isfinite(args.rate)):
        raise LogError(None, f"--rate must be a positive number of Hz, got {args.rate}")
    if args.mass_kg is not None and not (args.mass_kg > 0 and math.isfinite(args.mass_kg)):
        raise LogError(None, f"--mass-kg must be a positive mass, got {args.mass_kg}")
    session = _session_arg(args.session)
    if _many(args.logs, args.out):
        if "-" in args.logs:  # refused before any work: a folder run names its outputs after its inputs
            raise LogError("-", "standard input is read only as the one input of a single-file ingest "
                                "(logtools ingest - -o OUT.parquet)")
        from logtools.fleet import FLEET_TABLE, ingest_fleet

        if session is not None:
            raise LogError(None, "--session takes one log and an output file (a folder run writes the longest "
                                 "session of each log)")

        rows, counts = ingest_fleet(args.logs, args.out, args.rate, args.mass_kg, workers=args.workers,
                                    scheduler=args.scheduler, quiet=args.quiet, dashboard=args.dask_dashboard,
                                    force=args.force)
        if not args.quiet:
            print(_fleet_summary("logs", counts, os.path.join(args.out, FLEET_TABLE)))
        return 2 if counts["error"] or counts["failed"] else 0
    from logtools.dataset import is_our_dataset
    # before any work, so it is the only line
    _check_output_file(args.out, args.logs[0], "input log", is_our_dataset, args.force)
    if session == "all":
        from logtools.pipeline import ingest_sessions

        runs = ingest_sessions(args.logs[0], args.rate, args.mass_kg)
        outs = [session_output(args.out, k) for k, _, _ in runs]
        for out in outs:  # every output checked before the first is written
            _check_output_file(out, args.logs[0], "input log", is_our_dataset, args.force)
        jobs = [(out, cols, meta) for out, (_, cols, meta) in zip(outs, runs)]
    else:
        cols, meta = ingest_columns(args.logs[0], args.rate, args.mass_kg, session=session)
        jobs = [(args.out, cols, meta)]
    for out, _, meta in jobs:
        for w in meta["warnings"]:
            sys.stderr.write(f"logtools: {args.logs[0]}{'' if len(jobs) == 1 else ' -> ' + out}: warning: {w}\n")
    for out, cols, meta in jobs:
        _written(lambda: write_parquet(cols, meta, out), out)
        if not args.quiet:
            print(_summary(args.logs[0], out, meta, len(cols["time_s"])))
    return 0


def _session_arg(text: str | None) -> int | str | None:
    """``--session``: None, ``"all"`` or a session number from 1; LogError for anything else."""
    if text is None or text == "all":
        return text
    try:
        k = int(text)
    except ValueError:
        k = 0
    if k < 1:
        raise LogError(None, f"--session must be a session number (1, 2, ...) or all, got {text!r}")
    return k


def session_output(out: str, k: int) -> str:
    """Where ``--session all`` writes session ``k`` of ``-o OUT.parquet``: ``OUT.sk.parquet`` beside it."""
    stem, ext = os.path.splitext(out)
    return f"{stem}.s{k}{ext or '.parquet'}"


def _identify(args) -> int:
    from logtools.fleet import IDENTIFY_TABLE, identify_fleet, identify_one, is_our_params, write_json

    segment = None
    if args.segment:
        try:
            a, b = (float(x) for x in args.segment.split(":"))
        except ValueError:
            raise LogError(None, f"--segment must be T0:T1 in seconds, got {args.segment!r}") from None
        segment = (a, b)
    if _many(args.dataset, args.out):
        rows, counts = identify_fleet(args.dataset, args.out, args.model, args.dry_mass_kg, segment,
                                      workers=args.workers, scheduler=args.scheduler, quiet=args.quiet,
                                      dashboard=args.dask_dashboard, force=args.force)
        if not args.quiet:
            print(_fleet_summary("datasets", counts, os.path.join(args.out, IDENTIFY_TABLE)))
        return 2 if counts["error"] or counts["failed"] else 0
    _check_output_file(args.out, args.dataset[0], "input dataset", is_our_params, args.force)
    result = identify_one(args.dataset[0], args.model, args.dry_mass_kg, segment)
    _written(lambda: write_json(result, args.out), args.out)
    for k, v in result["params"].items():
        if v.get("value") is None:
            why = f"fixed to {v.get('fixed_to')} {v.get('unit', '')}" if v.get("fixed_to") is not None \
                else v.get("reason", "")
            print(f"  {k:<8} not identifiable ({why.split(':')[0].strip()})")
        else:
            std = v.get("std")
            print(f"  {k:<8} {v['value']:.6g} ± {std if std is None else f'{std:.2g}'} {v.get('unit', '')}")
    for k, v in result.get("load_params", {}).items():          # a log without fuel: the load model
        std = v.get("std")
        if v.get("value") is None:
            print(f"  load {k:<16} not identifiable ({v.get('reason', '')})")
            continue
        tag = "" if v.get("identifiable") else " (not identifiable: fixed)"
        print(f"  load {k:<16} {v['value']:.6g} ± {std if std is None else f'{std:.2g}'} {v.get('unit', '')}{tag}")
    val = result.get("validation", {}).get("load", {}) if "load_params" in result else {}
    if "rmse_w" in val:
        print(f"  load held back {val['held_back_s']:.0f} s: RMSE {val['rmse_w']:.1f} W, R² {val['r2']:.3f}")
    return 0


def _report(args) -> int:
    from logtools.report import render_report

    out = args.out if args.out is not None else os.path.splitext(os.path.abspath(args.dataset))[0] + "_report"
    _check_report_folder(out, [p for p in (args.dataset, args.params) if p is not None])
    r = _written(lambda: render_report(args.dataset, params_path=args.params, out_dir=out, progress=not args.quiet),
                 out, [p for p in (args.dataset, args.params) if p is not None])
    if not args.quiet:
        print(r["html"])
    return 0


def _check_report_folder(out: str, inputs: list[str]) -> None:
    """A report folder is replaced whole: refuse one that is, or holds, an input (by its real path, so also
    through symlinks; a hard link inside it would go with it but the input keeps its bytes), and one that cannot
    be written in."""
    from infra.files import cannot_write_in

    real = os.path.realpath(out)
    for p in inputs:
        rp = os.path.realpath(p)
        if rp == real or rp.startswith(real.rstrip(os.sep) + os.sep):
            raise LogError(out, f"holds the input {p} (the report folder is replaced whole; choose another)")
    parent = os.path.dirname(os.path.abspath(out))
    if os.path.isdir(parent):
        problem = cannot_write_in(parent)
        if problem:
            raise LogError(out, f"cannot write here: {problem}")


def _info(args) -> int:
    from logtools.pipeline import info

    d = info(args.log)
    if args.json:
        print(json.dumps(d, indent=2, sort_keys=True))
        return 0
    print(f"{d['file']}: {d['format']}, {d['size_bytes']} bytes")
    print(f"  vendor {d['vendor']}, vehicle {d['vehicle']}, firmware {d['firmware']}")
    if d["start_s"] is not None:
        print(f"  time {d['start_s']:.3f} .. {d['end_s']:.3f} s since boot ({d['duration_s']:.1f} s)")
    for k, v in sorted(d["notes"].items()):
        print(f"  {k}: {v}")
    if len(d["sessions"]) > 1:
        print(f"  boot sessions ({len(d['sessions'])}; the rest of this listing is session {d['notes']['session']}'s):")
        for s in d["sessions"]:
            span = (f"{s['start_s']:.3f} .. {s['end_s']:.3f} s ({s['duration_s']:.1f} s)" if s["start_s"] is not None
                    else "no timed records")
            print(f"    {s['index']}: {span}, bytes {s['start_offset']}..{s['end_offset']}, firmware {s['firmware']}"
                  f" ({s['cause']})")
    print("  canonical channels:")
    for col, src in d["channels"].items():
        print(f"    {col:<22} <- {src}")
    print(f"  messages ({sum(d['message_counts'].values())} in {len(d['message_counts'])} types):")
    items = sorted(d["message_counts"].items())
    for i in range(0, len(items), 4):
        print("    " + "  ".join(f"{n}:{c}" for n, c in items[i:i + 4]))
    for o in d["unit_overrides"]:
        print(f"  unit override: {o}")
    for w in d["warnings"]:
        print(f"  warning: {w}")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = parse_args_or_exit(_parser(), argv)  # a usage error: one line and exit 2, like every other bad input
    with stop_signals():
        try:
            if args.command == "ingest":
                return _ingest(args)
            if args.command == "info":
                return _info(args)
            if args.command == "identify":
                return _identify(args)
            if args.command == "report":
                return _report(args)
            if args.command == "view":
                from logtools.view import view_cmd
                return view_cmd(args)
        except LogError as e:
            sys.stderr.write(f"logtools: {e.line()}\n")
            return 2
        except KeyboardInterrupt:
            sys.stderr.write("logtools: interrupted\n")
            return 130
        except Stopped as exc:       # SIGTERM, SIGHUP (and SIGINT): outputs in progress removed, workers closed
            sys.stderr.write(f"logtools: stopped by {exc}\n")
            return exc.exit_code
    return 1


if __name__ == "__main__":
    sys.exit(main())
