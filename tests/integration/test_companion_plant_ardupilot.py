"""Issue 16's must-show: real ArduCopter SITL flying our plant (``sitl ardupilot --physics plant``: the rigid body and
powertrain of sitl.model through ArduPilot's JSON backend, our generator on ArduPilot's own Loweheiser driver), and
the closed loop log -> identify -> companion -> vehicle -> log through the firmware's code.

Three firmware runs, each through the command lines a user types, at ``--speedup 10`` (lockstep: the JSON frames are
the clock, so a loaded machine slows the run, it does not change it):

1. The identification flight: ``companion run --mission ID --policy excitation --yaw 0`` (slow seeded legs, the
   battery stepped ±500 W, the heading held so that the airframe's drag axes stay on north/east as identify's model
   has them). Its DataFlash log -> ``logtools ingest --mass-kg 18`` -> ``logtools identify --model hybrid``: b_x, b_y
   within 6 % and γ within 15 % of the plant's (the tolerances of the own-vehicle end-to-end test,
   tests/logtools/test_identify_hybrid.py, with the same reasons).
2. and 3. M1 with ``--policy passive`` and ``--policy decentralized``, the lateral law designed on that identified
   model (``--params default --params ident.json``): exit 0, fuel used, end SOC and tracking in the summary. The
   SOC-corrected fuel ratio decentralized/passive agrees with ``companion evaluate`` on M1 within 1 %.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np

from tests.arducopter import arducopter_binary, governed_commands, log_records, newest_log
from tests.integration.flights import Proc
from tests.logpaths import REPO
from tests.net import free_port

os.environ.setdefault("MAVLINK20", "1")

SPEEDUP = 10
#: tracking of M1 through ArduCopter's GUIDED on our plant, the lqr-aware law designed on the identified model:
#: measured 0.89 m (both policies); 2 m is issue 15's goal for the law through GUIDED
TRACKING_M = 2.0
#: the corrected-fuel ratio decentralized/passive over ArduCopter against companion evaluate's on M1 (the issue's
#: 1 %): measured 1.0043 against 1.0053 (1.0025 when the flights were scored from the end of the climb). A different
#: autopilot flies a different lateral load and the flights start at the takeoff command at the SOC the ground time
#: left (0.797 for evaluate's 0.8). Decentralized's filter starts from the first load: before the takeoff's commands
#: waited for the generator's first power report, a NaN load started it and every setpoint was NaN (a failsafe)
RATIO_TOL = 0.01


def ardupilot_cmd(port: int, workdir, mission: str) -> list[str]:
    return ["-m", "sitl.cli", "ardupilot", "--bin", str(arducopter_binary()), "--physics", "plant", "--generator",
            "loweheiser", "--mission", mission, "--out", f"udp:127.0.0.1:{port}", "--speedup", str(SPEEDUP),
            "--workdir", str(workdir)]


def fly(tmp_path, procs, cleanup, name: str, mission: str, *extra) -> tuple[dict, object]:
    """One firmware run with one companion flight; returns the summary and the firmware's working folder."""
    port = free_port()
    wd = tmp_path / name
    cleanup.append(wd)
    sitl = Proc(ardupilot_cmd(port, wd, mission), "sitl ardupilot")
    procs.append(sitl)
    summary = tmp_path / f"{name}.json"
    comp = Proc(["-m", "companion.run_cli", "--connect", f"udpin:127.0.0.1:{port}", "--mission", mission,
                 "--takeoff", "--summary", str(summary), "--connect-timeout", "90", *extra], "companion")
    procs.append(comp)
    rc = comp.wait(600)
    s = json.loads(summary.read_text())
    assert rc == 0, (name, s.get("reason"), comp.stderr[-2000:], sitl.stderr[-2000:])
    assert s["reason"] == "mission complete" and s["flown_s"] >= s["mission_duration_s"] - 1.0, s["reason"]
    sitl.p.send_signal(2)                                          # Ctrl-C: the firmware stopped, its log kept
    assert sitl.wait(60) == 130, sitl.stderr[-2000:]
    # ArduPilot's Loweheiser driver governed the engine all flight (companion.loop: it arms once GENERATING; armed
    # in IDLE once, a decentralized flight idled at 4800 rpm and drew SOC 0.80 -> 0.67)
    n, gov = governed_commands(log_records(newest_log(wd), ("ARM", "LOEC")))
    assert n > 100 and gov == n, (name, n, gov)
    return s, wd


