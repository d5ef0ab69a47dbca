"""Issue 15's must-show: ``companion run`` flies real ArduCopter SITL (``sitl ardupilot --generator loweheiser``).

Two firmware runs, both through the command lines a user types:

1. An identification flight: ``companion run --mission M1 --takeoff --policy decentralized`` (the lqr-aware law
   designed on our plant) for part of M1, then the firmware is SIGKILLed mid-flight: the companion must fail safe
   (exit 3, within 5 s of wall time, its summary written). ArduPilot's DataFlash log of that flight is ingested
   (``--mass-kg``: the forces from attitude) with its LOEG/EFI/BAT channels and identified (``logtools identify
   --model hybrid``, exit 0).
2. The whole of M1 with the lateral law designed on that identified model (``--params default --params
   ident.json``): exit 0, the mission flown, the tracking RMS in the summary, the battery setpoint received by our
   Lua script inside ArduPilot (its HBS_W echo on the link, its NVF records and the Script1 servo output in the log).

The firmware runs at ``--speedup 5``; the companion paces its 10 Hz loop on the firmware's clock.
"""

from __future__ import annotations

import json
import os
import time

import numpy as np

from tests.arducopter import arducopter_binary, governed_commands, kill_firmware, log_records, newest_log
from tests.integration.flights import Proc
from tests.net import free_port

os.environ.setdefault("MAVLINK20", "1")

SPEEDUP = 5
#: the lqr-aware law designed on the model identified from ArduCopter's own log tracks M1 within the issue's goal,
#: 2 m. Measured 0.75-0.78 m (the law sending the motion its force gives, (F − D)/m, which ArduCopter's GUIDED
#: integrates, and seeing the raw telemetry); before, as force per unit mass, 2.4-3.3 m with a mean lead of 2.1 m.
TRACKING_IDENTIFIED_M = 2.0


def ardupilot_cmd(port: int, workdir, *extra) -> list[str]:
    return ["-m", "sitl.cli", "ardupilot", "--bin", str(arducopter_binary()), "--generator", "loweheiser",
            "--mission", "M1", "--out", f"udp:127.0.0.1:{port}", "--speedup", str(SPEEDUP), "--workdir",
            str(workdir), *extra]


def companion_cmd(port: int, summary, *extra) -> list[str]:
    return ["-m", "companion.run_cli", "--connect", f"udpin:127.0.0.1:{port}", "--mission", "M1", "--takeoff",
            "--policy", "decentralized", "--summary", str(summary), "--connect-timeout", "90", *extra]


