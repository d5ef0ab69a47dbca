"""``companion run``: fly a dispatch policy (or a lateral law) over MAVLink against a vehicle.

    companion run --connect udpin:HOST:PORT --policy NAME [--params PRESET|FILE.toml] [--params params.json]
                  [--mission M1..M5|vehicle] [--seed N]
                  [--rate HZ] [--lockstep] [--takeoff] [--duration S] [--summary F.json] [--signing-key FILE]
                  [--stale-periods N] [--compare passive] [--rerun-save F.rrd | --rerun-connect URL | --rerun-spawn]

The vehicle is ``sitl run --out udp:HOST:PORT`` (or a real one) with the same mission, seed, rate and clocking
(``--lockstep`` on both sides). The companion arms and switches modes only when asked, with ``--takeoff``; without
it, it waits (``--connect-timeout``) for the operator to arm the vehicle in GUIDED (``sitl run --armed-guided``
starts a simulated one so), and a vehicle never armed in GUIDED is exit 3 with nothing commanded. ``--compare passive`` flies a second flight with the passive policy after the first:
it waits (``--connect-timeout``, default 60 s) for a *new* vehicle process on the same port, which the caller starts
once the first one has ended (a simulated vehicle cannot be reset over MAVLink); the summary then has the second
flight under ``"compare"`` and the corrected-fuel saving under ``"saving_vs_passive_pct"``.

Against real ArduCopter (``sitl ardupilot``, or a vehicle running ``ardupilot/scripts/hybrid_battery_setpoint.lua``)
the same command works: the set-up waits (``--connect-timeout``) for its EKF's positions, starts its generator with
ArduPilot's generator aux function (then the policy's engine commands go that way), retries GUIDED and arming until
its pre-arm checks pass, sends the battery setpoint as the named value the script reads (``--battery-transport
auto``), and paces the loop on the vehicle's clock, measured in the set-up (a SITL with ``--speedup``); the summary
has ``vehicle_clock_ratio``, the transports and the script's echo of the setpoint (``battery_echo_*``).

``--mission vehicle`` downloads the vehicle's own mission (MISSION_REQUEST_LIST ... MISSION_ACK) and tracks its
reference (:func:`companion.loop.mission_from_items`); a vehicle without a mission is exit 2 ("the vehicle has no
mission"), one that does not answer the download exit 3.

``--params`` may be given twice: the plant (a preset name or a .toml file; default ``default``) and an identified
model, the ``params.json`` of ``logtools identify --model hybrid`` (recognised by its .json suffix or a leading
``{``). The lateral laws (lqr-*) are then designed on the identified model (its drag, through
:func:`companion.evaluate.design_params_from_identified`), and when it carries a load model (``logtools identify``
on a log without fuel) the dispatch plans on that load (:func:`companion.evaluate.forecast_from_load_model`), while
the limits, the policy's physics and the estimator use the plant; the summary's ``lateral_design_model`` is
``"identified"`` (``lateral_design_source`` the file) and ``dispatch_plan_load`` says what the dispatch planned on.
An inconsistent params.json is exit 2 naming the field; one with neither a load model nor a lateral law to design
(``--lateral vehicle``) too.

The summary JSON (``--summary``, also printed on stdout) is written on exit 0 and on exit 3 (what was flown until the
failsafe). Exit codes as DESIGN.md: 0 done, 2 bad input (one line on stderr, nothing written), 3 link lost or
failsafe, 128 + N stopped by signal N (130 Ctrl-C, 143 SIGTERM, 129 SIGHUP: the battery handed back to passive,
LOITER asked, the summary and the recording written), 1 a bug.
"""

from __future__ import annotations

import argparse
import math
import pathlib
import sys

from infra.cli import (EXIT_DONE, EXIT_USAGE, Stopped, UsageError, UsageParser, load_params, read_json_option,
                       stop_signals)

__all__ = ["add_run_parser", "run_cmd"]


