"""``sitl`` command line: ``sitl run`` serves the simulated hybrid multirotor over MAVLink; ``sitl ardupilot``
starts real ArduCopter SITL (ArduPilot's firmware, built by the user) the same way.

    sitl run [--mission M1..M5] [--out udp:HOST:PORT ...] [--lockstep | --speed N|max] [--duration S]
             [--log OUT.bin] [--seed N] [--params FILE] [--rate HZ] [--auto | --armed-guided] [--signing-key FILE]

``--rate`` is the control rate (one lockstep period is ``1/rate`` s, default 10 Hz). ``--auto`` arms the vehicle and
flies the mission in AUTO from the start (no companion needed); ``--armed-guided`` starts it armed in GUIDED, on
the ground, as an operator hands a vehicle to a companion computer (``companion run`` arms only when asked to, with
``--takeoff``). ``--params`` takes an ArduPilot-style parameter file
(``.parm``/``.param``: ``NAME VALUE`` or ``NAME,VALUE`` lines, ``#`` comments) for the vehicle's own parameters, or a
``.toml`` plant parameter file (:func:`sitl.model.params.load_params`); it may be given more than once.
``--signing-key`` turns on MAVLink 2 signing as ArduPilot does with a key set: FILE holds the 32-byte secret key,
either as exactly 32 raw bytes or as 64 hex digits (surrounding whitespace/newline allowed); an all-zero key is
refused (ArduPilot takes it as "no signing"). The vehicle then signs everything it sends and drops, counting them,
incoming packets that are unsigned or wrongly signed (RADIO_STATUS excepted, see
:mod:`sitl.mavlink_vehicle.endpoint`). ``--log`` writes the flight's DataFlash log (:mod:`sitl.flightlog`).
The log is written as the vehicle flies (handed to the system at least twice a second), so a killed vehicle leaves
it up to the kill; SIGINT, SIGTERM and SIGHUP stop the vehicle cleanly with the log closed. Exit codes as DESIGN.md:
0 done, 2 bad usage (one line on stderr), 3 lockstep companion lost (10 s of silence after it started the clock),
128 + N stopped by signal N (130 Ctrl-C, 143 SIGTERM, 129 SIGHUP), 1 a bug.

    sitl ardupilot [--bin PATH] [--generator loweheiser|richenpower|none] [--mission M1..M5] --out udp:HOST:PORT
                   [--speedup N] [--duration S] [--workdir DIR] [--params FILE.parm ...] [--instance N] [--seed N]
                   [--physics builtin|plant] [--rate HZ] [--plant-params SET]

runs ArduCopter SITL (``--bin`` or ``$ARDUPILOT_SITL``) as our hexa with the generator's parameters, the battery
setpoint's Lua script and the mission uploaded, its MAVLink bridged to each ``--out`` (SERIAL0, SERIAL1, SERIAL2) on
127.0.0.1, in a network namespace of its own where the machine allows one (:mod:`sitl.ardupilot`). It runs for
``--duration`` simulated seconds (``S / speedup`` of wall time: the firmware keeps its speed-up when the machine
keeps up) or until SIGINT/SIGTERM/SIGHUP, then stops the firmware and prints where ArduPilot's DataFlash log is
(the working folder is kept). ``--physics plant`` flies our plant instead of ArduPilot's hexa model, through
ArduPilot's JSON backend (:mod:`sitl.json_physics`, ``--rate`` frames per simulated second, default 800); the
plant's truth is written to ``plant_truth.csv`` in the working folder and the real-time factor printed;
``--plant-params`` picks that plant (a preset name such as ``variable_speed``, or a TOML file). Exit codes:
0 done, 2 bad usage or an unusable binary (one line), 3 the firmware stopped on its own, 128 + N stopped by signal N.
"""

from __future__ import annotations

import argparse
import importlib
import math
import os
import pathlib
import signal
import sys
import time

os.environ.setdefault("MAVLINK20", "1")


class UsageError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2, no usage dump
        raise UsageError(message)


