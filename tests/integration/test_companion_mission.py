"""``companion run`` gaps of the issue, over real UDP on 127.0.0.1: the mission downloaded from the vehicle
(``--mission vehicle``), an identified ``params.json`` for the lateral laws, and a vehicle restart mid-flight.

``sitl run --mission M1`` serves its preloaded mission to a download (as ArduPilot stores it); a vehicle with no
mission makes the companion refuse (exit 2, "no mission"); the test also uploads M1 with the mission protocol as a
ground station would, and downloads it back.

Every subprocess has a wall-clock bound and is killed by its pid at teardown.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
import time

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

from companion.link import Link  # noqa: E402
from infra.mavlink.mission import MissionWireItem  # noqa: E402
from tests.integration.flights import (Proc, _SetpointRecorder, check_setpoints, companion,  # noqa: E402
                                       m1_limits, vehicle)
from tests.integration.relay import LossyRelay  # noqa: E402
from tests.net import free_port  # noqa: E402


# ------------------------------------------------------------------------------------ 1. --mission vehicle
def test_mission_from_vehicle_reproduces_m1_and_flies(tmp_path, procs, capsys):
    from companion.mission_plan import mission_from_items, mission_wire_items
    from companion.run_cli import main
    from sitl.model import missions as ms
    # a vehicle with no mission has nothing to download: refused, exit 2, one line, nothing written
    port0 = free_port()
    procs.append(Proc(["-m", "sitl.cli", "run", "--out", f"udp:127.0.0.1:{port0}", "--lockstep", "--duration", "60",
                       "--wall-timeout", "60"], "vehicle-without-mission"))
    s_none = tmp_path / "none.json"
    rc = main(["--connect", f"udpin:127.0.0.1:{port0}", "--policy", "passive", "--mission", "vehicle", "--lockstep",
               "--duration", "60", "--summary", str(s_none), "--connect-timeout", "20"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "no mission" in err and "Traceback" not in err, err
    assert not s_none.exists()
    port = free_port()
    procs.append(Proc(vehicle(port, 60.0, "--lockstep", wall_timeout=60), "vehicle"))
    m1 = ms.get_mission("M1", 0)
    link = Link(f"udpin:127.0.0.1:{port}").open()
    try:
        assert link.wait_heartbeat(10.0)
        link.request_message("HOME_POSITION")
        assert link.wait_for(lambda: link.home is not None, 2.0)
        # the mission `sitl run --mission M1` preloaded, downloaded as a ground station would: the same reference
        pre = mission_from_items(link.download_mission(), link.home)
        worst_pre = max(float(np.linalg.norm(ms.reference(pre, t)[0] - ms.reference(m1, t)[0]))
                        for t in np.arange(0.0, ms.path_time_s(m1) + 5.0, 0.25))
        assert worst_pre < 0.5, worst_pre
        assert [w.speed_m_s for w in pre.waypoints] == [w.speed_m_s for w in m1.waypoints]
        # upload M1 (home, NAV_TAKEOFF, DO_CHANGE_SPEED + NAV_WAYPOINT in MAV_FRAME_GLOBAL_RELATIVE_ALT_INT) and
        # download it back
        sent = mission_wire_items(m1)
        link.upload_mission(sent)
        got = link.download_mission()
        link.request_message("HOME_POSITION")
        assert link.wait_for(lambda: link.home is not None, 2.0)
        home = link.home
    finally:
        link.close()
    assert [(i.seq, i.frame, i.command) for i in got] == [(i.seq, i.frame, i.command) for i in sent]
    assert {i.command for i in got} >= {16, 22, 178} and got[1].frame == 6
    m = mission_from_items(got, home)
    assert len(m.waypoints) == len(m1.waypoints) and m.altitude_m == pytest.approx(10.0)
    assert [w.speed_m_s for w in m.waypoints] == [w.speed_m_s for w in m1.waypoints]
    assert [w.hold_s for w in m.waypoints] == [w.hold_s for w in m1.waypoints]
    assert ms.path_time_s(m) == pytest.approx(ms.path_time_s(m1), abs=0.05)
    assert m.duration_s == math.ceil(ms.path_time_s(m1) + 10.0) and not np.any(m.wind.mean_ned_m_s)
    worst = max(float(np.linalg.norm(ms.reference(m, t)[0] - ms.reference(m1, t)[0]))
                for t in np.arange(0.0, ms.path_time_s(m1) + 5.0, 0.25))
    assert worst < 0.5, worst
    # and fly 60 s of it with the companion's own download
    summary = tmp_path / "vehicle.json"
    c = Proc(["-m", "companion.run_cli", "--connect", f"udpin:127.0.0.1:{port}", "--policy", "decentralized",
              "--mission", "vehicle", "--lockstep", "--duration", "60", "--summary", str(summary),
              "--connect-timeout", "20"], "companion")
    procs.append(c)
    assert c.wait(timeout=60) == 0, c.stderr
    assert "Traceback" not in c.stderr
    s = json.loads(summary.read_text())
    print(f"\n--mission vehicle: {s['steps']} steps, tracking RMS {s['tracking_rms_m']:.2f} m, "
          f"worst reference difference {worst * 100:.1f} cm")
    assert s["mission"] == "vehicle" and s["mission_source"] == "vehicle" and s["steps"] == 600
    assert s["mission_duration_s"] == m.duration_s
    assert s["tracking_rms_m"] < 2.0


def test_mission_conversion_local_frame_payload_and_refusals():
    from companion.mission_plan import MissionError, mission_from_items, mission_wire_items
    from sitl.model import missions as ms
    m4 = ms.get_mission("M4", 0)
    items = mission_wire_items(m4)
    assert 211 in {i.command for i in items}
    m = mission_from_items(items, payload_kg=3.0)
    assert m.payload_drop == (1, 3.0)
    assert ms.payload_release_time_s(m) == pytest.approx(ms.payload_release_time_s(m4), abs=0.01)
    for t in np.arange(0.0, m4.duration_s, 1.0):
        assert np.linalg.norm(ms.reference(m, t)[0] - ms.reference(m4, t)[0]) < 0.05
    # MAV_FRAME_LOCAL_NED, no DO_CHANGE_SPEED (default speed), a takeoff leg, a hold and a LAND ending the path
    local = [MissionWireItem(0, 0, 16), MissionWireItem(1, 1, 22, z=-20.0),
             MissionWireItem(2, 1, 16, param1=4.0, x=30.0, y=40.0, z=-20.0), MissionWireItem(3, 1, 21),
             MissionWireItem(4, 1, 16, x=500.0, y=0.0, z=-20.0)]
    m = mission_from_items(local, default_speed_m_s=5.0)
    assert [(w.north_m, w.east_m, w.down_m, w.speed_m_s, w.hold_s) for w in m.waypoints] == [
        (0.0, 0.0, -20.0, ms.CLIMB_SPEED_M_S, 0.0), (30.0, 40.0, -20.0, 5.0, 4.0)]
    assert m.altitude_m == 20.0 and m.duration_s == math.ceil(20 / 1.5 + 50 / 5.0 + 4.0 + 10.0)
    with pytest.raises(MissionError, match="no mission"):
        mission_from_items([MissionWireItem(0, 0, 16)])
    with pytest.raises(MissionError, match="frame 7"):
        mission_from_items([MissionWireItem(0, 0, 16), MissionWireItem(1, 7, 16, x=1.0)])


# --------------------------------------------------------------------------------------- 2. --params params.json
def _identified(tmp_path, name: str, **override):
    from sitl.model.hybrid import model_params
    from sitl.model.params import default
    hmp = dict(dataclasses.asdict(model_params(default())), **override)
    path = tmp_path / name
    path.write_text(json.dumps({"model": "hybrid", "hybrid_model_params": hmp}))
    return path


def test_identified_params_json_designs_the_lateral_law(tmp_path, procs, capsys):
    from companion.run_cli import main
    good = _identified(tmp_path, "params.json")
    port = free_port()
    procs.append(Proc(vehicle(port, 5.0, "--lockstep", wall_timeout=40), "vehicle"))
    summary = tmp_path / "ident.json"
    c = Proc(companion(port, "passive", 5.0, summary, "--lockstep", "--params", str(good)), "companion")
    procs.append(c)
    assert c.wait(timeout=40) == 0, c.stderr
    assert "Traceback" not in c.stderr and f"designed on {good}" in c.stderr
    s = json.loads(summary.read_text())
    assert s["steps"] == 50 and s["lateral"] == "lqr-aware"
    assert s["lateral_design_model"] == "identified" and s["lateral_design_source"] == str(good)
    # inconsistent content: exit 2, one line naming the field, nothing written, before any link is opened
    bad = _identified(tmp_path, "bad.json", b_x_n_s_m=-1.0)
    for argv in (["--params", str(bad)], ["--params", "default", "--params", str(bad)]):
        s_bad = tmp_path / "bad_summary.json"
        rc = main(["--connect", "udpin:127.0.0.1:9", "--policy", "passive", "--summary", str(s_bad), *argv])
        err = capsys.readouterr().err
        assert rc == 2 and err.count("\n") == 1 and "b_x_n_s_m" in err and "Traceback" not in err, err
        assert not s_bad.exists()
    notjson = tmp_path / "broken.json"
    notjson.write_text("{ nope")
    assert main(["--connect", "udpin:127.0.0.1:9", "--policy", "passive", "--params", str(notjson)]) == 2
    assert "not JSON" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------ 3. vehicle restart
def test_vehicle_restart_realtime_fails_safe_without_a_wild_setpoint(tmp_path, procs):
    """Real time through a clean relay (so the new vehicle arrives from the same address): kill the vehicle, a new
    one on the same port within about a second; the companion exits 3 with its summary, and every setpoint it sent
    is within the limits."""
    cport = free_port()
    rec = _SetpointRecorder()
    summary = tmp_path / "restart.json"
    with LossyRelay(cport, drop=0.0, duplicate=0.0, reorder=0.0, inspect=rec, wall_timeout_s=40) as relay:
        c = Proc(companion(cport, "decentralized", 30.0, summary), "companion")
        procs.append(c)
        v1 = Proc(vehicle(relay.port, 60.0, "--rate", "10", "--speed", "1", wall_timeout=40), "vehicle1")
        procs.append(v1)
        assert c.wait_line("flying decentralized", timeout=30), c.stderr
        time.sleep(1.5)
        assert c.p.poll() is None, c.stderr
        os.kill(v1.p.pid, signal.SIGKILL)
        t_kill = time.monotonic()
        time.sleep(0.3)
        v2 = Proc(vehicle(relay.port, 60.0, "--rate", "10", "--speed", "1", wall_timeout=40), "vehicle2")
        procs.append(v2)
        rc = c.wait(timeout=20)
        elapsed = time.monotonic() - t_kill
        time.sleep(0.5)            # what the companion sent last has reached the relay
    print(f"\nvehicle restarted: companion exit {rc} after {elapsed:.2f} s; {len(rec.targets)} targets decoded")
    assert "Traceback" not in c.stderr
    assert rc == 3, c.stderr
    assert elapsed < 5.0
    assert [ln for ln in c.err_lines if "failsafe" in ln], c.stderr
    s = json.loads(summary.read_text())
    assert s["exit_code"] == 3 and s["steps"] > 0
    check_setpoints(rec, m1_limits())


def test_vehicle_restart_detected_by_boot_time(tmp_path, procs):
    """The same restart with the stale-position and heartbeat rules relaxed beyond the restart time: the new
    vehicle's boot time going back is what stops the loop ("vehicle restarted")."""
    from companion.loop import RunConfig, fly_link
    from sitl.model.params import default
    cport = free_port()
    rec = _SetpointRecorder()
    with LossyRelay(cport, drop=0.0, duplicate=0.0, reorder=0.0, inspect=rec, wall_timeout_s=40) as relay:
        v1 = Proc(vehicle(relay.port, 60.0, "--rate", "10", "--speed", "1", wall_timeout=40), "vehicle1")
        procs.append(v1)
        state = {}

        def restart():
            def go():
                time.sleep(1.5)
                os.kill(v1.p.pid, signal.SIGKILL)
                state["t_kill"] = time.monotonic()
                time.sleep(0.3)
                procs.append(Proc(vehicle(relay.port, 60.0, "--rate", "10", "--speed", "1", wall_timeout=40),
                                  "vehicle2"))
            import threading
            threading.Thread(target=go, daemon=True).start()

        link = Link(f"udpin:127.0.0.1:{cport}").open()
        try:
            res = fly_link(link, RunConfig("decentralized", default(), duration_s=30.0, connect_timeout_s=20.0,
                                           stale_periods=80, heartbeat_timeout_s=8.0), on_start=restart)
        finally:
            link.close()
        time.sleep(0.3)
    elapsed = time.monotonic() - state["t_kill"]
    print(f"\nrestart by boot time: exit {res.exit_code} after {elapsed:.2f} s: {res.reason}")
    assert res.exit_code == 3 and "vehicle restarted" in res.reason and "went back" in res.reason, res.reason
    assert res.summary["exit_code"] == 3 and res.summary["steps"] > 0
    check_setpoints(rec, m1_limits())