def add_run_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``run`` subcommand to an ``argparse`` subparsers object; returns its parser."""
    r = subparsers.add_parser("run", help="fly a policy over MAVLink against a (simulated) vehicle")
    r.add_argument("--connect", required=True, metavar="udpin:HOST:PORT", help="where the vehicle sends to")
    r.add_argument("--policy", required=True, help="dispatch policy or lateral law (passive, decentralized, ...)")
    r.add_argument("--lateral", default="lqr-aware", choices=["lqr-aware", "lqr-blind", "vehicle"],
                   help="lateral law: the composite LQR with preview (default), blind, or the vehicle's own position "
                        "controller tracking the reference")
    r.add_argument("--params", action="append", default=None, metavar="P",
                   help="plant parameters (a preset name or a .toml file; default 'default') and/or an identified "
                        "model (params.json of logtools identify --model hybrid) the lateral laws are designed on; "
                        "may be given twice")
    r.add_argument("--mission", default=None,
                   help="mission M1..M5 or ID (default M1), or 'vehicle': download the vehicle's mission and fly that")
    r.add_argument("--plan", default=None, metavar="plan.json",
                   help="fly companion plan's speed plan: its planned mission is the reference (GUIDED), and the "
                        "summary compares the flown fuel with the plan's prediction")
    r.add_argument("--seed", type=int, default=0, help="mission seed, as given to sitl run (default 0)")
    r.add_argument("--rate", type=float, default=10.0, metavar="HZ", help="control rate, Hz (default 10)")
    r.add_argument("--lockstep", action="store_true", help="the vehicle is in lockstep: each setpoint is a tick")
    r.add_argument("--takeoff", action="store_true",
                   help="switch to GUIDED, arm and take off to the mission altitude at the reference's climb speed, "
                        "the flight (its reference clock and fuel) starting at the takeoff command (default: wait "
                        "for the operator to arm the vehicle in GUIDED; the reference then flies the climb)")
    r.add_argument("--duration", type=float, default=None, metavar="S",
                   help="reference seconds to fly, a --takeoff climb included (default: the mission's duration)")
    r.add_argument("--yaw", default="travel", metavar="travel|DEG",
                   help="heading: face the reference's travel (default, as companion evaluate flies) or hold DEG "
                        "degrees from north (an identification flight: the drag axes stay on north/east)")
    r.add_argument("--lateral-state", default="raw", choices=("raw", "filtered-velocity", "filtered"),
                   help="what the lqr-* law sees: the raw telemetry (default), the estimator's velocity with the raw "
                        "position, or both from the estimator")
    r.add_argument("--summary", default=None, metavar="F.json", help="write the summary here")
    r.add_argument("--signing-key", default=None, metavar="FILE", help="MAVLink 2 signing key (32 bytes or 64 hex)")
    from companion.link import BATTERY_TRANSPORTS
    r.add_argument("--battery-transport", default="auto", choices=BATTERY_TRANSPORTS,
                   help="battery setpoint as HYBRID_BATTERY_SETPOINT, as NAMED_VALUE_FLOAT HBS_SETP (stock ArduPilot "
                        "+ ardupilot/scripts/hybrid_battery_setpoint.lua), or auto (default): the named value when "
                        "the vehicle has the script's HBS_ENABLE parameter")
    r.add_argument("--compare", default=None, choices=["passive"],
                   help="then fly the passive policy on a new vehicle process (see the module help)")
    r.add_argument("--stale-periods", type=int, default=3, metavar="N",
                   help="fail safe after N control periods without LOCAL_POSITION_NED (real time; default 3)")
    r.add_argument("--connect-timeout", type=float, default=60.0, metavar="S",
                   help="wait this long for the vehicle's heartbeat (default 60 s)")
    g = r.add_mutually_exclusive_group()
    g.add_argument("--rerun-save", default=None, metavar="F.rrd", help="record the dashboard to a file")
    g.add_argument("--rerun-connect", default=None, metavar="URL", help="stream the dashboard to a viewer")
    g.add_argument("--rerun-spawn", action="store_true", help="spawn a viewer and stream to it")
    r.set_defaults(func=run_cmd)
    return r


def _is_identified(spec: str) -> bool:
    """A params.json (by suffix, or a file whose first non-blank character is '{')."""
    path = pathlib.Path(spec)
    if path.suffix.lower() == ".json":
        return True
    if not path.is_file():
        return False
    try:
        with open(path, "rb") as f:
            head = f.read(256).lstrip()
    except OSError:
        return False
    return head[:1] == b"{"


def _load_design(spec: str, params):
    from companion import evaluate as ev
    model = read_json_option(spec, "--params")
    try:
        return ev.design_params_from_identified(model, params, spec), ev.has_load_model(model)
    except ev.EvaluationError as exc:
        raise UsageError(f"--params {exc}") from None


def _split_params(specs):
    """``--params`` values → (plant spec, identified-model spec or None)."""
    plant, ident = [], []
    for spec in specs or []:
        (ident if _is_identified(spec) else plant).append(spec)
    if len(plant) > 1:
        raise UsageError(f"--params: one plant (preset or .toml) only, got {', '.join(plant)}")
    if len(ident) > 1:
        raise UsageError(f"--params: one identified model (.json) only, got {', '.join(ident)}")
    return (plant[0] if plant else "default"), (ident[0] if ident else None)


def _validate(args):
    from companion.link import parse_connect
    from infra.mavlink.signing import load_signing_key
    from companion.loop import known_policies
    try:
        parse_connect(args.connect)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if args.policy not in known_policies():
        raise UsageError(f"--policy: unknown '{args.policy}' (known: {', '.join(known_policies())})")
    if not (math.isfinite(args.rate) and 0 < args.rate <= 400):
        raise UsageError(f"--rate must be in (0, 400] Hz, got {args.rate}")
    if args.stale_periods < 1:
        raise UsageError(f"--stale-periods must be at least 1, got {args.stale_periods}")
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise UsageError(f"--duration must be > 0 s, got {args.duration}")
    if not (math.isfinite(args.connect_timeout) and args.connect_timeout > 0):
        raise UsageError(f"--connect-timeout must be > 0 s, got {args.connect_timeout}")
    if args.yaw.strip().lower() == "travel":
        args.yaw_deg = None
    else:
        try:
            args.yaw_deg = float(args.yaw)
        except ValueError:
            args.yaw_deg = math.nan
        if not (math.isfinite(args.yaw_deg) and -360.0 <= args.yaw_deg <= 360.0):
            raise UsageError(f"--yaw must be 'travel' or degrees in [-360, 360], got {args.yaw!r}")
    from companion.mission_plan import VEHICLE_MISSION
    from sitl.model.missions import get_mission
    args.plan_data = None
    if args.plan is not None:
        args.mission = _load_plan(args)
    elif args.mission is None:
        args.mission = "M1"
    if not isinstance(args.mission, str):
        pass                                    # the plan's mission, checked by its loader
    elif args.mission.lower() == VEHICLE_MISSION:
        args.mission = VEHICLE_MISSION
    else:
        try:
            get_mission(args.mission, args.seed)
        except ValueError as exc:
            raise UsageError(f"--mission: {exc}") from None
    plant_spec, ident_spec = _split_params(args.params)
    params = load_params(plant_spec)
    design, args.plan_load = None, "plant"
    if ident_spec is not None:
        design, has_load = _load_design(ident_spec, params)
        if has_load:
            args.plan_load = "identified"  # the dispatch plans on its load model, as companion evaluate --model does
        elif args.lateral == "vehicle" and args.policy not in ("lqr-blind", "lqr-aware"):
            raise UsageError(f"--params {ident_spec}: a model without a load model is for the lqr-* lateral laws, "
                             f"and --lateral vehicle flies none")
    args.design_params, args.design_source = design, ident_spec
    key = None
    if args.signing_key is not None:
        try:
            key = load_signing_key(args.signing_key)
        except ValueError as exc:
            raise UsageError(f"--signing-key: {exc}") from None
    if args.summary is not None:
        folder = pathlib.Path(args.summary).resolve().parent
        if not folder.is_dir():
            raise UsageError(f"--summary {args.summary}: no folder {folder}")
    return params, key


def _load_plan(args):
    """The planned mission of ``--plan`` (its nominal mission must be the one ``--mission``/``--seed`` name, when
    given); the plan's content kept for the summary."""
    from companion import planner as pl
    data = read_json_option(args.plan, "--plan")
    try:
        nominal, planned = pl.plan_from_dict(data, args.plan)
    except pl.PlanError as exc:
        raise UsageError(f"--plan {exc}") from None
    if args.mission is not None and args.mission.upper() != nominal.name.upper():
        raise UsageError(f"--plan {args.plan} plans mission {nominal.name}, not --mission {args.mission}")
    if args.seed not in (0, nominal.seed):
        raise UsageError(f"--plan {args.plan} plans seed {nominal.seed}, not --seed {args.seed}")
    args.seed = nominal.seed
    args.plan_data = data
    return planned


