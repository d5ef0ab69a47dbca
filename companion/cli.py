"""``companion`` command line.

    companion evaluate [--missions M1,M2,...] [--policies P1,P2,...] [--seeds N] [--params SET[,SET...]]
                       [--model params.json] [--soc0 S] [--workers N | --scheduler ADDR] [--thesis] [--no-plots]
                       [--no-cache] [-q] -o results.csv

``evaluate`` flies every (mission, seed, policy) on the in-process plant (:mod:`companion.evaluate`) and writes the
CSV, a markdown table beside it (``results.md``) and one plot per (mission, seed) in ``results_plots/``. ``--thesis``
adds the thesis-reproduction table (:mod:`companion.thesis_repro`) to the markdown and prints it. Several parameter
sets (presets or TOML files) make a sweep: a ``params`` column first in the CSV, one set of tables per set, plots in
``results_plots/SET/``. Groups run on Dask (``--workers`` / ``--scheduler``); each finished group is kept in
``.results.csv.groups/`` beside the CSV, so a killed run resumes and a repeated one is immediate.
Exit codes as DESIGN.md: 0 done, 2 bad input (one line on stderr, no output file), 1 a bug.
"""

from __future__ import annotations

import argparse
import math
import pathlib
import shutil
import sys

from infra.cli import EXIT_USAGE, Stopped, UsageError, UsageParser, load_params, stop_signals
from infra.errors import LogError
from infra.files import install, new_temp_dir


def build_parser() -> argparse.ArgumentParser:
    p = UsageParser(prog="companion", description="Controllers, dispatch and their benchmark for hybrid multirotors.")
    sub = p.add_subparsers(dest="command")
    e = sub.add_parser("evaluate", help="benchmark policies on the in-process plant")
    e.add_argument("--missions", default="M1,M2,M3,M4,M5", help="comma-separated M1..M5 (default all)")
    e.add_argument("--policies", default=None, help="comma-separated policy names (default all)")
    e.add_argument("--seeds", type=int, default=1, help="wind seeds per mission, 0..N-1 (default 1)")
    e.add_argument("--params", default="default",
                   help="plant parameters: a preset name (default, large_battery, affine_map, variable_speed) or a "
                        ".toml file; several, comma-separated, sweep them (a params column in the CSV)")
    e.add_argument("--model", default=None,
                   help="params.json from `logtools identify --model hybrid`: the lateral laws are designed on it "
                        "(the plant stays --params); one from a log without fuel also carries a load model, which "
                        "the dispatch policies' load forecast then comes from")
    e.add_argument("--soc0", type=float, default=0.8, help="initial SOC for every policy (default 0.8)")
    g = e.add_mutually_exclusive_group()
    g.add_argument("--workers", type=int, default=None,
                   help="local Dask cluster of N processes (default: CPU count; 1 runs in this process)")
    g.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT", help="run on an existing Dask cluster")
    e.add_argument("--thesis", action="store_true", help="add the thesis-reproduction table")
    e.add_argument("--no-plots", action="store_true", help="skip the plots")
    e.add_argument("--no-cache", action="store_true",
                   help="fly every group again (default: reuse the groups a previous run with the same inputs and "
                        "code finished, kept beside the CSV in .NAME.groups/)")
    e.add_argument("-q", "--quiet", action="store_true")
    e.add_argument("-o", "--output", required=True, help="results CSV path")
    from companion.run_cli import add_run_parser
    add_run_parser(sub)
    return p


def _names(text: str, known, what: str) -> list[str]:
    out = [t.strip() for t in text.split(",") if t.strip()]
    if not out:
        raise UsageError(f"--{what}: empty list")
    bad = [t for t in out if t not in known]
    if bad:
        raise UsageError(f"--{what}: unknown {', '.join(bad)} (known: {', '.join(known)})")
    return list(dict.fromkeys(out))