def test_link_notices_restarts():
    """Boot time going back and a new system id at the vehicle's address set ``restart_reason``; a new address
    while the vehicle is silent is only recorded."""
    from pymavlink import mavutil

    from infra.mavlink import dialect
    mod = dialect.load()
    port = free_port()
    link = Link(f"udpin:127.0.0.1:{port}").open()
    link.replaced_after_s = 0.1
    conns = []

    def sender(sysid: int = 1):
        conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=sysid, source_component=1)
        conn.mav = mod.MAVLink(conn, srcSystem=sysid, srcComponent=1)
        conns.append(conn)
        return conn

    def hb(conn):
        conn.mav.heartbeat_send(mod.MAV_TYPE_HEXAROTOR, mod.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 4, 3)

    def settle():
        time.sleep(0.05)
        link.poll(0.2)

    try:
        a = sender()
        hb(a)
        assert link.wait_heartbeat(2.0)
        a.mav.local_position_ned_send(50_000, 1, 2, -3, 0, 0, 0)
        a.mav.local_position_ned_send(49_800, 1, 2, -3, 0, 0, 0)     # reordered: stale, not a reboot
        settle()
        assert link.restart_reason is None and link.counters.get("stale_position") == 1
        a.mav.local_position_ned_send(1_000, 0, 0, 0, 0, 0, 0)       # 49 s back: rebooted
        settle()
        assert "went back" in (link.restart_reason or "")
        link.restart_reason = None
        # another system id at the vehicle's address (same socket, other srcSystem)
        a.mav.srcSystem = 2
        hb(a)
        settle()
        assert "system 2" in (link.restart_reason or "")
        link.restart_reason = None
        # a new process on another address while the locked one is silent: recorded, not followed
        time.sleep(0.2)
        b = sender()
        hb(b)
        settle()
        assert link.new_vehicle is not None and link.counters.get("new_vehicle") == 1
        assert link.restart_reason is None and link.vehicle_addr != link.new_vehicle[0]
    finally:
        for conn in conns:
            conn.close()
        link.close()