def _speed(text: str):
    if text == "max":
        return None
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--speed must be a number or 'max', got {text!r}") from None
    if not (v > 0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"--speed must be > 0, got {text!r}")
    return v


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="sitl", description="Simulated hybrid multirotor over MAVLink.")
    sub = p.add_subparsers(dest="command")
    r = sub.add_parser("run", help="serve the simulated vehicle")
    r.add_argument("--mission", help="mission to preload: a name (M1..M5, or ID: an identification flight) or a QGC "
                                     "WPL 110 file (companion plan --format waypoints)")
    r.add_argument("--out", action="append", default=[], metavar="udp:HOST:PORT",
                   help="send to a listening GCS/companion (repeatable); default udp:127.0.0.1:14550")
    clock = r.add_mutually_exclusive_group()
    clock.add_argument("--lockstep", action="store_true", help="advance one period per companion setpoint")
    clock.add_argument("--speed", type=_speed, default=1.0, metavar="N|max", help="real time x N, or max")
    r.add_argument("--duration", type=float, help="simulated seconds to run (default: the mission's duration)")
    r.add_argument("--log", metavar="OUT.bin", help="write a DataFlash log")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--params", metavar="FILE", action="append", default=[],
                   help="vehicle parameters (.parm) or plant parameters (.toml, sitl.model.params); repeatable")
    r.add_argument("--rate", type=float, default=10.0, metavar="HZ", help="control rate, Hz (default 10)")
    start = r.add_mutually_exclusive_group()
    start.add_argument("--auto", action="store_true", help="arm and fly the mission in AUTO at start")
    start.add_argument("--armed-guided", action="store_true",
                       help="start armed in GUIDED (what an operator does before a companion takes over)")
    r.add_argument("--signing-key", metavar="FILE",
                   help="MAVLink 2 signing: 32 raw bytes or 64 hex digits; sign all output, drop unsigned input")
    r.add_argument("--wall-timeout", type=float, help=argparse.SUPPRESS)
    r.add_argument("--plant", default="sitl.plant:Plant", help=argparse.SUPPRESS)  # MODULE:CLASS, for tests
    a = sub.add_parser("ardupilot", help="start real ArduCopter SITL (ArduPilot's firmware) as our hybrid hexa")
    a.add_argument("--bin", metavar="PATH", help="the ArduCopter SITL binary (default: $ARDUPILOT_SITL)")
    a.add_argument("--generator", default="loweheiser", choices=("loweheiser", "richenpower", "none"),
                   help="the simulated hybrid device (default loweheiser)")
    a.add_argument("--mission", help="mission to upload before any client talks: a name (M1..M5, or ID) or a QGC "
                                     "WPL 110 file")
    a.add_argument("--out", action="append", default=[], metavar="udp:HOST:PORT",
                   help="where its MAVLink goes (SERIAL0, then SERIAL1, SERIAL2; repeatable; default "
                        "udp:127.0.0.1:14550)")
    a.add_argument("--speedup", type=_speed, default=1.0, metavar="N", help="ArduPilot's --speedup (default 1)")
    a.add_argument("--duration", type=float, help="simulated seconds to run (default: until stopped)")
    a.add_argument("--workdir", metavar="DIR", help="its working folder (new or empty; default a new temp folder)")
    a.add_argument("--params", metavar="FILE.parm", action="append", default=[],
                   help="more ArduPilot parameter files, loaded after ours (repeatable)")
    a.add_argument("--instance", type=int, default=0, metavar="N", help="ArduPilot's -I N; SYSID_THISMAV N+1")
    a.add_argument("--seed", type=int, default=0, help="the mission's wind seed")
    a.add_argument("--physics", default="builtin", choices=("builtin", "plant"),
                   help="ArduPilot's own hexa model (builtin, default) or our plant through its JSON backend")
    a.add_argument("--rate", type=int, metavar="HZ",
                   help="physics frames per simulated second (ArduPilot's --rate; plant default 800)")
    a.add_argument("--plant-params", metavar="SET",
                   help="with --physics plant: the plant's parameters, a preset (default, variable_speed, ...) or a "
                        "TOML file (sitl.model.params)")
    return p