def test_companion_flies_arducopter_fails_safe_and_its_log_identifies(tmp_path, procs, firmware_cleanup):
    import subprocess
    import sys

    from tests.logpaths import REPO

    # --- 1: identification flight, the firmware killed mid-flight ----------------------------------------------
    port = free_port()
    wd1 = tmp_path / "run1"
    firmware_cleanup.append(wd1)
    sitl = Proc(ardupilot_cmd(port, wd1), "sitl ardupilot")
    procs.append(sitl)
    summary1 = tmp_path / "flight1.json"
    comp = Proc(companion_cmd(port, summary1, "--duration", "300"), "companion")
    procs.append(comp)
    assert comp.wait_line("flying decentralized", 150), comp.stderr + sitl.stderr
    # fly until 60 s of the mission are behind (the firmware's clock), then kill the firmware
    t_end = time.monotonic() + 60.0 / SPEEDUP * 1.5 + 10
    while time.monotonic() < t_end and comp.p.poll() is None:
        time.sleep(0.5)
        if time.monotonic() > t_end - 10:
            break
    assert comp.p.poll() is None, "the companion ended before the kill: " + comp.stderr
    killed = kill_firmware(wd1)
    t_kill = time.monotonic()
    assert killed, "the firmware process was not found"
    rc = comp.wait(30)
    failed_after_s = time.monotonic() - t_kill
    assert rc == 3, comp.stderr
    assert failed_after_s < 5.0, f"failsafe {failed_after_s:.1f} s after the kill"
    s1 = json.loads(summary1.read_text())
    assert s1["exit_code"] == 3 and s1["flown_s"] > 30.0, s1["reason"]
    assert s1["battery_transport"] == "named-value" and s1["engine_transport"] == "aux"
    assert 4.0 < s1["vehicle_clock_ratio"] < 6.0                 # paced on the firmware's --speedup 5
    sitl.wait(30)
    log1 = newest_log(wd1)

    # its log: ingest (forces from attitude with our plant's take-off mass) and identify
    ds = tmp_path / "flight1.parquet"
    ident = tmp_path / "ident.json"
    r = subprocess.run([sys.executable, "-m", "logtools.cli", "ingest", str(log1), "--mass-kg", "15", "-o",
                        str(ds), "-q"], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    import pandas as pd
    df = pd.read_parquet(ds)
    for col in ("gen_power_w", "gen_rpm", "fuel_used_l", "fuel_l", "batt_power_w"):   # LOEG, EFI, BAT
        assert df[col].notna().mean() > 0.5, col
    r = subprocess.run([sys.executable, "-m", "logtools.cli", "identify", str(ds), "--model", "hybrid",
                        "--dry-mass-kg", "15", "-o", str(ident), "-q"], cwd=REPO, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    model = json.loads(ident.read_text())
    assert model["params"]["b_x"]["identifiable"] and model["params"]["b_x"]["value"] > 0

    # --- 2: the whole of M1 on the identified model ----------------------------------------------------------
    port = free_port()
    wd2 = tmp_path / "run2"
    firmware_cleanup.append(wd2)
    sitl = Proc(ardupilot_cmd(port, wd2), "sitl ardupilot")
    procs.append(sitl)
    summary2 = tmp_path / "flight2.json"
    comp = Proc(companion_cmd(port, summary2, "--params", "default", "--params", str(ident)), "companion")
    procs.append(comp)
    rc = comp.wait(600)
    s2 = json.loads(summary2.read_text())
    assert rc == 0, (s2.get("reason"), comp.stderr[-2000:])
    assert s2["reason"] == "mission complete" and s2["flown_s"] >= s2["mission_duration_s"] - 1.0
    assert s2["lateral"] == "lqr-aware" and s2["lateral_design_model"] == "identified"
    assert s2["tracking_rms_m"] <= TRACKING_IDENTIFIED_M, s2["tracking_rms_m"]
    # no lag or lead along the travel: sent as force per unit mass the cruise drag feed-forward put the vehicle 2.1 m
    # ahead on average; as motion measured -0.23 m (1 m: four times that, well inside the old error)
    assert abs(s2["tracking_along_mean_m"]) < 1.0, s2["tracking_along_mean_m"]
    # the estimator on the identified model, its noise matched: ArduCopter's velocities are not gated (measured 0 of
    # ~6000 steps; 4995 on our plant's model with a fixed noise)
    assert s2["estimator"]["outliers_by_group"]["vel"] < 0.05 * s2["steps"], s2["estimator"]
    # designed on the model identified from ArduCopter's log, the law tracks better than on our plant's model
    assert s2["tracking_rms_m"] < s1["tracking_rms_m"], (s1["tracking_rms_m"], s2["tracking_rms_m"])
    assert s2["battery_echo_count"] > 100                          # the script answered all flight long
    # ArduPilot sends STATUSTEXT only to a link that heartbeats: the companion's heartbeat brings them
    assert s2["link_counters"].get("statustext", 0) > 0
    sitl.p.send_signal(2)                                          # Ctrl-C: the firmware stopped, the log kept
    assert sitl.wait(60) == 130
    rec = log_records(newest_log(wd2), ("RCOU", "NVF", "ARM", "LOEC"))
    armed = [m for m in rec["RCOU"] if m.C1 > 1100]               # motors running
    pwm = np.array([m.C10 for m in armed], float)                  # SERVO10 = Script1: the converter's input
    active = pwm[pwm != 1000]
    assert active.size > 0.5 * pwm.size, "the battery setpoint output stayed passive"
    assert ((active >= 1100) & (active <= 1900)).all() and np.unique(active).size > 5
    assert any(m.Name == "HBS_W" for m in rec["NVF"])              # the script's report, logged by ArduPilot
    n, gov = governed_commands(rec)                                # the engine governed all flight
    assert n > 100 and gov == n, (n, gov)
    print(json.dumps({"plant_design_tracking_m": s1["tracking_rms_m"], "plant_design_flown_s": s1["flown_s"],
                      "failsafe_after_kill_s": round(failed_after_s, 2), "b_x": model["params"]["b_x"]["value"],
                      "b_y": model["params"]["b_y"]["value"], "identified_design_tracking_m": s2["tracking_rms_m"],
                      "along_mean_m": s2["tracking_along_mean_m"], "estimator": s2["estimator"],
                      "loop_overruns": s2["loop_overruns"], "clock_ratio": s2["vehicle_clock_ratio"],
                      "echo_count": s2["battery_echo_count"], "servo_active_frac": round(active.size / pwm.size, 3),
                      "wall_s": s2["wall_s"]}))                     # the figures of the issue note (pytest -s)
