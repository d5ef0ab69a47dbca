"""``sitl run`` (with its default plant, ``sitl.plant:Plant``): usage errors exit 2 with one line, ``--log`` writes a
DataFlash log, a mission flown at max speed exits 0."""

from __future__ import annotations

import os
import subprocess
import sys

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from sitl.cli import main  # noqa: E402
from tests.logpaths import REPO  # noqa: E402
from tests.net import free_port  # noqa: E402


def test_cli_usage_errors_exit_2(capsys):
    for argv in ([], ["run", "--speed", "fast"], ["run", "--out", "tcp:1.2.3.4"], ["run", "--rate", "0"],
                 ["run", "--lockstep", "--speed", "2"], ["run", "--auto"], ["run", "--mission", "M9"],
                 ["run", "--params", "/nonexistent.parm"], ["run", "--params", "x.json"],
                 ["run", "--log", "/nonexistent/folder/x.bin"]):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("sitl: "), (argv, err)


def test_cli_log_hook_writes_a_dataflash_log(tmp_path):
    out = tmp_path / "flight.bin"
    assert main(["run", "--mission", "M4", "--auto", "--speed", "max", "--duration", "20",
                 "--out", f"udp:127.0.0.1:{free_port()}", "--log", str(out), "--wall-timeout", "15"]) == 0
    log = mavutil.mavlink_connection(str(out))
    modes, pos = [], 0
    while (m := log.recv_match(type=["MODE", "POS"])) is not None:
        if m.get_type() == "MODE":
            modes.append(m.Mode)
        else:
            pos += 1
    # STABILIZE at boot, again on arming (as ArduCopter logs it), then AUTO; one POS per 0.1 s period
    assert modes == [0, 0, 3] and pos == 200


def test_cli_runs_a_mission_at_max_speed_and_exits_0(tmp_path):
    port = free_port()
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255)
    try:
        parm = tmp_path / "v.parm"
        parm.write_text("# test\nWPNAV_SPEED,800\n")
        toml = tmp_path / "plant.toml"
        toml.write_text('preset = "large_battery"\n')
        out = subprocess.run([sys.executable, "-m", "sitl.cli", "run", "--mission", "M4", "--auto", "--speed", "max",
                              "--duration", "120", "--params", str(parm), "--params", str(toml),
                              "--out", f"udp:127.0.0.1:{port}", "--wall-timeout", "15"],
                             cwd=REPO, capture_output=True, text=True, timeout=30)
        assert out.returncode == 0, out.stderr
        # all 120 s of simulated time flown inside --wall-timeout 15 (which would have cut the run short): this
        # replaces a wall-clock bound on the whole subprocess, which a stalled or shared machine could exceed
        assert "t=120.0" in out.stderr
        hb = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=2)
        assert hb is not None and hb.autopilot == mavutil.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
    finally:
        gcs.close()