def read_param_file(path: str) -> dict[str, float]:
    """``NAME VALUE`` / ``NAME,VALUE`` lines (ArduPilot .parm); raises UsageError naming the bad line."""
    out: dict[str, float] = {}
    try:
        with open(path, encoding="utf-8") as f:
            lines = f.readlines()
    except OSError as exc:
        raise UsageError(f"cannot read --params {path}: {exc.strerror}") from None
    for k, line in enumerate(lines, 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.replace(",", " ").split()
        try:
            if len(parts) != 2:
                raise ValueError
            out[parts[0]] = float(parts[1])
        except ValueError:
            raise UsageError(f"{path}:{k}: expected NAME VALUE") from None
    return out


def _load_plant_class(spec: str):
    mod_name, _, cls_name = spec.partition(":")
    try:
        mod = importlib.import_module(mod_name)
    except ImportError as exc:
        raise UsageError(f"plant {mod_name} not available: {exc}") from None
    return getattr(mod, cls_name or "Plant")


def run(args) -> int:
    from infra.cli import Stopped, stop_signals
    from infra.mavlink.signing import load_signing_key
    from sitl.mavlink_vehicle import Clock, MavlinkVehicle, parse_out
    from infra.mavlink.mission import mission_items_from_waypoints
    from sitl.vehicle import Vehicle
    from sitl.vehicle_params import PARAMS

    if not (args.rate > 0 and math.isfinite(args.rate)) or args.rate > 400:
        raise UsageError(f"--rate must be in (0, 400] Hz, got {args.rate}")
    if args.duration is not None and not (args.duration > 0 and math.isfinite(args.duration)):
        raise UsageError(f"--duration must be > 0 s, got {args.duration}")
    outs = args.out or ["udp:127.0.0.1:14550"]
    try:
        outs = [parse_out(o) for o in outs]
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    signing_key = None
    if args.signing_key is not None:
        try:
            signing_key = load_signing_key(args.signing_key)
        except ValueError as exc:
            raise UsageError(f"--signing-key {exc}") from None
    vparams, plant_params = {}, None
    for path in args.params:
        if path.endswith((".parm", ".param", ".params")):
            got = read_param_file(path)
            unknown = sorted(set(got) - set(PARAMS))
            if unknown:
                raise UsageError(f"--params {path}: unknown parameter {unknown[0]}")
            vparams.update(got)
        elif path.endswith(".toml"):
            from sitl.model.params import load_params
            try:
                plant_params = load_params(path)
            except OSError as exc:
                raise UsageError(f"cannot read --params {path}: {exc.strerror}") from None
            except (ValueError, TypeError) as exc:
                raise UsageError(f"--params {path}: {exc}") from None
        else:
            raise UsageError(f"--params {path}: expected a .parm (vehicle) or .toml (plant) file")
    mission = None
    file_items = None
    if args.mission and pathlib.Path(args.mission).is_file():
        # a QGC WPL 110 file (companion plan --format waypoints, a ground station's save): flown as uploaded
        from infra.mavlink.frames import HOME
        from infra.mavlink.mission import local_item_from_wire, read_wpl
        try:
            file_items = [local_item_from_wire(w, HOME, 0.0) for w in read_wpl(args.mission)]
        except OSError as exc:
            raise UsageError(f"--mission {args.mission}: {exc.strerror}") from None
        except ValueError as exc:
            raise UsageError(f"--mission {args.mission}: {exc}") from None
    elif args.mission:
        try:
            from sitl.model.missions import get_mission
        except ImportError:
            raise UsageError("--mission: sitl.model.missions is not available yet") from None
        try:
            mission = get_mission(args.mission, args.seed)
        except (KeyError, ValueError) as exc:
            raise UsageError(f"--mission {args.mission}: {exc}") from None
    elif args.auto:
        raise UsageError("--auto needs --mission")
    plant_cls = _load_plant_class(args.plant)
    kw = {"seed": args.seed}
    if plant_params is not None:
        kw["params"] = plant_params
    if mission is not None and getattr(mission, "wind", None) is not None:
        kw["wind"] = mission.wind
    plant = plant_cls(**kw)
    items = file_items
    if mission is not None:
        items = mission_items_from_waypoints(mission.waypoints, getattr(mission, "altitude_m", None),
                                             getattr(mission, "payload_drop", None))
    vehicle = Vehicle(plant, period_s=1.0 / args.rate, params=vparams, mission=items)
    duration = args.duration if args.duration is not None else getattr(mission, "duration_s", None)
    log = _open_log(args.log, vehicle, args.seed)
    if args.auto:
        vehicle.arm(True)
        vehicle.set_mode("AUTO")
    elif args.armed_guided:
        vehicle.set_mode("GUIDED")
        vehicle.arm(True)
    clock = Clock(speed=None if args.lockstep else args.speed, lockstep=args.lockstep)
    endpoint = MavlinkVehicle(vehicle, outs, clock, signing_key=signing_key)
    endpoint.on_notice = lambda text: (sys.stderr.write(f"sitl: {text}\n"), sys.stderr.flush())
    stopped = None
    with stop_signals() as guard:  # the cleanup inside: a signal then does not cut the log short
        try:
            endpoint.run(duration_s=duration, wall_timeout_s=args.wall_timeout)
        except Stopped as exc:  # SIGINT, SIGTERM, SIGHUP: a clean stop, the log closed whole up to here
            stopped = exc.signum
        finally:
            guard.hold()
            endpoint.close()
            if log is not None:
                log.close()  # also after an error: the log is written as it flies and is kept up to the failure
    stopped = stopped or guard.signum
    s = vehicle.state
    sys.stderr.write(f"sitl: {vehicle.steps} periods, t={s.time_s:.1f} s, mode {vehicle.mode}, "
                     f"fuel used {s.fuel_used_l:.3f} l, rejected {dict(sorted(endpoint.counters.items()))}"
                     + (f", stopped by {signal.Signals(stopped).name}" if stopped else "") + "\n")
    if stopped:
        return 128 + stopped
    if endpoint.link_lost:
        sys.stderr.write("sitl: lockstep companion lost\n")
        return 3
    return 0


def ardupilot(args) -> int:
    from infra.cli import Stopped, stop_signals
    from sitl.ardupilot import ArduPilotError, ArduPilotSITL

    if args.speedup is None:
        raise UsageError("--speedup must be a number")
    if args.duration is not None and not (args.duration > 0 and math.isfinite(args.duration)):
        raise UsageError(f"--duration must be > 0, got {args.duration}")
    plant_params = None
    if args.plant_params is not None:
        if args.physics != "plant":
            raise UsageError("--plant-params needs --physics plant (ArduPilot's own model has no such parameters)")
        from sitl.model.params import params_from_spec
        try:
            plant_params = params_from_spec(args.plant_params)
        except ValueError as exc:
            raise UsageError(f"--plant-params {args.plant_params}: {exc}") from None
    try:
        sim = ArduPilotSITL(args.bin or None, out=args.out or ["udp:127.0.0.1:14550"], generator=args.generator,
                            mission=args.mission, seed=args.seed, speedup=args.speedup, workdir=args.workdir,
                            params_files=args.params, instance=args.instance, physics=args.physics,
                            rate_hz=args.rate, plant_params=plant_params)
    except ArduPilotError as exc:
        raise UsageError(str(exc)) from None
    say = lambda text: (sys.stderr.write(f"sitl: {text}\n"), sys.stderr.flush())  # noqa: E731
    stopped = None
    code = 0
    with stop_signals() as guard:
        try:
            try:
                sim.start()
            except ArduPilotError as exc:
                raise UsageError(str(exc)) from None
            for w in sim.warnings:
                say(f"warning: {w}")
            where = "its own network namespace" if sim.isolated else "this machine's network"
            say(f"ArduCopter SITL {sim.binary} running in {sim.workdir} ({where}), "
                f"MAVLink to {', '.join(args.out or ['udp:127.0.0.1:14550'])}"
                + (f", mission {args.mission} uploaded" if args.mission else "")
                + (f", on our plant (JSON backend, {sim.rate_hz} frames/s)" if args.physics == "plant" else ""))
            end = None if args.duration is None else time.monotonic() + args.duration / args.speedup
            if sim.plant is not None:       # lockstep on our plant: its frames are the clock
                done = lambda: args.duration is not None and sim.plant.t >= args.duration  # noqa: E731
            else:
                done = lambda: end is not None and time.monotonic() >= end  # noqa: E731
            while sim.running() and not done():
                time.sleep(0.05)
            if not sim.running():
                say(f"the firmware stopped on its own (exit code {sim.proc.returncode}; see "
                    f"{sim.workdir / 'arducopter.out'})")
                code = 3
        except Stopped as exc:
            stopped = exc.signum
        finally:
            guard.hold()
            log = sim.stop()
    stopped = stopped or guard.signum
    say(f"ArduPilot's log: {log}" if log is not None else f"no DataFlash log in {sim.workdir / 'logs'}")
    if sim.truth_path is not None:
        say(f"the plant's truth: {sim.truth_path} ({sim.plant.t:.1f} simulated s at "
            f"{sim.plant.real_time_factor():.1f}x real time)")
    if stopped:
        return 128 + stopped
    return code


def _open_log(path, vehicle, seed):
    if not path:
        return None
    from sitl.flightlog import FlightLog

    s = vehicle.state
    battery = getattr(getattr(vehicle.plant, "params", None), "battery", None)
    cap_ah = float(getattr(battery, "capacity_ah", None) or getattr(vehicle.plant, "capacity_ah", 5.0))
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise UsageError(f"--log {path}: no folder {folder}")
    try:
        log = FlightLog(path, params=dict(vehicle.params), seed=seed, live=True).open(float(s.fuel_capacity_l),
                                                                                       cap_ah)
    except OSError as exc:
        raise UsageError(f"--log {path}: {exc.strerror}") from None
    return log.attach(vehicle)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        args = build_parser().parse_args(argv)
        if args.command == "ardupilot":
            return ardupilot(args)
        if args.command != "run":
            raise UsageError("expected a subcommand: run or ardupilot")
        return run(args)
    except UsageError as exc:
        sys.stderr.write(f"sitl: {exc}\n")
        return 2


if __name__ == "__main__":
    sys.exit(main())
