"""Hostile traffic at both ends of a link (issue 14): while the companion flies the vehicle in real time, a third
process (tests/integration/hostile_sender.py) sends for 4 s, at about 2000 datagrams a second to each end, random
bytes, MAVLink 1 and 2 frames with NaN/±inf/huge values, commands and setpoints addressed to other systems or
components, frames from other system ids, truncated and oversized frames. To the companion it arrives from the
vehicle's own address (through a router that merges a radio's traffic); to the vehicle, straight to its socket.

Must hold: neither process crashes (no traceback; the companion ends 0, or 3 when the injected telemetry trips a
failsafe, which is the safe answer on an unsigned link); the vehicle obeys none of the commands (still GUIDED and
armed, its clock running; or in LOITER when the companion's own failsafe asked for it and the request got through); every setpoint the companion sent is finite and inside the vehicle's limits; both count
what they dropped.
"""

from __future__ import annotations

import ast
import json
import signal
import subprocess
import sys
import time

import pytest

from infra.mavlink.commands import COPTER_MODES
from tests.integration.flights import PY, Proc, _SetpointRecorder, check_setpoints, companion, m1_limits, vehicle
from tests.integration.relay import Router
from tests.logpaths import REPO
from tests.net import free_port

HOSTILE_S = 4.0


@pytest.mark.parametrize("signed", [True, False], ids=["signed", "unsigned"])
def test_hostile_traffic_at_both_ends_is_survived_and_counted(tmp_path, procs, signed):
    key = []
    if signed:
        keyf = tmp_path / "k.key"
        keyf.write_bytes(bytes(range(1, 33)))
        key = ["--signing-key", str(keyf)]
    cport = free_port()
    rec = _SetpointRecorder()
    hostile_port = free_port()
    with Router(cport, ("127.0.0.1", hostile_port), inspect=rec) as router:
        summary = tmp_path / "s.json"
        c = Proc(companion(cport, "decentralized", 12.0, summary, *key), "companion")
        procs.append(c)
        v = Proc(vehicle(router.port, 60.0, "--speed", "1", *key, wall_timeout=60), "vehicle")
        procs.append(v)
        assert c.wait_line("flying decentralized", timeout=40), c.stderr
        assert router.vehicle is not None
        hostile = subprocess.run([PY, "-m", "tests.integration.hostile_sender", "--to", f"127.0.0.1:{router.port}",
                                  "--to", f"{router.vehicle[0]}:{router.vehicle[1]}", "--seconds", str(HOSTILE_S),
                                  "--seed", "3"], cwd=REPO, capture_output=True, text=True, timeout=60)
        assert hostile.returncode == 0, hostile.stderr
        sent = json.loads(hostile.stdout)
        rc = c.wait(timeout=60)
        assert v.p.poll() is None, "the vehicle is still running: " + v.stderr
        time.sleep(0.5)
        v.p.send_signal(signal.SIGTERM)
        vrc = v.wait(timeout=20)
    assert sent["datagrams"] > 2000 and len(sent["by_kind"]) == 9, sent
    # the companion: no crash; it said why it ended and wrote its summary
    assert "Traceback" not in c.stderr, c.stderr
    s = json.loads(summary.read_text())
    counters = s["link_counters"]
    if signed:   # nothing hostile is signed with the key: all of it dropped, and the flight flown to its end
        assert rc == 0 and s["steps"] >= 115, (rc, s["steps"], s["reason"])  # 12 s at 10 Hz in real time
        assert counters.get("bad_signature", 0) > 1000, counters
    else:        # injected telemetry (a clock going back, absurd positions) is a failsafe: exit 3, at once
        assert rc in (0, 3), (rc, c.stderr)
        assert counters.get("bad_data", 0) > 0 and counters.get("other_system", 0) > 0, counters
    # every setpoint it sent: finite and inside the limits (the recorder decodes what left the companion)
    assert len(rec.targets) > 0
    check_setpoints(rec, m1_limits())
    # the vehicle: no crash, nothing obeyed, and its own count of what it refused
    assert vrc == 143 and "Traceback" not in v.stderr, v.stderr
    last = v.stderr.strip().splitlines()[-1]
    # GUIDED: no hostile RTL, LAND or mode change obeyed. Or, once the injected telemetry tripped the companion's
    # failsafe (exit 3), LOITER, which that failsafe asks for once without waiting (companion.loop). In the flood the
    # request usually does not take (5 runs of 5 on 2026-12-25 ended in GUIDED with LOITER sent: a datagram among
    # ~2000 a second may be dropped by the vehicle's socket), but in that day's fresh-clone run it did
    asked_loiter = rc == 3 and COPTER_MODES["LOITER"] in rec.modes
    assert "mode GUIDED" in last or (asked_loiter and "mode LOITER" in last), (last, rc, rec.modes)
    refused = ast.literal_eval(last.split("rejected ", 1)[1].split("}", 1)[0] + "}")  # the dict it prints
    assert refused.get("other_system", 0) > 100 or refused.get("unsigned", 0) + refused.get("bad_signature", 0) > 100, \
        last
    print(f"\nhostile: sent {sent}; companion exit {rc}, counters {counters}; vehicle refused {refused}",
          file=sys.stderr)