def test_arducopter_on_our_plant_identifies_and_flies_m1_both_policies(tmp_path, procs, firmware_cleanup):
    from sitl.model import hybrid
    from sitl.model.params import default
    truth = hybrid.model_params(default())

    # --- 1: the identification flight -------------------------------------------------------------------------
    s_id, wd = fly(tmp_path, procs, firmware_cleanup, "id-flight", "ID", "--policy", "excitation", "--yaw", "0")
    assert s_id["yaw"] == 0.0 and s_id["policy"] == "excitation"
    log = newest_log(wd)
    att = log_records(log, ("ATT",))["ATT"]
    yaw = np.array([m.Yaw for m in att if m.TimeUS > 90e6], float)       # after the climb
    yaw = (yaw + 180.0) % 360.0 - 180.0
    assert yaw.size > 100 and np.percentile(np.abs(yaw), 95) < 5.0, np.percentile(np.abs(yaw), 95)
    ds, ident = tmp_path / "ident.parquet", tmp_path / "ident.json"
    r = subprocess.run([sys.executable, "-m", "logtools.cli", "ingest", str(log), "--mass-kg", "18", "-o", str(ds),
                        "-q"], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    r = subprocess.run([sys.executable, "-m", "logtools.cli", "identify", str(ds), "--model", "hybrid", "-o",
                        str(ident), "-q"], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    P = json.loads(ident.read_text())["params"]
    got = {k: P[k]["value"] for k in ("b_x", "b_y", "gamma")}
    want = {"b_x": truth.b_x_n_s_m, "b_y": truth.b_y_n_s_m, "gamma": truth.gamma_kg_j}
    for k, tol in (("b_x", 0.06), ("b_y", 0.06), ("gamma", 0.15)):
        assert abs(got[k] - want[k]) <= tol * want[k], (k, got[k], want[k])

    # --- 2, 3: M1 with both policies, the lateral law designed on the identified model -----------------------------
    flights = {}
    for policy in ("passive", "decentralized"):
        s, _ = fly(tmp_path, procs, firmware_cleanup, policy, "M1", "--policy", policy, "--params", "default",
                   "--params", str(ident))
        assert s["lateral_design_model"] == "identified"
        for key in ("fuel_used_l", "fuel_used_corrected_l", "soc_end", "tracking_rms_m"):
            assert np.isfinite(s[key]), key
        assert s["tracking_rms_m"] <= TRACKING_M, (policy, s["tracking_rms_m"])
        flights[policy] = s
    assert flights["decentralized"]["battery_echo_count"] > 100      # the setpoint reached ArduPilot's Lua script
    ratio_ac = flights["decentralized"]["fuel_used_corrected_l"] / flights["passive"]["fuel_used_corrected_l"]

    csv_path = tmp_path / "evaluate.csv"
    r = subprocess.run([sys.executable, "-m", "companion.cli", "evaluate", "--missions", "M1", "--policies",
                        "passive,decentralized", "--workers", "1", "--no-plots", "--no-cache", "-q", "-o",
                        str(csv_path)], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    import pandas as pd
    ev = pd.read_csv(csv_path).set_index("policy")["fuel_used_corrected_l"]
    ratio_ev = float(ev["decentralized"] / ev["passive"])
    assert abs(ratio_ac - ratio_ev) <= RATIO_TOL, (ratio_ac, ratio_ev)
    print(json.dumps({"identified": got, "truth": want,
                      "ident_tracking_m": s_id["tracking_rms_m"],
                      **{f"{p}_{k}": flights[p][k] for p in flights
                         for k in ("fuel_used_l", "fuel_used_corrected_l", "soc_start", "soc_end", "tracking_rms_m",
                                   "violations_s", "wall_s")},
                      "ratio_arducopter": ratio_ac, "ratio_evaluate": ratio_ev}))   # the issue note's figures