def _dashboard(args):
    if args.rerun_save:
        mode, target = "save", args.rerun_save
    elif args.rerun_connect:
        mode, target = "connect", args.rerun_connect
    elif args.rerun_spawn:
        mode, target = "spawn", None
    else:
        return None
    try:
        from companion.dashboard import Dashboard
    except ImportError as exc:
        raise UsageError(f"--rerun-*: the dashboard is not available ({exc})") from None
    try:
        return Dashboard(mode, target, compare=bool(args.compare))
    except (ValueError, OSError, ImportError) as exc:      # DashboardError is a ValueError
        raise UsageError(f"--rerun-*: {exc}") from None


def run_cmd(args) -> int:
    """``companion run`` (args from :func:`add_run_parser`); returns the exit code. Bad input raises nothing: it
    prints one line and returns 2."""
    try:
        params, key = _validate(args)
        dash = _dashboard(args)
    except UsageError as exc:
        sys.stderr.write(f"companion run: {exc}\n")
        return EXIT_USAGE
    from companion.link import Link
    from companion.loop import RunConfig

    def cfg(policy: str, label: str | None = None) -> RunConfig:
        return RunConfig(policy=policy, lateral=None if args.lateral == "vehicle" else args.lateral,
                         params=params, mission=args.mission, seed=args.seed, rate_hz=args.rate,
                         lockstep=args.lockstep, takeoff=args.takeoff, duration_s=args.duration,
                         connect_timeout_s=args.connect_timeout, stale_periods=args.stale_periods, label=label,
                         design_params=args.design_params, design_source=args.design_source,
                         plan_load=args.plan_load, yaw_deg=args.yaw_deg, plan=args.plan_data,
                         lateral_state=args.lateral_state)

    link = Link(args.connect, signing_key=key, battery_transport=args.battery_transport)
    with stop_signals() as guard:   # the cleanup inside: a signal then does not cut the recording short
        try:
            code = _fly_all(args, link, dash, cfg)
            guard.hold()
            return guard.exit_code or code  # a signal while the summary was written still ends the run so
        except Stopped as exc:      # before or between flights (a flight itself ends with its summary)
            sys.stderr.write(f"companion run: stopped by {exc}\n")
            return exc.exit_code
        finally:
            guard.hold()
            link.close()
            if dash is not None:
                try:
                    dash.close()
                except Exception as exc:  # noqa: BLE001 - a viewer gone away must not turn a flight into a crash
                    sys.stderr.write(f"companion run: dashboard close failed: {exc}\n")


