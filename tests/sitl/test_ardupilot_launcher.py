"""``sitl ardupilot`` / :class:`sitl.ardupilot.ArduPilotSITL`: real ArduCopter SITL started for the user.

The firmware runs in its own network namespace with its MAVLink bridged to UDP on 127.0.0.1; these tests talk to it
with pymavlink as any ground station would: the heartbeat, the uploaded mission downloaded back item by item, our Lua
script loaded by ArduPilot's own interpreter (its HBS_W report and HBS_ parameters), the DataFlash log kept.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time


from tests.arducopter import arducopter_binary
from tests.logpaths import REPO
from tests.net import free_port

os.environ.setdefault("MAVLINK20", "1")


def sitl_cli(*args, timeout=60):
    return subprocess.run([sys.executable, "-m", "sitl.cli", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout)


def test_missing_or_unusable_binary_is_one_line_exit_2(tmp_path):
    env_free = {k: v for k, v in os.environ.items() if k != "ARDUPILOT_SITL"}
    r = subprocess.run([sys.executable, "-m", "sitl.cli", "ardupilot", "--out", "udp:127.0.0.1:14999"], cwd=REPO,
                       capture_output=True, text=True, timeout=60, env=env_free)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "ARDUPILOT_SITL" in r.stderr, r.stderr
    r = sitl_cli("ardupilot", "--bin", str(tmp_path / "nope"), "--out", "udp:127.0.0.1:14999")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "no such file" in r.stderr, r.stderr
    plain = tmp_path / "arducopter"
    plain.write_text("not a program")
    r = sitl_cli("ardupilot", "--bin", str(plain), "--out", "udp:127.0.0.1:14999")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "not an executable" in r.stderr, r.stderr
    r = sitl_cli("ardupilot", "--bin", str(arducopter_binary()), "--out", "udp:10.1.2.3:14550")
    assert r.returncode == 2 and "127.0.0.1" in r.stderr, r.stderr
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "eeprom.bin").write_bytes(b"x")
    r = sitl_cli("ardupilot", "--bin", str(arducopter_binary()), "--out", "udp:127.0.0.1:14999", "--workdir",
                 str(tmp_path / "busy"))
    assert r.returncode == 2 and "new or empty" in r.stderr, r.stderr


def test_a_relative_binary_path_is_made_absolute(tmp_path, monkeypatch):
    # the firmware starts in its own working folder, where a path relative to the user's folder names nothing
    from sitl.ardupilot import find_binary
    (tmp_path / "build").mkdir()
    prog = tmp_path / "build" / "arducopter"
    prog.write_text("#!/bin/sh\n")
    prog.chmod(0o755)
    monkeypatch.chdir(tmp_path)
    found = find_binary("build/arducopter")
    assert found.is_absolute() and found == prog.resolve()


def test_plant_params_want_our_plant_and_a_known_set(tmp_path):
    base = ("ardupilot", "--bin", str(tmp_path / "nope"), "--out", "udp:127.0.0.1:14999")
    r = sitl_cli(*base, "--plant-params", "variable_speed")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "--physics plant" in r.stderr, r.stderr
    r = sitl_cli(*base, "--physics", "plant", "--plant-params", "no_such_set")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "--plant-params no_such_set" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr


def test_framer_cuts_whole_frames_and_drops_junk():
    from pymavlink.dialects.v20 import ardupilotmega as apm

    from sitl.ardupilot import MavlinkFramer
    mav = apm.MAVLink(None, srcSystem=1, srcComponent=1)
    frames = [mav.heartbeat_encode(13, 3, 0, 0, 0).pack(mav), mav.statustext_encode(6, b"hello").pack(mav)]
    stream = b"\x00\x11" + frames[0] + frames[1]
    f = MavlinkFramer()
    got = []
    for k in range(0, len(stream), 7):          # arbitrary cuts, as a terminal delivers bytes
        got += f.feed(stream[k:k + 7])
    assert got == frames and f.junk == 2


def test_ardupilot_starts_with_mission_script_and_log(tmp_path):
    from pymavlink import mavutil

    from sitl.ardupilot import ArduPilotSITL
    port = free_port()
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190)
    sim = ArduPilotSITL(arducopter_binary(), out=f"udp:127.0.0.1:{port}", generator="loweheiser", mission="M1",
                        speedup=10, workdir=tmp_path / "run")
    try:
        sim.start()
        assert sim.mission_items > 300            # M1: home, takeoff, the waypoints and speed changes
        seen = {}
        end = time.monotonic() + 30
        asked = False
        while time.monotonic() < end and not ({"HBS_W", "MISSION_COUNT", "HBS_ENABLE"} <= set(seen)):
            gcs.mav.heartbeat_send(6, 8, 0, 0, 0)
            m = gcs.recv_match(blocking=True, timeout=0.2)
            if m is None:
                continue
            t = m.get_type()
            if t == "HEARTBEAT" and not asked:
                gcs.mav.mission_request_list_send(1, 1, 0)
                gcs.mav.param_request_read_send(1, 1, b"HBS_ENABLE", -1)
                asked = True
            elif t == "MISSION_COUNT":
                seen[t] = m.count
            elif t == "NAMED_VALUE_FLOAT":
                seen[m.name] = m.value
            elif t == "PARAM_VALUE" and m.param_id == "HBS_ENABLE":
                seen["HBS_ENABLE"] = m.param_value
        assert seen.get("MISSION_COUNT") == sim.mission_items     # the upload, read back from the firmware
        assert seen.get("HBS_ENABLE") == 1.0                       # the script's parameter table exists
        assert "HBS_W" in seen                                     # ArduPilot's Lua runs our script
        assert sim.isolated or sim.warnings
    finally:
        log = sim.stop()
        gcs.close()
    assert log is not None and log.stat().st_size > 10_000 and log.parent == tmp_path / "run" / "logs"
    assert (tmp_path / "run" / "scripts" / "hybrid_battery_setpoint.lua").exists()


def test_plant_physics_command_line(tmp_path):
    """--physics plant: the JSON model, the frame rate, plant.parm after the generator's files (ours for the
    Loweheiser: plant_loweheiser.parm and our device, not ArduPilot's simulation); bad choices are one line,
    exit 2."""
    from sitl.ardupilot import ArduPilotError, ArduPilotSITL, PARAMS_DIR
    sim = ArduPilotSITL(arducopter_binary(), generator="loweheiser", physics="plant", workdir=tmp_path / "w")
    sim.workdir.mkdir()
    cmd = sim.command()
    assert cmd[cmd.index("--model") + 1] == "JSON:127.0.0.1" and cmd[cmd.index("--rate") + 1] == "800"
    defaults = cmd[cmd.index("--defaults") + 1].split(",")
    order = [defaults.index(str(PARAMS_DIR / f)) for f in ("loweheiser.parm", "plant_loweheiser.parm", "plant.parm")]
    assert order == sorted(order) and order[-1] < defaults.index(str(sim.workdir / "run.parm"))
    assert sim.plant is not None and sim.plant.frames == 0 and sim.own_generator
    builtin = ArduPilotSITL(arducopter_binary(), workdir=tmp_path / "b")
    builtin.workdir.mkdir()
    cmd = builtin.command()
    assert cmd[cmd.index("--model") + 1] == "hexa" and "--rate" not in cmd and builtin.plant is None
    for bad in ({"physics": "gazebo"}, {"physics": "plant", "rate_hz": 10}, {"physics": "plant", "rate_hz": 400.5}):
        try:
            ArduPilotSITL(arducopter_binary(), **bad)
        except ArduPilotError as exc:
            assert "\n" not in str(exc)
        else:
            raise AssertionError(f"{bad} accepted")
    r = sitl_cli("ardupilot", "--bin", str(arducopter_binary()), "--physics", "plant", "--rate", "5")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "--rate" in r.stderr, r.stderr
