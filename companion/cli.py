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

from infra.cli import EXIT_USAGE, Stopped, UsageError, UsageParser, load_params, read_json_option, stop_signals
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
    e.add_argument("--plan", default=None, metavar="plan.json",
                   help="also fly the plan of `companion plan` (its mission and seed): rows for the nominal and the "
                        "planned flight, a flight column")
    from companion.run_cli import add_run_parser
    add_run_parser(sub)
    _add_plan_parser(sub)
    return p


def _add_plan_parser(sub) -> None:
    q = sub.add_parser("plan", help="plan the flight's speed and the genset schedule for minimum fuel")
    q.add_argument("--mission", default=None, help="M1..M5 or a QGC WPL 110 mission file")
    q.add_argument("--plant-params", default="default",
                   help="plant parameters: a preset (default, large_battery, affine_map, variable_speed) or a .toml")
    q.add_argument("--params", default=None, metavar="params.json",
                   help="identified model (`logtools identify --model hybrid`): the airframe the plan is made on")
    q.add_argument("--seed", type=int, default=0, help="the mission's wind seed (M2: the mean wind's direction)")
    w = q.add_mutually_exclusive_group()
    w.add_argument("--wind", default=None, metavar="N,E", help="mean wind forecast, m/s north,east (default the "
                                                               "mission's)")
    w.add_argument("--wind-from-log", default=None, metavar="DATASET",
                   help="the mean wind a flown dataset (`logtools ingest` Parquet) implies: its steady samples' "
                        "attitude against the airframe's drag")
    g = q.add_mutually_exclusive_group()
    g.add_argument("--arrive-by", type=float, default=None, metavar="S",
                   help="deadline: at the last waypoint within S seconds of take-off")
    g.add_argument("--time-price", type=float, default=None, metavar="L_PER_H",
                   help="price of time in litres of fuel per hour")
    q.add_argument("--soc0", type=float, default=0.8, help="initial SOC (default 0.8)")
    q.add_argument("--format", choices=("json", "waypoints"), default="json",
                   help="json: plan.json; waypoints: the mission as QGC WPL 110 with a DO_CHANGE_SPEED per leg (its "
                        "planned cruise; the autopilot ramps between legs itself)")
    q.add_argument("--no-bound", action="store_true", help="skip the bound (faster)")
    q.add_argument("--table", action="store_true",
                   help="print the must-show table instead (M1..M5, time free and at the nominal duration, "
                        "planned vs nominal, flown in-process) and the Pareto front of --mission (PNG beside -o)")
    q.add_argument("-q", "--quiet", action="store_true")
    q.add_argument("-o", "--output", required=True, help="output path")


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
        model = read_json_option(args.model, "--model")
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
    if args.plan:
        return _evaluate_plan(args, missions, policies, sets, out)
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