def _fly_all(args, link, dash, cfg) -> int:
    """The flight (and the ``--compare`` flight) on an opened-to-be link; the summary written; the exit code."""
    from companion.loop import fly_link
    from companion.summary import write_summary

    try:
        link.open()
    except OSError as exc:
        sys.stderr.write(f"companion run: cannot open {args.connect}: {exc.strerror or exc}\n")
        return EXIT_USAGE

    def started(policy):
        def say():
            design = f"; lateral law designed on {args.design_source}" if args.design_source else ""
            where = f"{args.mission.name}, planned ({args.plan})" if args.plan_data is not None else args.mission
            sys.stderr.write(f"companion run: flying {policy} on {where}{design}\n")
            sys.stderr.flush()
        return say

    from companion.mission_plan import MissionError

    def fly(policy, label):
        try:
            return fly_link(link, cfg(policy, label=label), dash, on_start=started(policy))
        except MissionError as exc:
            raise UsageError(f"--mission {getattr(args.mission, 'name', args.mission)}: {exc}") from None

    # dashboard run names: the flight "policy", the --compare flight "baseline" (overlaid in every panel)
    try:
        res = fly(args.policy, "policy")
    except UsageError as exc:
        sys.stderr.write(f"companion run: {exc}\n")
        return EXIT_USAGE
    summary = res.summary
    code = res.exit_code
    if code == EXIT_DONE and args.compare:
        link.forget_vehicle()
        sys.stderr.write(f"companion run: {args.policy} done; waiting for a new vehicle for --compare "
                         f"{args.compare}\n")
        try:
            cmp = fly(args.compare, "baseline")
        except UsageError as exc:
            sys.stderr.write(f"companion run: {exc}\n")
            return EXIT_USAGE
        summary = dict(summary, compare=cmp.summary)
        a, b = summary.get("fuel_used_corrected_l"), cmp.summary.get("fuel_used_corrected_l")
        summary["saving_vs_passive_pct"] = 100.0 * (b - a) / b if a is not None and b else None
        code = cmp.exit_code
        res = cmp
    if code > 128:
        sys.stderr.write(f"companion run: {res.reason}\n")
    elif code != EXIT_DONE:
        sys.stderr.write(f"companion run: failsafe: {res.reason}\n")
    write_summary(args.summary, summary)
    return code


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry (``python -m companion.run_cli ...``) until ``companion/cli.py`` wires ``run`` in."""

    p = UsageParser(prog="companion")
    sub = p.add_subparsers(dest="command")
    add_run_parser(sub)
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] != ["run"]:
        argv = ["run"] + argv
    try:
        args = p.parse_args(argv)
    except UsageError as exc:
        sys.stderr.write(f"companion run: {exc}\n")
        return EXIT_USAGE
    return run_cmd(args)


if __name__ == "__main__":
    sys.exit(main())