def evaluate_cmd(args) -> int:
    from companion import evaluate as ev
    from companion import results as res
    from companion.dispatch import EXTRA_POLICY_NAMES, POLICY_NAMES
    missions = _names(args.missions.upper(), ("M1", "M2", "M3", "M4", "M5"), "missions")
    known = POLICY_NAMES + EXTRA_POLICY_NAMES
    policies = _names(args.policies, known, "policies") if args.policies else list(POLICY_NAMES)
    # the generator-only flight is the clairvoyant load profile and the savings' reference: always flown
    if args.seeds < 1:
        raise UsageError(f"--seeds must be ≥ 1, got {args.seeds}")
    if args.workers is not None and args.workers < 1:
        raise UsageError(f"--workers must be ≥ 1, got {args.workers}")
    specs = [t.strip() for t in args.params.split(",") if t.strip()]
    if not specs:
        raise UsageError("--params: empty list")
    if len(set(specs)) != len(specs):
        raise UsageError(f"--params: a set is named twice in {args.params}")
    sweep = len(specs) > 1
    model = None
    if args.model:
        import json
        try:
            model = json.loads(pathlib.Path(args.model).read_text(encoding="utf-8"))
        except OSError as exc:
            raise UsageError(f"--model {args.model}: {exc.strerror}") from None
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise UsageError(f"--model {args.model}: not JSON ({exc})") from None
    sets = []
    for spec in specs:                          # every set checked before anything flies
        params = load_params(spec)
        bp = params.battery
        if not (math.isfinite(args.soc0) and bp.soc_min <= args.soc0 <= bp.soc_max):
            raise UsageError(f"--soc0 {args.soc0} outside the battery's SOC window [{bp.soc_min}, {bp.soc_max}]"
                             + (f" of --params {spec}" if sweep else ""))
        design = None
        if model is not None:
            try:
                design = ev.design_params_from_identified(model, params, args.model)
            except ev.EvaluationError as exc:
                raise UsageError(str(exc)) from None
        for m in missions:
            from sitl.model.missions import get_mission
            try:
                ev.check_feasible(params, get_mission(m, 0))
            except ev.EvaluationError as exc:
                raise UsageError(f"--params {spec}: {exc}") from None
        # a model with an identified load model (a log without fuel): the dispatch plans on it
        sets.append((spec, params, design, "identified" if ev.has_load_model(model) else "plant"))
    out = pathlib.Path(args.output)
    if not out.parent.exists():
        raise UsageError(f"-o {out}: directory {out.parent} does not exist")
    cache = None if args.no_cache else str(out.parent / f".{out.name}.groups")

    def progress(m, s, kept=False):
        if not args.quiet:
            sys.stderr.write(f"companion evaluate: {m} seed {s} {'kept from an earlier run' if kept else 'done'}\n")

    try:
        rows = ev.evaluate_sets(sets, missions, policies, args.seeds, args.soc0, args.workers,
                                traces=not args.no_plots, progress=progress, scheduler=args.scheduler,
                                cache_dir=cache)
    except ev.EvaluationError as exc:
        raise UsageError(f"--params {args.params}: {exc}") from None
    md = ""
    for spec, params, *_ in sets:
        rs = [r for r in rows if r["params"] == spec]
        md += ("\n" if md else "") + _markdown(args, missions, spec, params, rs)
    plots_dir = out.with_name(out.stem + "_plots")
    tmp_dir = None
    if not args.no_plots:
        tmp_dir = pathlib.Path(new_temp_dir(out.parent, prefix=f".{plots_dir.name}."))
        from companion import lateral
        for spec, params, *_ in sets:
            where = tmp_dir / _safe(spec) if sweep else tmp_dir
            where.mkdir(exist_ok=True)
            groups: dict = {}
            for r in rows:
                if r["params"] == spec:
                    groups.setdefault((r["mission"], r["seed"]), []).append(r)
            for (m, s), rs in groups.items():
                res.plot_group(rs, where / f"{m}_seed{s}.png")
            lateral.plot_fuel_per_km(lateral.fuel_per_km_table(params, [float(v) for v in range(0, 21)]),
                                     where / "fuel_per_km.png")
    res.write_csv(out, rows, with_params=sweep)
    res.write_text(out.with_suffix(".md"), md)
    if tmp_dir is not None:
        if plots_dir.exists():
            shutil.rmtree(plots_dir)
        install(tmp_dir, plots_dir)
    if not args.quiet:
        sys.stdout.write(md)
    return 0


def _safe(spec: str) -> str:
    """A parameter set's name as a folder name (a TOML path becomes its file stem)."""
    name = pathlib.Path(spec).stem if spec.endswith(".toml") else spec
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)


def _markdown(args, missions, spec, params, rows) -> str:
    from companion import evaluate as ev
    from companion import results as res
    md = res.markdown_table(rows, f"companion evaluate, params {spec}, SOC0 {args.soc0}, {args.seeds} seed(s)")
    lat = res.lateral_energy_table(rows)
    if lat:
        md += "\n**Lateral energy: the lateral law alone (battery passive, same path and arrival times)**\n\n" + lat
    md += "\n**Fuel per km versus cruise speed (the airframe)**\n\n" + res.fuel_per_km_markdown(params)
    if args.thesis:
        md += "\n" + ev.thesis_markdown(params, rows, "M1" if "M1" in missions else missions[0])
    return md


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    with stop_signals():                        # `run` installs its own (the flight's hand-back) inside
        try:
            args = build_parser().parse_args(argv)
            if args.command == "evaluate":
                return evaluate_cmd(args)
            if args.command == "run":
                from companion.run_cli import run_cmd
                return run_cmd(args)
            raise UsageError("expected a subcommand: evaluate or run")
        except UsageError as exc:
            sys.stderr.write(f"companion: {exc}\n")
            return EXIT_USAGE
        except LogError as exc:                 # e.g. --scheduler unreachable
            sys.stderr.write(f"companion: {exc.line()}\n")
            return EXIT_USAGE
        except Stopped as exc:                  # evaluate: the workers closed, no partial output
            sys.stderr.write(f"companion: stopped by {exc}\n")
            return exc.exit_code


if __name__ == "__main__":
    sys.exit(main())