def _evaluate_plan(args, missions, policies, sets, out) -> int:
    """``evaluate --plan``: the plan's nominal and planned flights (its mission and seed), one parameter set."""
    from companion import evaluate as ev
    from companion import planner as pl
    from companion import results as res
    if len(sets) != 1:
        raise UsageError("--plan flies one parameter set (--params with one name)")
    data = read_json_option(args.plan, "--plan")
    try:
        nominal, planned = pl.plan_from_dict(data, args.plan)
    except pl.PlanError as exc:
        raise UsageError(str(exc)) from None
    if nominal.name in ("M1", "M2", "M3", "M4", "M5") and nominal.name not in missions:
        raise UsageError(f"--plan {args.plan} is for {nominal.name}, not in --missions {args.missions}")
    spec, params, *_ = sets[0]
    try:
        rows = ev.evaluate_plan(nominal, planned, policies, params, args.soc0)
    except ev.EvaluationError as exc:
        raise UsageError(f"--plan {args.plan}: {exc}") from None
    pred = (data.get("predicted") or {}).get("planned") or {}
    bound = (data.get("bound") or {}).get("fuel_l")
    for r in rows:
        if r["flight"] == "planned":
            r["plan_fuel_l"] = pred.get("fuel_corrected_l", float("nan"))
            if "fuel_seed_corrected_l" in pred:           # turbulence: the prediction in this seed's own gusts
                r["plan_seed_fuel_l"] = pred["fuel_seed_corrected_l"]
            if isinstance(bound, (int, float)):
                r["plan_bound_l"] = bound
                r["gap_to_plan_bound_pct"] = 100.0 * (r["fuel_used_corrected_l"] - bound) / bound
    md = [f"**companion evaluate --plan {args.plan}: {nominal.name} seed {nominal.seed}, params {spec}, SOC0 "
          f"{args.soc0}**", "", "| flight | policy | path time s | corrected fuel mL | saved vs nominal % | "
          "tracking RMS m | gap to the plan's bound % | plan's prediction mL (in this seed's gusts) |",
          "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        gap = r.get("gap_to_plan_bound_pct")
        pred_l = r.get("plan_fuel_l")
        pred = "–" if pred_l is None else f"{1e3 * pred_l:.1f}"
        if r.get("plan_seed_fuel_l") is not None:
            pred += f" ({1e3 * r['plan_seed_fuel_l']:.1f})"
        md.append(f"| {r['flight']} | {r['policy']} | {r['path_time_s']:.0f} | {1e3 * r['fuel_used_corrected_l']:.1f} "
                  f"| {r['saving_vs_nominal_pct']:.2f} | {r['tracking_rms_m']:.2f} | "
                  f"{'–' if gap is None else f'{gap:.2f}'} | {pred} |")
    text = "\n".join(md) + "\n"
    res.write_csv(out, rows)
    res.write_text(out.with_suffix(".md"), text)
    if not args.quiet:
        sys.stdout.write(text)
    return 0


def read_wpl(path: str):
    """A QGC WPL 110 mission file as :class:`infra.mavlink.mission.MissionWireItem` s (UsageError naming the file
    and the problem): :func:`infra.mavlink.mission.read_wpl`."""
    from infra.mavlink.mission import read_wpl as read
    try:
        return read(path)
    except OSError as exc:
        raise UsageError(f"--mission {path}: {exc.strerror}") from None
    except ValueError as exc:
        raise UsageError(f"--mission {path}: {exc}") from None


def _wind_from_log(path: str, params) -> tuple[float, float]:
    """--wind-from-log: the dataset's columns through :func:`companion.planner.mean_wind_from_log`."""
    import numpy as np
    import pandas as pd

    from companion import planner as pl
    cols = ["time_s", "vx_m_s", "vy_m_s", "vz_m_s", "roll_rad", "pitch_rad", "yaw_rad"]
    try:
        df = pd.read_parquet(path, columns=cols)
    except (OSError, ValueError, KeyError) as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise UsageError(f"--wind-from-log {path}: not a dataset with {', '.join(cols)} ({first})") from None
    except Exception as exc:                    # pyarrow's own errors (not a Parquet file)
        raise UsageError(f"--wind-from-log {path}: not a Parquet dataset ({type(exc).__name__})") from None
    try:
        n, e, _ = pl.mean_wind_from_log(df["time_s"].to_numpy(float),
                                        df[["vx_m_s", "vy_m_s", "vz_m_s"]].to_numpy(float),
                                        df["roll_rad"].to_numpy(float), df["pitch_rad"].to_numpy(float),
                                        np.unwrap(df["yaw_rad"].to_numpy(float)), params)
    except ValueError as exc:
        raise UsageError(f"--wind-from-log {path}: {exc}") from None
    return n, e


def _plan_mission(args):
    from companion import evaluate as ev
    from companion.mission_plan import MissionError, mission_from_items
    from sitl.model import missions as ms
    from sitl.model.params import WindParams
    if not args.mission:
        raise UsageError("plan: --mission is required (M1..M5 or a mission file)")
    params = load_params(args.plant_params, "--plant-params")
    if args.params:
        model = read_json_option(args.params, "--params")
        try:
            params = ev.design_params_from_identified(model, params, args.params)
        except ev.EvaluationError as exc:
            raise UsageError(str(exc)) from None
    if args.mission.upper() in ("M1", "M2", "M3", "M4", "M5"):
        mission = ms.get_mission(args.mission.upper(), args.seed)
    else:
        try:
            mission = mission_from_items(read_wpl(args.mission), seed=args.seed,
                                         payload_kg=params.airframe.payload_kg)
        except MissionError as exc:
            raise UsageError(f"--mission {args.mission}: {exc}") from None
    if args.wind_from_log is not None:
        args.wind = "%.3f,%.3f" % _wind_from_log(args.wind_from_log, params)
    if args.wind is not None:
        try:
            n, e = (float(x) for x in args.wind.split(","))
            if not (math.isfinite(n) and math.isfinite(e)):
                raise ValueError
        except ValueError:
            raise UsageError(f"--wind {args.wind}: expected two numbers N,E in m/s") from None
        import dataclasses
        mission = dataclasses.replace(mission, wind=WindParams((n, e, 0.0), mission.wind.w20_kt,
                                                               mission.wind.min_airspeed_m_s))
    bp = params.battery
    if not (math.isfinite(args.soc0) and bp.soc_min <= args.soc0 <= bp.soc_max):
        raise UsageError(f"--soc0 {args.soc0} outside the battery's SOC window [{bp.soc_min}, {bp.soc_max}]")
    if args.arrive_by is not None and not (math.isfinite(args.arrive_by) and args.arrive_by > 0):
        raise UsageError(f"--arrive-by {args.arrive_by}: must be a time > 0 s")
    if args.time_price is not None and not (math.isfinite(args.time_price) and args.time_price >= 0):
        raise UsageError(f"--time-price {args.time_price}: must be ≥ 0 L/h")
    try:
        ev.check_feasible(params, mission)
    except ev.EvaluationError as exc:
        raise UsageError(f"--plant-params {args.plant_params}: {exc}") from None
    return mission, params


def plan_cmd(args) -> int:
    import json

    from companion import planner as pl
    from companion.mission_plan import mission_wire_items
    out = pathlib.Path(args.output)
    if not out.parent.exists():
        raise UsageError(f"-o {out}: directory {out.parent} does not exist")
    if args.table:
        from companion.plan_table import table_cmd
        return table_cmd(args, out)
    mission, params = _plan_mission(args)
    inputs = dict(mission=args.mission, plant_params=args.plant_params, params=args.params, seed=args.seed,
                  wind=args.wind, wind_from_log=args.wind_from_log, arrive_by_s=args.arrive_by,
                  time_price_l_per_h=args.time_price, soc0=args.soc0)
    try:
        p = pl.plan(mission, params, args.soc0, arrive_by_s=args.arrive_by, time_price_l_per_h=args.time_price,
                    inputs=inputs, with_bound=not args.no_bound)
    except pl.PlanError as exc:
        raise UsageError(f"plan {args.mission}: {exc}") from None
    from companion.results import write_text
    if args.format == "waypoints":
        from infra.mavlink.mission import wpl_text
        write_text(out, wpl_text(mission_wire_items(pl.leg_speed_mission(p.mission, p.planned))))
    else:
        write_text(out, json.dumps(pl.plan_to_dict(p), indent=1) + "\n")
    if not args.quiet:
        nom, pla, b = p.predicted_nominal, p.predicted_planned, p.bound
        nom_l = nom.get("fuel_corrected_l", nom["fuel_gen_only_l"])    # variable speed: through the governor too
        line = (f"companion plan {mission.name}: nominal {1e3 * nom_l:.1f} mL in "
                f"{nom['path_time_s']:.0f} s, planned {1e3 * pla['fuel_corrected_l']:.1f} mL in "
                f"{pla['path_time_s']:.0f} s ({100.0 * (1.0 - pla['fuel_corrected_l'] / nom_l):.1f} "
                f"% saved)")
        if pla.get("fuel_seed_corrected_l") is not None:      # turbulence: this wind seed's own gusts replayed
            line += f"; in seed {mission.seed}'s gusts {1e3 * pla['fuel_seed_corrected_l']:.1f} mL"
        if b:
            line += f", bound {1e3 * b['fuel_l']:.1f} mL (gap {b['gap_pct']:.2f} %)"
            if b.get("dp_fuel_l") is not None:     # variable speed: the bound with the governor's transients too
                # at the plan's own SOC price, which the gap is taken against (planner.plan)
                line += (f", transient bound {1e3 * b['dp_fuel_at_plan_lam_l']:.1f} mL at the plan's SOC price "
                         f"(gap {b['dp_gap_pct']:.2f} %)")
                if b.get("dp_dcdc_fuel_l") is not None:    # the same for the flights through the DC-DC
                    line += (f", through the DC-DC {1e3 * b['dp_dcdc_fuel_at_plan_lam_l']:.1f} mL "
                             f"(gap {b['dp_dcdc_gap_pct']:.2f} %)")
        sys.stdout.write(line + "\n")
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
            if args.command == "plan":
                return plan_cmd(args)
            raise UsageError("expected a subcommand: evaluate, run or plan")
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
