"""`companion run` stopped by a signal mid-flight (issue 14, item 2): before it exits, the battery goes back to the
passive bus and LOITER is asked; the summary and the Rerun recording are written; the exit code is 128 + the
signal's number.

The companion runs in this process (the signal is sent to it from inside its own battery-setpoint call, i.e. in the
middle of a control step, wherever that is); the vehicle is a real `sitl run` in lockstep, logging, so its own log
tells what it was asked to do.
"""

from __future__ import annotations

import json
import math
import os
import signal

os.environ.setdefault("MAVLINK20", "1")

import pytest  # noqa: E402
from pymavlink import DFReader  # noqa: E402

from companion.link import Link  # noqa: E402
from companion.run_cli import main  # noqa: E402
from infra.mavlink.commands import CMD_DO_SET_MODE, COPTER_MODES  # noqa: E402
from tests.integration.flights import Proc, vehicle  # noqa: E402
from tests.logtools.test_dashboard import read_rrd, scalars  # noqa: E402
from tests.net import free_port  # noqa: E402

STEPS_BEFORE_SIGNAL = 20  # 2 s of flight at 10 Hz


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP])
def test_a_signal_mid_flight_hands_back_and_writes_everything(tmp_path, procs, monkeypatch, sig):
    port = free_port()
    vlog = tmp_path / "vehicle.bin"
    v = Proc(vehicle(port, 60.0, "--lockstep", "--log", str(vlog), wall_timeout=60), "vehicle")
    procs.append(v)
    sent: list[float] = []
    commands: list[tuple] = []
    real_send, real_cmd = Link.send_battery_setpoint, Link.command_nowait

    def send(self, power_w, soc=None):
        value = real_send(self, power_w, soc)
        sent.append(value)
        if len(sent) == STEPS_BEFORE_SIGNAL:
            os.kill(os.getpid(), sig)  # handled at once, in this (the main) thread: mid-step
        return value

    def command(self, cmd, params=()):
        commands.append((cmd, tuple(params)))
        return real_cmd(self, cmd, params)

    monkeypatch.setattr(Link, "send_battery_setpoint", send)
    monkeypatch.setattr(Link, "command_nowait", command)
    summary, rrd = tmp_path / "s.json", tmp_path / "flight.rrd"
    before = signal.getsignal(sig)
    rc = main(["--connect", f"udpin:127.0.0.1:{port}", "--policy", "decentralized", "--mission", "M1",
               "--duration", "60", "--lockstep", "--summary", str(summary), "--connect-timeout", "20",
               "--rerun-save", str(rrd)])
    assert signal.getsignal(sig) is before, "the companion's handlers are gone once it returns"
    assert rc == 128 + sig
    s = json.loads(summary.read_text())
    assert s["exit_code"] == 128 + sig
    assert s["reason"] == f"stopped by {signal.Signals(sig).name}: battery back to passive, LOITER asked"
    assert STEPS_BEFORE_SIGNAL - 1 <= s["steps"] <= STEPS_BEFORE_SIGNAL
    # the hand-back: the last battery setpoint is "passive" (NaN on the wire), then LOITER is asked, once
    assert len(sent) == STEPS_BEFORE_SIGNAL + 1 and math.isnan(sent[-1]) and all(map(math.isfinite, sent[:-1]))
    assert commands[-1] == (CMD_DO_SET_MODE, (1, COPTER_MODES["LOITER"]))
    # the recording was closed properly: it reads back, with every step flown
    _, _, chunks, _ = read_rrd(rrd)
    t, soc = scalars(chunks, "/battery/soc/policy")
    assert soc.size == s["steps"]
    # and the vehicle did go to LOITER: it says so when it is stopped too (in lockstep it steps no more, so its log
    # has no period in LOITER to record)
    v.p.send_signal(signal.SIGTERM)
    assert v.wait(timeout=20) == 143, v.stderr
    assert "mode LOITER" in v.stderr.strip().splitlines()[-1], v.stderr
    modes = []
    log = DFReader.DFReader_binary(str(vlog))
    while (m := log.recv_match(type="MODE")) is not None:
        modes.append(m.ModeNum)
    assert modes and modes[-1] in (COPTER_MODES["GUIDED"], COPTER_MODES["LOITER"]), modes


def test_a_killed_companion_leaves_its_recording_up_to_the_kill(tmp_path, procs):
    """SIGKILL to a real-time `companion run --rerun-save F.rrd` mid-flight: F.rrd is there and reads back (without
    the footer a clean close writes) with the steps flown until about a second before the kill."""
    from tests.integration.flights import companion

    port = free_port()
    procs.append(Proc(vehicle(port, 60.0, "--speed", "1", wall_timeout=60), "vehicle"))
    rrd = tmp_path / "flight.rrd"
    c = Proc(companion(port, "decentralized", 60.0, tmp_path / "s.json", "--rerun-save", str(rrd)), "companion")
    procs.append(c)
    assert c.wait_line("flying decentralized", timeout=40), c.stderr
    import time
    time.sleep(3.0)                                   # about 30 steps at 10 Hz
    os.kill(c.p.pid, signal.SIGKILL)
    c.wait(timeout=10)
    assert rrd.exists()
    _, _, chunks, _ = read_rrd(rrd)
    t, soc = scalars(chunks, "/battery/soc/policy")
    assert soc.size >= 15, soc.size                   # 3 s flown, less Rerun's batching and a second of slack