# ----------------------------------------------------------------------------------------------- --takeoff
def test_takeoff_climbs_in_guided_then_flies_the_reference(tmp_path, procs):
    """`--takeoff` on a disarmed vehicle: the companion switches it to GUIDED, arms it, has it take off to the mission
    altitude at the reference's climb speed, then flies the reference from the time the climb took; the flight (its
    reference clock, fuel and SOC) starts at the takeoff command, as the prediction and the in-process harness fly
    the climb."""
    port = free_port()
    procs.append(Proc(vehicle(port, 120.0, "--lockstep", wall_timeout=60, armed_guided=False), "vehicle"))
    summary = tmp_path / "takeoff.json"
    c = Proc(companion(port, "decentralized", 20.0, summary, "--lockstep", "--takeoff"), "companion")
    procs.append(c)
    assert c.wait(timeout=90) == 0, c.stderr
    assert "Traceback" not in c.stderr
    s = json.loads(summary.read_text())
    # M1 climbs 10 m at 1.5 m/s (6.7 s); the vehicle's takeoff at that speed (WPNAV_SPEED_UP, 2.5 m/s unset: 4 s)
    # ends within the first waypoint's 5-s hold
    assert 6.5 <= s["takeoff_s"] <= 6.7 + 5.0, s["takeoff_s"]
    assert "param_refused" not in s["link_counters"], s["link_counters"]
    # 20 s of reference time from the takeoff command: the rest after the climb, a period each
    assert abs(s["steps"] - (20.0 - s["takeoff_s"]) / 0.1) <= 1.0, (s["steps"], s["takeoff_s"])
    assert s["flown_s"] == pytest.approx(20.0, abs=0.1)
    assert s["exit_code"] == 0 and s["tracking_rms_m"] < 2.0
