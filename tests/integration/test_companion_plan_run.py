"""Issue 17's flight over MAVLink: ``companion plan`` writes plan.json, ``companion run --plan`` flies its planned
mission as the GUIDED reference against a vehicle, and the summary compares the flown SOC-corrected fuel with the
plan's prediction (the issue: within 2 % over MAVLink). On our vehicle in lockstep (``sitl run --lockstep``, M1 at
the plan's speeds and as given, on the default and the variable-speed plant); on real ArduCopter SITL flying our
variable-speed plant, in a test that needs its binary.
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np

from tests.arducopter import arducopter_binary, governed_commands, log_records, newest_log
from tests.integration.flights import Proc
from tests.logpaths import REPO
from tests.net import free_port

#: flown SOC-corrected fuel against the plan's prediction, %: the issue's bound over MAVLink. Measured: -1.26 on our
#: vehicle (default plant), -1.62 on it and -1.20 on ArduCopter flying our variable-speed plant (the loop's own
#: GUIDED targets make less of the catch-up and overshoot the prediction's cascade flies: docs/planning.md)
PLAN_TOL_PCT = 2.0


def _plan(tmp_path, mission="M1", *extra) -> tuple[dict, object]:
    out = tmp_path / "plan.json"
    r = subprocess.run([sys.executable, "-m", "companion.cli", "plan", "--mission", mission, "-o", str(out), "-q",
                        *extra], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    return json.loads(out.read_text()), out


def _fly_ours(tmp_path, procs, name, *extra, sitl_extra=()) -> dict:
    port = free_port()
    sitl = Proc(["-m", "sitl.cli", "run", "--mission", "M1", "--lockstep", "--out", f"udp:127.0.0.1:{port}",
                 "--duration", "700", "--wall-timeout", "120", *sitl_extra], "sitl run")
    procs.append(sitl)
    summary = tmp_path / f"{name}.json"
    comp = Proc(["-m", "companion.run_cli", "--connect", f"udpin:127.0.0.1:{port}", "--lockstep", "--takeoff",
                 "--policy", "passive", "--summary", str(summary), "--connect-timeout", "20", *extra], "companion")
    procs.append(comp)
    rc = comp.wait(180)
    s = json.loads(summary.read_text())
    assert rc == 0, (name, s.get("reason"), comp.stderr[-2000:])
    assert s["reason"] == "mission complete", s["reason"]
    return s


def test_plan_flown_over_mavlink_on_our_vehicle_matches_its_prediction_and_saves(tmp_path, procs):
    plan, path = _plan(tmp_path)
    pred = plan["predicted"]["planned"]
    s = _fly_ours(tmp_path, procs, "planned", "--plan", str(path))
    assert s["mission_source"] == "plan" and s["mission"] == "M1"
    assert abs(s["flown_s"] - pred["duration_s"]) <= 0.2                       # the planned mission's length
    # flown with companion run's default lateral law, compared with the plan's prediction for it
    assert s["plan_prediction_lateral"] == "lqr-aware"
    assert s["plan_predicted_fuel_corrected_l"] == pred["fuel_corrected_lqr_aware_l"]
    assert abs(s["plan_flown_vs_predicted_pct"]) <= PLAN_TOL_PCT, s["plan_flown_vs_predicted_pct"]
    nominal = _fly_ours(tmp_path, procs, "nominal", "--mission", "M1")
    saved = 100.0 * (1.0 - s["fuel_used_corrected_l"] / nominal["fuel_used_corrected_l"])
    assert saved >= 10.0, saved                                                  # the goal, time free
    print(json.dumps({"ours_plan_flown_vs_predicted_pct": s["plan_flown_vs_predicted_pct"],
                      "ours_saved_vs_nominal_pct": saved, "ours_planned_tracking_m": s["tracking_rms_m"]}))


def test_a_variable_speed_plan_over_mavlink_on_our_vehicle_matches_its_own_governor_prediction(tmp_path, procs):
    # our vehicle takes the engine command as ArduPilot's generator aux function (no speed, as stock ArduPilot's
    # drivers): genset-plan flies without the plan's set points, its generator setpoint goes as HBS_GEN, and the
    # summary compares with the plan's prediction on the engine's own schedule. Measured -1.62 % (real ArduCopter
    # flying our variable-speed plant, by hand: -1.22 %)
    plan, path = _plan(tmp_path, "M1", "--plant-params", "variable_speed")
    pred = plan["predicted"]["planned"]
    toml = tmp_path / "vs.toml"
    toml.write_text('preset = "variable_speed"\n')
    s = _fly_ours(tmp_path, procs, "vs", "--plan", str(path), "--params", "variable_speed", "--policy",
                  "genset-plan", sitl_extra=("--params", str(toml)))
    assert s["engine_transport"] == "aux" and s["generator_fields"] == "spec"
    assert s["plan_prediction"] == "own-governor"
    assert s["plan_prediction_lateral"] == "lqr-aware"
    assert s["plan_predicted_fuel_corrected_l"] == pred["fuel_corrected_own_governor_lqr_aware_l"]
    assert s["generator_setpoints_sent"] == s["battery_setpoints_sent"] > 4000      # one per period, 0.1 s
    assert abs(s["plan_flown_vs_predicted_pct"]) <= PLAN_TOL_PCT, s["plan_flown_vs_predicted_pct"]
    print(json.dumps({"ours_variable_speed_plan_flown_vs_predicted_pct": s["plan_flown_vs_predicted_pct"]}))


def test_plan_refused_with_one_line(tmp_path, capsys):
    from companion.run_cli import main
    plan, path = _plan(tmp_path)
    summary = tmp_path / "s.json"
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"format": "something else"}))
    for argv, says in ((["--plan", str(tmp_path / "none.json")], "--plan"),
                       (["--plan", str(bad)], "not a plan"),
                       (["--plan", str(path), "--mission", "M4"], "plans mission M1")):
        assert main(["--connect", "udpin:127.0.0.1:14550", "--policy", "passive", "--summary", str(summary),
                     *argv]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and says in err and "Traceback" not in err, err
        assert not summary.exists()


def test_a_variable_speed_plan_flown_through_arducopter_on_our_plant(tmp_path, procs, firmware_cleanup):
    # real ArduCopter on our variable-speed plant (sitl ardupilot --plant-params variable_speed) flying the plan's
    # speeds with genset-plan over stock firmware: GENERATOR_STATUS read as its Loweheiser driver fills it, the
    # generator setpoint through the Lua script's second output (SERVO11, in ArduPilot's own log), no speed set point
    # (the aux function) and the plan's own-governor prediction. Measured -1.20 % (+8.0 % before the three were
    # done). The default plant's plan flown the same way with `passive` read -1.13 % (this file's test until this
    # flight replaced it: one ArduCopter plan flight in CI, this one, which flies the genset plan as well)
    plan, path = _plan(tmp_path, "M1", "--plant-params", "variable_speed")
    pred = plan["predicted"]["planned"]
    port = free_port()
    wd = tmp_path / "firmware"
    firmware_cleanup.append(wd)
    sitl = Proc(["-m", "sitl.cli", "ardupilot", "--bin", str(arducopter_binary()), "--physics", "plant",
                 "--plant-params", "variable_speed", "--generator", "loweheiser", "--mission", "M1", "--out",
                 f"udp:127.0.0.1:{port}", "--speedup", "10", "--workdir", str(wd)], "sitl ardupilot")
    procs.append(sitl)
    summary = tmp_path / "arducopter_vs.json"
    comp = Proc(["-m", "companion.run_cli", "--connect", f"udpin:127.0.0.1:{port}", "--takeoff", "--policy",
                 "genset-plan", "--params", "variable_speed", "--plan", str(path), "--summary", str(summary),
                 "--connect-timeout", "90"], "companion")
    procs.append(comp)
    rc = comp.wait(400)
    s = json.loads(summary.read_text())
    assert rc == 0, (s.get("reason"), comp.stderr[-2000:], sitl.stderr[-2000:])
    assert s["reason"] == "mission complete" and s["mission_source"] == "plan"
    assert s["generator_fields"] == "loweheiser" and s["engine_transport"] == "aux"
    assert s["plan_prediction"] == "own-governor"
    assert s["plan_prediction_lateral"] == "lqr-aware"
    assert s["plan_predicted_fuel_corrected_l"] == pred["fuel_corrected_own_governor_lqr_aware_l"]
    assert abs(s["plan_flown_vs_predicted_pct"]) <= PLAN_TOL_PCT, s["plan_flown_vs_predicted_pct"]
    # measured 0.22 m (1.41 m before the law sent ArduCopter motion instead of force per unit mass)
    assert s["tracking_rms_m"] <= 2.0, s["tracking_rms_m"]
    sitl.p.send_signal(2)
    assert sitl.wait(60) == 130
    rec = log_records(newest_log(wd), ("RCOU", "ARM", "LOEC"))
    n, gov = governed_commands(rec)                                # the engine governed all flight
    assert n > 100 and gov == n, (n, gov)
    armed = [m for m in rec["RCOU"] if m.C1 > 1100]               # motors running
    gen = np.array([m.C11 for m in armed], float)                  # SERVO11 = Script2: the generator setpoint
    held = gen[gen != 1000]
    assert held.size > 0.5 * gen.size, "the generator setpoint output stayed at none"
    # 1100..1900 us = 0..4000 W: the flight's generator power, about 1100-1900 W (1375-1575 us), varying
    assert ((held > 1100) & (held < 1900)).all() and np.unique(held).size > 20
    print(json.dumps({"arducopter_variable_speed_plan_flown_vs_predicted_pct": s["plan_flown_vs_predicted_pct"],
                      "arducopter_variable_speed_tracking_m": s["tracking_rms_m"]}))


def _waypoints_plan(tmp_path):
    out = tmp_path / "m1.waypoints"
    r = subprocess.run([sys.executable, "-m", "companion.cli", "plan", "--mission", "M1", "--format", "waypoints",
                        "--no-bound", "-o", str(out), "-q"], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    from infra.mavlink.mission import read_wpl
    return out, read_wpl(out)


def _download(port: int):
    from companion.link import Link
    link = Link(f"udpin:127.0.0.1:{port}").open()
    try:
        assert link.wait_heartbeat(60.0)
        return link.download_mission(timeout_s=2.0, retries=5)
    finally:
        link.close()


def _speeds(items):
    from infra.mavlink.commands import CMD_DO_CHANGE_SPEED
    return [round(w.param2, 3) for w in items if w.command == CMD_DO_CHANGE_SPEED]


def test_the_plan_as_a_mission_file_loads_into_our_vehicle(tmp_path, procs):
    """``companion plan --format waypoints`` → ``sitl run --mission FILE``: a download gives the file's items back
    (the same commands, DO_CHANGE_SPEED speeds the plan's per leg)."""
    path, items = _waypoints_plan(tmp_path)
    port = free_port()
    procs.append(Proc(["-m", "sitl.cli", "run", "--mission", str(path), "--lockstep", "--out", f"udp:127.0.0.1:{port}",
                       "--duration", "30", "--wall-timeout", "60"], "sitl run"))
    got = _download(port)
    assert [w.command for w in got] == [w.command for w in items]
    assert _speeds(got) == _speeds(items) and max(_speeds(items)) > 10.0       # the plan's 16 m/s straights
    bad = tmp_path / "bad.waypoints"
    bad.write_text("QGC WPL 110\n0\t1\t0\t16\n")
    r = subprocess.run([sys.executable, "-m", "sitl.cli", "run", "--mission", str(bad), "--duration", "1"], cwd=REPO,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "line 2" in r.stderr and r.stderr.count("\n") == 1, r.stderr


def test_the_plan_as_a_mission_file_loads_into_arducopter(tmp_path, firmware_cleanup):
    """The same file uploaded to real ArduCopter SITL by ``sitl ardupilot --mission FILE``, and downloaded back."""
    from sitl.ardupilot import ArduPilotSITL
    path, items = _waypoints_plan(tmp_path)
    port = free_port()
    wd = tmp_path / "firmware"
    firmware_cleanup.append(wd)
    sitl = ArduPilotSITL(arducopter_binary(), out=f"udp:127.0.0.1:{port}", mission=str(path), speedup=5,
                         workdir=wd)
    with sitl:
        assert sitl.mission_items == len(items)
        got = _download(port)
    assert [w.command for w in got] == [w.command for w in items]
    assert _speeds(got) == _speeds(items)
