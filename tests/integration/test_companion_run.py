"""``companion run`` against ``sitl run`` over real UDP on 127.0.0.1: two processes, the real MAVLink path. The
flights:

(a) the whole M1 in lockstep, passive and decentralized (flown concurrently, one vehicle each); (b) their corrected-
fuel ratio against the in-process harness :func:`companion.evaluate.evaluate_group` on the same mission; the
companion arming the vehicle and switching its modes only when asked; ``--compare passive`` and the dashboard hook;
``lqr-aware`` on the first 60 s of M1, and the whole of M2 (the wind over MAVLink), against the harness;
``--rerun-connect`` to a running Rerun server; the battery setpoint's second transport (NAMED_VALUE_FLOAT).

What goes wrong (the vehicle killed, a stall of the machine, a lossy or flapping link, a NaN or late decision, bad
input) is in test_companion_faults.py, signing in test_companion_signing.py, the shared helpers in flights.py.

Every subprocess has a wall-clock bound (``--wall-timeout`` on the vehicle, ``timeout=`` on every wait) and is
killed by its pid at teardown. Measured numbers are printed (``pytest -s``) and kept in ``MEASURED``.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import threading
import time

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

from companion.link import Link  # noqa: E402
from tests.integration.flights import MEASURED, PY, Proc, _SetpointRecorder, companion, vehicle  # noqa: E402
from tests.integration.relay import LossyRelay  # noqa: E402
from tests.net import free_port, wait_for_senders  # noqa: E402


# ------------------------------------------------------------------------------------- (a), (b): the whole M1
@pytest.fixture(scope="module")
def m1_flights(tmp_path_factory):
    out = tmp_path_factory.mktemp("m1")
    duration = 600.0            # M1's own duration: the whole mission
    runs = {}
    started = []
    try:
        for policy in ("passive", "decentralized"):
            port = free_port()
            v = Proc(vehicle(port, duration, "--lockstep", wall_timeout=150), f"vehicle-{policy}")
            c = Proc(companion(port, policy, duration, out / f"{policy}.json", "--lockstep"), policy)
            started += [v, c]
            runs[policy] = (v, c)
        res = {}
        for policy, (v, c) in runs.items():
            rc_c = c.wait(timeout=150)
            rc_v = v.wait(timeout=30)
            summary = json.loads((out / f"{policy}.json").read_text()) if (out / f"{policy}.json").exists() else None
            res[policy] = dict(rc=rc_c, vehicle_rc=rc_v, summary=summary, stderr=c.stderr, vehicle_stderr=v.stderr)
        return res
    finally:
        for pr in started:
            pr.kill()


@pytest.fixture(scope="module")
def m1_inprocess():
    """The same flights in process (companion.evaluate.fly with the same lateral law, lqr-aware, and dispatch
    policy), corrected with the end-energy prices of the mission-plan forecast, as the companion computes them."""
    from companion import dispatch as dp
    from companion import evaluate as ev
    from companion import optimal as opt
    from companion.lateral import make_lateral_law
    from sitl.model.missions import get_mission
    from sitl.model.params import default
    p, m = default(), get_mission("M1", 0)
    fc = ev.forecast_load(m, p)
    lp = opt.optimal_dispatch_lp(fc, 1.0, p, 0.8)
    lam, lam_s = opt.end_energy_prices(fc, 1.0, p, 0.8, base=lp)
    rho = p.fuel.density_kg_l
    out = {}
    for policy in ("passive", "decentralized"):
        f = ev.fly(m, p, dp.make_policy(policy), 0.8, fc, lateral=make_lateral_law("lqr-aware"))
        corr = opt.corrected_fuel_kg(f.fuel_used_kg, f.soc_start, f.soc_end, p, lam, lam_s)
        out[policy] = dict(tracking_rms_m=f.tracking_rms_m, fuel_used_l=f.fuel_used_kg / rho, soc_end=f.soc_end,
                           violations_s=f.violations["violations_s"],
                           thrust_saturated_s=f.violations["thrust_saturated_s"],
                           fuel_used_corrected_l=corr / rho, **{"lambda": lam})
    return out


def test_m1_lockstep_end_to_end(m1_flights, m1_inprocess):
    for policy, r in m1_flights.items():
        assert r["rc"] == 0, f"{policy}: companion exit {r['rc']}: {r['stderr'][-2000:]}"
        assert r["vehicle_rc"] == 0, f"{policy}: vehicle exit {r['vehicle_rc']}: {r['vehicle_stderr'][-2000:]}"
        assert "Traceback" not in r["stderr"] + r["vehicle_stderr"]
        s = r["summary"]
        assert s["exit_code"] == 0 and s["steps"] == 6000 and s["flown_s"] == pytest.approx(600.0)
        assert s["loop_overruns"] == 0
        assert s["link_counters"].get("incomplete_period", 0) == 0
        ref = m1_inprocess[policy]
        # the composite LQR with preview (companion run's default lateral law) over MAVLink: under 2 m, and as in
        # process up to the vehicle's acceleration smoothing of the setpoint (a few cm; 0.1 % fuel, 1e-3 SOC)
        assert s["lateral"] == "lqr-aware"
        assert s["tracking_rms_m"] < 2.0
        assert s["tracking_rms_m"] == pytest.approx(ref["tracking_rms_m"], abs=0.1)
        assert s["fuel_used_l"] == pytest.approx(ref["fuel_used_l"], rel=1e-3)
        assert s["soc_end"] == pytest.approx(ref["soc_end"], abs=1e-3)
        assert s["violations_s"] == pytest.approx(ref["violations_s"] - ref["thrust_saturated_s"], abs=2.0)
        MEASURED[f"m1_{policy}"] = {k: s[k] for k in ("tracking_rms_m", "speed_x_real_time", "loop_wall_s",
                                                       "wall_s", "latency_p50_ms", "latency_p99_ms", "rtt_p50_ms",
                                                       "rtt_p99_ms", "loop_overruns", "fuel_used_corrected_l")}
        # No wall-time assertion (it was speed_x_real_time >= 20, which failed at 17x on a loaded machine): how fast
        # lockstep runs is a figure for the demo and bench.bench_companion_loop, recorded in MEASURED here. What a
        # test must catch, lockstep paced by the wall clock instead of by the setpoints, cannot pass: the vehicle's
        # --wall-timeout (150 s for the 600 s mission) ends such a flight early and the steps == 6000 check fails.
    print("\nM1 over MAVLink:", json.dumps(MEASURED, indent=1))


def test_m1_corrected_fuel_ratio_matches_inprocess(m1_flights, m1_inprocess):
    sp, sd = (m1_flights[p]["summary"] for p in ("passive", "decentralized"))
    assert sp is not None and sd is not None
    link_ratio = sd["fuel_used_corrected_l"] / sp["fuel_used_corrected_l"]
    ev_ratio = m1_inprocess["decentralized"]["fuel_used_corrected_l"] / m1_inprocess["passive"][
        "fuel_used_corrected_l"]
    MEASURED["ratio"] = dict(link=link_ratio, inprocess=ev_ratio, rel_diff=link_ratio / ev_ratio - 1.0)
    print("\ncorrected-fuel ratio decentralized/passive:", MEASURED["ratio"])
    assert link_ratio == pytest.approx(ev_ratio, rel=3e-3)
    # the same end-energy price as the harness (the mission-plan forecast is its clairvoyant load on calm M1)
    assert sp["lambda"] == pytest.approx(m1_inprocess["passive"]["lambda"], rel=1e-3)


# ----------------------------------------------------------------------- arming and modes: only when asked
#: what only the operator, or --takeoff, may ask of the vehicle: arm/disarm, a mode, a takeoff (and SET_MODE)
_OPERATOR_COMMANDS = {400, 176, 22, -1}


def test_the_companion_arms_and_switches_modes_only_when_asked(tmp_path, procs):
    """Without ``--takeoff`` the companion never arms the vehicle nor changes its mode. (1) A disarmed vehicle: the
    companion waits, commanding nothing, until the operator (a ground station on the vehicle's second --out) arms it
    in GUIDED, then flies. (2) A vehicle nobody arms: exit 3 after --connect-timeout, nothing commanded at all."""
    flights = {}
    for case in ("operator-arms", "nobody-arms"):
        cport, gport = free_port(), free_port()
        rec = _SetpointRecorder()
        relay = LossyRelay(cport, drop=0.0, duplicate=0.0, reorder=0.0, inspect=rec, wall_timeout_s=60).start()
        v = Proc(vehicle(relay.port, 30.0, "--lockstep", "--out", f"udp:127.0.0.1:{gport}", wall_timeout=50,
                         armed_guided=False), f"vehicle-{case}")
        c = Proc(companion(cport, "passive", 3.0, tmp_path / f"{case}.json", "--lockstep", "--connect-timeout",
                           "25" if case == "operator-arms" else "4"), case)
        procs += [v, c]
        flights[case] = (relay, rec, c, gport)
    try:
        relay, rec, c, gport = flights["operator-arms"]
        gcs = Link(f"udpin:127.0.0.1:{gport}", source_component=191).open()
        try:
            assert gcs.wait_heartbeat(20.0)
            # the companion's last set-up step before the hand-over (WPNAV_SPEED), then a second of waiting
            assert gcs.wait_for(lambda: "WPNAV_SPEED" in rec.param_sets, 20.0), rec.param_sets
            time.sleep(1.0)
            assert c.p.poll() is None, c.stderr
            assert not rec.targets and not rec.battery and not _OPERATOR_COMMANDS & set(rec.commands), rec.commands
            assert not gcs.tel.armed
            assert gcs.set_mode("GUIDED") and gcs.arm(True)       # the operator
        finally:
            gcs.close()
        assert c.wait(timeout=40) == 0, c.stderr
        assert len(rec.targets) >= 30 and not _OPERATOR_COMMANDS & set(rec.commands), rec.commands

        relay, rec, c, _ = flights["nobody-arms"]
        rc = c.wait(timeout=30)
        s = json.loads((tmp_path / "nobody-arms.json").read_text())
        print(f"\nnobody arms: exit {rc}: {s['reason']}")
        assert rc == 3 and "not armed in GUIDED" in s["reason"] and "Traceback" not in c.stderr, c.stderr
        assert s["steps"] == 0
        assert not rec.targets and not rec.battery and not _OPERATOR_COMMANDS & set(rec.commands), rec.commands
    finally:
        for relay, *_ in flights.values():
            relay.stop()


# ------------------------------------------------------------------------- --compare and the dashboard hook
SAMPLE_KEYS = {"pos_n_m", "pos_e_m", "pos_d_m", "ref_n_m", "ref_e_m", "ref_d_m", "vn_m_s", "ve_m_s", "vd_m_s",
               "gen_power_w", "batt_power_w", "load_power_w", "bus_voltage_v", "soc", "fuel_l", "engine_rpm",
               "batt_setpoint_w", "loop_latency_ms"}


class _FakeDashboard:
    made: list = []

    def __init__(self, mode, target=None, **kw):
        self.mode, self.target, self.kw = mode, target, kw
        self.reference = None
        self.steps: list = []
        self.closed = 0
        _FakeDashboard.made.append(self)

    def log_reference(self, points_ned):
        self.reference = np.asarray(points_ned)

    def log_step(self, t_s, sample, run):
        self.steps.append((t_s, dict(sample), run))

    def close(self):
        self.closed += 1


def test_compare_passive_and_dashboard_hook(tmp_path, procs, monkeypatch, capsys):
    """Two lockstep vehicles on the same port from the start: the first flight locks onto one, ``--compare passive``
    then flies the other (each vehicle gets exactly its 50 ticks); the dashboard sees both runs. Other senders on the
    port are ignored: a camera component of the same system heartbeats every 20 ms throughout (a lockstep vehicle
    heartbeats only once per wall second while idle, and a 5-s lockstep flight can be over before the idle vehicle's
    next one, so the second vehicle alone does not show it reliably)."""
    import socket as _socket

    import companion.dashboard
    from companion.run_cli import main
    from infra.mavlink import dialect
    monkeypatch.setattr(companion.dashboard, "Dashboard", _FakeDashboard)
    _FakeDashboard.made = []
    port = free_port()
    for k in range(2):
        procs.append(Proc(vehicle(port, 5.0, "--lockstep", wall_timeout=40), f"vehicle{k}"))
    # both must be transmitting before the companion binds, or the first 5-s flight can end before the second
    # vehicle's interpreter has started (seen on a loaded CI machine)
    assert len(wait_for_senders(port, 2, timeout_s=20.0)) == 2, [pr.stderr for pr in procs]
    mod = dialect.load()
    cam = mod.MAVLink(None, srcSystem=1, srcComponent=100)        # MAV_COMP_ID_CAMERA of system 1
    hb = cam.heartbeat_encode(mod.MAV_TYPE_CAMERA, mod.MAV_AUTOPILOT_INVALID, 0, 0, mod.MAV_STATE_ACTIVE).pack(cam)
    stop = threading.Event()

    def camera():
        with _socket.socket(_socket.AF_INET, _socket.SOCK_DGRAM) as sk:
            while not stop.wait(0.02):
                sk.sendto(hb, ("127.0.0.1", port))

    th = threading.Thread(target=camera, daemon=True)
    th.start()
    summary = tmp_path / "cmp.json"
    try:
        rc = main(["--connect", f"udpin:127.0.0.1:{port}", "--policy", "decentralized", "--lockstep", "--duration",
                   "5", "--summary", str(summary), "--compare", "passive", "--rerun-save", str(tmp_path / "x.rrd"),
                   "--connect-timeout", "20"])
    finally:
        stop.set()
        th.join(timeout=5)
    err = capsys.readouterr().err
    assert rc == 0, err
    s = json.loads(summary.read_text())
    assert s["policy"] == "decentralized" and s["steps"] == 50
    assert s["compare"]["policy"] == "passive" and s["compare"]["steps"] == 50 and s["compare"]["exit_code"] == 0
    assert s["saving_vs_passive_pct"] == pytest.approx(
        100 * (s["compare"]["fuel_used_corrected_l"] - s["fuel_used_corrected_l"]) / s["compare"][
            "fuel_used_corrected_l"])
    assert s["link_counters"].get("other_sender", 0) > 0       # the camera's (and any from the other vehicle)
    assert s["compare"]["link_counters"].get("other_sender", 0) > 0
    for pr in procs:
        assert pr.wait(timeout=20) == 0, pr.stderr
    (d,) = _FakeDashboard.made
    assert d.mode == "save" and d.kw.get("compare") is True and d.closed == 1
    assert d.reference.ndim == 2 and d.reference.shape[1] == 3
    assert {run for _, _, run in d.steps} == {"policy", "baseline"}
    assert len(d.steps) == 100
    for t, sample, _ in d.steps:
        assert set(sample) == SAMPLE_KEYS and all(isinstance(v, float) for v in sample.values())


def test_lqr_aware_over_mavlink_tracks_like_the_harness(tmp_path, procs):
    """The acceleration-setpoint path: ``lqr-aware`` (battery passive) on the first 60 s of M1, against the harness
    flying the same law in-process. The vehicle jerk-limits acceleration targets and the law sees no wind on calm
    M1, so the two agree closely but not to float precision."""
    from companion import evaluate as ev
    from companion import dispatch as dp
    from companion.lateral import make_lateral_law
    from sitl.model import missions as ms
    from sitl.model.params import default
    port = free_port()
    summary = tmp_path / "lqr.json"
    procs.append(Proc(vehicle(port, 60.0, "--lockstep", wall_timeout=60), "vehicle"))
    c = Proc(companion(port, "lqr-aware", 60.0, summary, "--lockstep"), "lqr-aware")
    procs.append(c)
    f = ev.fly(ms.get_mission("M1", 0), default(), dp.Passive(), 0.8, None, lateral=make_lateral_law("lqr-aware"),
               duration_s=60.0)
    assert c.wait(timeout=60) == 0, c.stderr
    s = json.loads(summary.read_text())
    MEASURED["lqr_aware_60s"] = dict(link_rms=s["tracking_rms_m"], inprocess_rms=f.tracking_rms_m)
    assert s["tracking_rms_m"] < 2.0
    assert s["tracking_rms_m"] == pytest.approx(f.tracking_rms_m, abs=0.05)
    assert s["fuel_used_l"] == pytest.approx(f.fuel_used_kg / default().fuel.density_kg_l, rel=5e-3)


# ------------------------------------------------------------------------------------- M2: the wind over MAVLink
def test_m2_wind_over_mavlink_flies_like_the_harness(tmp_path, procs):
    """The whole M2 (moderate Dryden turbulence on a 6 m/s mean wind, seed 3) in lockstep, decentralized dispatch,
    lqr-aware: the companion's preview gets the wind from the vehicle's WIND message, the harness from the plant. Fuel
    within 0.1 %, end SOC within 1e-3, tracking within 0.1 m (the vehicle's acceleration smoothing and the wind
    reaching the law as the last WIND message, requested at the control rate, are the differences), and the wind the law was given is the mission's (mean over
    the flight within 20 % and 15 deg of the mean wind: the turbulence does not average out in 600 s)."""
    from companion import dispatch as dp
    from companion import evaluate as ev
    from companion.lateral import make_lateral_law
    from sitl.model.missions import get_mission
    from sitl.model.params import default
    port, summary = free_port(), tmp_path / "m2.json"
    procs.append(Proc(["-m", "sitl.cli", "run", "--mission", "M2", "--seed", "3", "--out", f"udp:127.0.0.1:{port}",
                       "--duration", "600", "--wall-timeout", "150", "--lockstep", "--armed-guided"], "vehicle"))
    c = Proc(["-m", "companion.run_cli", "--connect", f"udpin:127.0.0.1:{port}", "--policy", "decentralized",
              "--mission", "M2", "--seed", "3", "--duration", "600", "--summary", str(summary), "--connect-timeout",
              "20", "--lockstep"], "companion")
    procs.append(c)
    p, m = default(), get_mission("M2", 3)
    f = ev.fly(m, p, dp.make_policy("decentralized"), 0.8, ev.forecast_load(m, p),
               lateral=make_lateral_law("lqr-aware"))
    assert c.wait(timeout=150) == 0, c.stderr
    s = json.loads(summary.read_text())
    MEASURED["m2"] = dict(link_rms=s["tracking_rms_m"], inprocess_rms=f.tracking_rms_m, link_fuel=s["fuel_used_l"],
                          inprocess_fuel=f.fuel_used_kg / p.fuel.density_kg_l, wind=s["wind_mean_ne_m_s"])
    assert s["steps"] == 6000 and s["loop_overruns"] == 0
    assert s["fuel_used_l"] == pytest.approx(f.fuel_used_kg / p.fuel.density_kg_l, rel=1e-3)
    assert s["soc_end"] == pytest.approx(f.soc_end, abs=1e-3)
    assert s["tracking_rms_m"] == pytest.approx(f.tracking_rms_m, abs=0.1)
    w, w0 = np.array(s["wind_mean_ne_m_s"]), np.array(m.wind.mean_ned_m_s[:2])
    assert abs(np.linalg.norm(w) / np.linalg.norm(w0) - 1.0) < 0.2
    cosang = float(w @ w0 / (np.linalg.norm(w) * np.linalg.norm(w0)))
    assert math.degrees(math.acos(min(1.0, cosang))) < 15.0


# ------------------------------------------------------------------------- --rerun-connect to a running Rerun server
@pytest.mark.filterwarnings("ignore:RRD file has no footer")   # a stream saved by the server: no footer, by design
def test_rerun_connect_streams_the_flight_to_a_running_rerun_server(tmp_path, procs):
    """``companion run --rerun-connect`` against a real ``rerun`` gRPC server (headless, bound to 127.0.0.1,
    analytics off, saving what it receives): the recording read back holds every control period of the flight,
    the SOC of the last one equal to the summary's end SOC, and the blueprint."""
    from tests.logtools.test_dashboard import read_rrd, scalars

    rerun_bin = os.path.join(os.path.dirname(PY), "rerun")
    env = dict(os.environ, RERUN_ANALYTICS="0")          # XDG_* already point at the tests' scratch folder
    subprocess.run([rerun_bin, "analytics", "disable"], env=env, capture_output=True, timeout=30)
    rport, got = free_port(), tmp_path / "received.rrd"
    # in its own session: the `rerun` script runs the server binary as a child, and the stop below must reach both
    # (a SIGINT to the script alone left the server running after the test)
    server = subprocess.Popen([rerun_bin, "--bind", "127.0.0.1", "--port", str(rport), "--save", str(got)], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.monotonic() + 30
        while True:                                     # the server is up once its port accepts
            try:
                import socket
                socket.create_connection(("127.0.0.1", rport), timeout=0.5).close()
                break
            except OSError:
                assert time.monotonic() < deadline and server.poll() is None, "rerun server did not start"
                time.sleep(0.1)
        port = free_port()
        procs.append(Proc(vehicle(port, 5.0, "--lockstep", wall_timeout=40), "vehicle"))
        summary = tmp_path / "s.json"
        c = Proc(companion(port, "decentralized", 5.0, summary, "--lockstep", "--rerun-connect",
                           f"rerun+http://127.0.0.1:{rport}/proxy"), "companion")
        procs.append(c)
        assert c.wait(timeout=60) == 0, c.stderr
        s = json.loads(summary.read_text())
        time.sleep(1.0)                                 # let the server write what it received
    finally:
        os.killpg(server.pid, signal.SIGINT)            # its documented stop: the file is flushed and closed
        try:
            server.wait(timeout=15)
        except subprocess.TimeoutExpired:
            os.killpg(server.pid, signal.SIGKILL)
            server.wait(timeout=5)
        deadline = time.monotonic() + 10                # the binary, not only the script, has ended
        while time.monotonic() < deadline:
            try:
                os.killpg(server.pid, 0)
            except ProcessLookupError:
                break
            time.sleep(0.1)
        else:
            os.killpg(server.pid, signal.SIGKILL)
            pytest.fail("the rerun server outlived its SIGINT")
    _, bps, chunks, views = read_rrd(got)
    assert bps and "Position vs reference, NED (m)" in views
    t, soc = scalars(chunks, "/battery/soc/policy")
    assert soc.size == s["steps"] == 50
    assert soc[-1] == pytest.approx(s["soc_end"], abs=1e-6)


# ------------------------------------------------------------------------- the battery setpoint's second transport
def test_named_value_battery_transport_flies_the_same_as_the_dialect(tmp_path, procs):
    """``--battery-transport named-value`` (NAMED_VALUE_FLOAT HBS_SETP, what stock ArduPilot hands to
    ardupilot/scripts/hybrid_battery_setpoint.lua) against the dialect's HYBRID_BATTERY_SETPOINT: the vehicle obeys
    both the same way, so 10 s of decentralized dispatch fly to the same fuel and SOC, bit for bit."""
    out = {}
    runs = []
    for transport in ("dialect", "named-value"):
        port = free_port()
        procs.append(Proc(vehicle(port, 10.0, "--lockstep", wall_timeout=40), f"vehicle-{transport}"))
        c = Proc(companion(port, "decentralized", 10.0, tmp_path / f"{transport}.json", "--lockstep",
                           "--battery-transport", transport), transport)
        procs.append(c)
        runs.append((transport, c))
    for transport, c in runs:
        assert c.wait(timeout=60) == 0, c.stderr
        out[transport] = json.loads((tmp_path / f"{transport}.json").read_text())
    a, b = out["dialect"], out["named-value"]
    assert a["battery_setpoints_sent"] == b["battery_setpoints_sent"] == 100
    for k in ("fuel_used_l", "soc_end", "tracking_rms_m", "fuel_used_corrected_l"):
        assert a[k] == b[k], k
    assert a["soc_end"] != a["soc_start"]                 # the battery did work: there was something to carry
