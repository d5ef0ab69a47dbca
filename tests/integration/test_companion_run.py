"""``companion run`` against ``sitl run`` over real UDP on 127.0.0.1: two processes, the real MAVLink path.

(a) the whole M1 in lockstep, passive and decentralized (flown concurrently, one vehicle each); (b) their corrected-
fuel ratio against the in-process harness :func:`companion.evaluate.evaluate_group` on the same mission; (c) the
vehicle killed mid-flight: exit 3 within 5 s, no traceback, the summary written; (d) a lossy relay (20 % loss,
duplicates, reordering) in real time: no crash, every setpoint the companion sent within the vehicle's limits;
a flapping link flown through, then a lasting outage failing safe; both processes frozen at once (a stall of the
machine) not blamed on the link; a decision that does not fit the period leaving the last good one in force.
Plus the quick ones: bad input (exit 2, one line), the setpoint limits and NaN refusal, signing.

Every subprocess has a wall-clock bound (``--wall-timeout`` on the vehicle, ``timeout=`` on every wait) and is
killed by its pid at teardown. Measured numbers are printed (``pytest -s``) and kept in ``MEASURED``.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

from companion.dispatch import soc_limits_w  # noqa: E402
from companion.evaluate import reference_speed_limit_m_s  # noqa: E402
from companion.limits import NonFiniteSetpoint, SetpointLimits  # noqa: E402
from companion.link import Link  # noqa: E402
from infra.mavlink.signing import load_signing_key  # noqa: E402
from sitl.model import missions as ms  # noqa: E402
from sitl.model.params import default  # noqa: E402
from tests.integration.relay import LossyRelay  # noqa: E402
from tests.logpaths import REPO  # noqa: E402

PY = sys.executable
MEASURED: dict = {}


from tests.net import free_port, wait_for_senders  # noqa: E402  (free_port re-exported for the other test modules)


class Proc:
    """A subprocess with its stderr collected by a thread (so a full pipe never blocks it)."""

    def __init__(self, args, name: str):
        self.name = name
        self.p = subprocess.Popen([PY, *args], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                  text=True, env=dict(os.environ))
        self.err_lines: list[str] = []
        self.out = ""
        self._t_err = threading.Thread(target=self._read_err, daemon=True)
        self._t_out = threading.Thread(target=self._read_out, daemon=True)
        self._t_err.start()
        self._t_out.start()

    def _read_err(self):
        for line in self.p.stderr:
            self.err_lines.append(line)

    def _read_out(self):
        self.out = self.p.stdout.read()

    @property
    def stderr(self) -> str:
        return "".join(self.err_lines)

    def wait(self, timeout: float) -> int:
        rc = self.p.wait(timeout=timeout)
        self._t_err.join(5)
        self._t_out.join(5)
        return rc

    def wait_line(self, text: str, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if any(text in ln for ln in self.err_lines):
                return True
            if self.p.poll() is not None:
                return any(text in ln for ln in self.err_lines)
            time.sleep(0.02)
        return False

    def kill(self):
        if self.p.poll() is None:
            os.kill(self.p.pid, signal.SIGKILL)
            self.p.wait(5)


def vehicle(port: int, duration: float, *extra, wall_timeout: float = 80.0, armed_guided: bool = True) -> list[str]:
    """``sitl run`` for M1, by default armed in GUIDED as an operator would leave it for the companion."""
    return ["-m", "sitl.cli", "run", "--mission", "M1", "--out", f"udp:127.0.0.1:{port}", "--duration",
            str(duration), "--wall-timeout", str(wall_timeout), *(["--armed-guided"] if armed_guided else []),
            *extra]


def companion(port: int, policy: str, duration: float, summary, *extra) -> list[str]:
    return ["-m", "companion.run_cli", "--connect", f"udpin:127.0.0.1:{port}", "--policy", policy, "--mission",
            "M1", "--duration", str(duration), "--summary", str(summary), "--connect-timeout", "20", *extra]


@pytest.fixture(scope="module", autouse=True)
def dialect_generated():
    """Generate the dialect once, before several processes race to do it."""
    from infra.mavlink import dialect
    dialect.load()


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
        # the speed is measured with both flights (4 processes) sharing the machine; alone each runs faster
        assert s["speed_x_real_time"] >= 20.0, f"{policy}: only {s['speed_x_real_time']:.1f}x real time"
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


# ------------------------------------------------------------------------------------------ (c) vehicle killed
def test_vehicle_killed_mid_flight_exits_3(tmp_path, procs):
    port = free_port()
    summary = tmp_path / "killed.json"
    v = Proc(vehicle(port, 600.0, "--lockstep", wall_timeout=60), "vehicle")
    procs.append(v)
    c = Proc(companion(port, "decentralized", 600.0, summary, "--lockstep"), "companion")
    procs.append(c)
    assert c.wait_line("flying decentralized", timeout=40), c.stderr
    time.sleep(1.0)
    assert c.p.poll() is None, "the companion ended before the vehicle was killed"
    os.kill(v.p.pid, signal.SIGKILL)
    t_kill = time.monotonic()
    rc = c.wait(timeout=15)
    elapsed = time.monotonic() - t_kill
    MEASURED["kill_to_exit_s"] = elapsed
    print(f"\nvehicle killed: companion exit {rc} after {elapsed:.2f} s")
    assert rc == 3, c.stderr
    assert elapsed < 5.0
    assert "Traceback" not in c.stderr
    assert [ln for ln in c.err_lines if "failsafe" in ln], c.stderr
    s = json.loads(summary.read_text())
    assert s["exit_code"] == 3 and s["steps"] > 0 and "LOCAL_POSITION_NED" in s["reason"]
    assert s["fuel_used_l"] > 0


#: The vehicle is resumed this long after the companion (both frozen): its silence must not be blamed on the link.
RESUME_GAP_S = 0.06
#: The companion judges the link once it has listened a whole period (0.1 s at 10 Hz) since its own stall; a resume
#: that this machine itself delayed past this gap, or a stall of the machine (it freezes both CPUs for up to
#: ~160 ms several times a minute) inside the period the vehicle has to answer in, is not the case under test.
RESUME_GAP_MAX_S = 0.08
STALL_PROBE_SLACK_S = 0.02


def _probe_sleep(duration_s: float, slice_s: float = 0.005) -> float:
    """Sleep ``duration_s`` in short slices; return the longest a slice overslept, s (a stall of this machine, or of
    this process, shows up as one long slice)."""
    worst = 0.0
    end = time.monotonic() + duration_s
    while True:
        now = time.monotonic()
        if now >= end:
            return worst
        want = min(slice_s, end - now)
        time.sleep(want)
        worst = max(worst, time.monotonic() - now - want)


def _stall_pair(port: int, duration_s: float, summary, case: str):
    v = Proc(vehicle(port, 40.0, "--speed", "1", "--rate", "10", wall_timeout=40), f"vehicle-{case}")
    c = Proc(companion(port, "passive", duration_s, summary, "--rate", "10"), case)
    return v, c


def test_a_stall_of_the_machine_is_not_blamed_on_the_link(tmp_path, procs):
    """Both processes frozen at once (SIGSTOP), as a paused virtual machine or an overloaded computer freezes them,
    for 0.6 s: twice the 10 Hz stale rule's 3 periods. (1) The companion resumes first and the vehicle 60 ms later:
    the silence was not the link's, the flight goes on to the end (exit 0), and the stall is on record: a deaf
    stretch of at least the freeze, the overrun it caused. (2) The vehicle stays frozen: the failsafe still comes
    (exit 3, LOCAL_POSITION_NED stale), at most a period after the 3-period rule would have fired had the
    companion not been frozen too, well within the issue's 5 s.

    Case (1) is timed by this process, which this machine's own stalls can delay: the gap between the two resumes
    and every sleep of the test up to a period after the vehicle's resume are measured, and an attempt that a stall
    disturbed and that then failed is flown again (at most three attempts). An undisturbed attempt must pass, and
    one must have been flown."""
    flights = {}
    # the flight that must end by failsafe is started first and long, the one that must finish second and short
    for case, duration in (("vehicle-stays-frozen", 30.0), ("vehicle-resumes", 8.0)):
        flights[case] = _stall_pair(free_port(), duration, tmp_path / f"{case}.json", case)
        procs += list(flights[case])
    for case, (v, c) in flights.items():
        assert c.wait_line("flying passive", timeout=40), c.stderr
    time.sleep(1.0)
    resumed = {}

    def freeze(pairs):
        """Freeze every pair, resume every companion and then the vehicle that resumes; whether a stall of the
        machine disturbed the resume (and the period after it)."""
        for case, (v, c) in pairs.items():
            assert c.p.poll() is None, f"{case} ended before the freeze: {c.stderr}"
            os.kill(v.p.pid, signal.SIGSTOP)
            os.kill(c.p.pid, signal.SIGSTOP)
        time.sleep(0.6)
        for case, (v, c) in pairs.items():
            os.kill(c.p.pid, signal.SIGCONT)
            resumed[case] = time.monotonic()
        worst = _probe_sleep(RESUME_GAP_S)
        os.kill(pairs["vehicle-resumes"][0].p.pid, signal.SIGCONT)
        gap = time.monotonic() - resumed["vehicle-resumes"]
        worst = max(worst, _probe_sleep(0.15))
        return gap > RESUME_GAP_MAX_S or worst > STALL_PROBE_SLACK_S, gap, worst

    disturbed, gap, worst = freeze(flights)

    v, c = flights["vehicle-stays-frozen"]
    rc = c.wait(timeout=15)
    after_resume_s = time.monotonic() - resumed["vehicle-stays-frozen"]
    s = json.loads((tmp_path / "vehicle-stays-frozen.json").read_text())
    print(f"\nvehicle still frozen: exit {rc} {after_resume_s:.2f} s after the companion resumed "
          f"(deaf {s['deaf_count']}x, max {s['deaf_max_ms']:.0f} ms)")
    assert rc == 3 and "LOCAL_POSITION_NED stale" in s["reason"], (s["reason"], c.stderr)
    assert after_resume_s < 5.0
    assert s["deaf_max_ms"] >= 550.0, s         # the freeze (0.6 s), less the select granularity

    summary = tmp_path / "vehicle-resumes.json"
    for attempt in (1, 2, 3):
        v, c = flights["vehicle-resumes"]
        rc = c.wait(timeout=30)
        print(f"vehicle resumed {1e3 * gap:.0f} ms after the companion, a sleep of the test overslept by up to "
              f"{1e3 * worst:.0f} ms: exit {rc}")
        if rc == 0 or not disturbed or attempt == 3:
            break
        # a stall of this machine made it another experiment than the one described: fly it again
        summary = tmp_path / f"vehicle-resumes-{attempt + 1}.json"
        v, c = _stall_pair(free_port(), 8.0, summary, f"vehicle-resumes-{attempt + 1}")
        procs += [v, c]
        flights = {"vehicle-resumes": (v, c)}
        assert c.wait_line("flying passive", timeout=40), c.stderr
        time.sleep(1.0)
        disturbed, gap, worst = freeze(flights)
    s = json.loads(summary.read_text())
    MEASURED["stall"] = {k: s[k] for k in ("deaf_count", "deaf_max_ms", "loop_overruns", "overruns")}
    print("both frozen, vehicle resumed after the companion:", MEASURED["stall"])
    assert "Traceback" not in c.stderr
    # was: exit 0 whatever this machine did in the 60 ms between the resumes; now exit 0 on every attempt no stall
    # disturbed, and on the last of three attempts whatever happened
    assert rc == 0, c.stderr
    assert s["deaf_count"] >= 1 and s["deaf_max_ms"] >= 550.0, MEASURED["stall"]
    # the freeze is a missed deadline, counted and described, not hidden: the work ended at least the freeze (0.6 s)
    # less two periods (one for the deadline, one for where in its sleep the loop was frozen) past the next deadline
    assert s["loop_overruns"] >= 1 and max(o["late_ms"] for o in s["overruns"]) >= 350.0, MEASURED["stall"]


# ----------------------------------------------------------------------------------- (d) lossy link, real time
class _SetpointRecorder:
    """Decodes what the companion sends (before the relay's loss) with the vehicle's dialect."""

    def __init__(self):
        from infra.mavlink import dialect
        self.mod = dialect.load()
        self.mav = self.mod.MAVLink(None)
        self.mav.robust_parsing = True
        self.targets: list = []
        self.battery: list[float] = []
        self.commands: list[int] = []        # COMMAND_LONG / COMMAND_INT ids; SET_MODE as -1
        self.param_sets: list[str] = []
        self.lock = threading.Lock()

    def __call__(self, direction: str, data: bytes) -> None:
        if direction != "up":
            return
        self.mav.buf = bytearray()
        self.mav.buf_index = 0
        self.mav.expected_length = self.mod.HEADER_LEN_V1 + 2
        for m in self.mav.parse_buffer(data) or []:
            t = m.get_type()
            with self.lock:
                if t == "SET_POSITION_TARGET_LOCAL_NED":
                    self.targets.append(m)
                elif t == "HYBRID_BATTERY_SETPOINT":
                    self.battery.append(m.power_w)
                elif t in ("COMMAND_LONG", "COMMAND_INT"):
                    self.commands.append(m.command)
                elif t == "SET_MODE":
                    self.commands.append(-1)
                elif t == "PARAM_SET":
                    self.param_sets.append(m.param_id.rstrip("\x00") if isinstance(m.param_id, str) else m.param_id)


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


def test_lossy_relay_realtime(tmp_path, procs):
    cport = free_port()
    rec = _SetpointRecorder()
    summary = tmp_path / "lossy.json"
    with LossyRelay(cport, drop=0.2, duplicate=0.05, reorder=0.1, max_delay_s=0.03, seed=7, inspect=rec,
                    wall_timeout_s=60) as relay:
        c = Proc(companion(cport, "decentralized", 10.0, summary), "companion")
        procs.append(c)
        # the vehicle at 20 Hz: its telemetry at the companion's requested 2x the 10 Hz control rate
        v = Proc(vehicle(relay.port, 40.0, "--speed", "1", "--rate", "20", wall_timeout=45), "vehicle")
        procs.append(v)
        rc = c.wait(timeout=45)
        v.kill()
    counts = dict(relay.counts)
    print(f"\nlossy relay {counts}; companion exit {rc}")
    assert "Traceback" not in c.stderr
    assert rc == 0, c.stderr
    assert counts["dropped"] > 50 and counts["duplicated"] > 5 and counts["delayed"] > 10
    s = json.loads(summary.read_text())
    MEASURED["lossy"] = {k: s[k] for k in ("steps", "loop_overruns", "plan_late", "jitter_p99_ms", "latency_p99_ms",
                                            "tracking_rms_m", "link_counters")}
    print("lossy-link run:", MEASURED["lossy"])
    assert s["steps"] >= 80
    assert len(rec.targets) >= 80 and len(rec.battery) >= 80
    check_setpoints(rec, m1_limits())


def test_link_flapping_is_flown_through_and_a_lasting_outage_fails_safe(tmp_path, procs):
    """Real time at 10 Hz through a relay whose link goes down for 0.15 s every second, five times (shorter than the
    3-period stale rule): flown through, every setpoint within the limits; then the link down for good: exit 3 on
    the stale rule within the issue's 5 s, no traceback, the summary written."""
    cport = free_port()
    rec = _SetpointRecorder()
    summary = tmp_path / "flapping.json"
    with LossyRelay(cport, drop=0.0, duplicate=0.0, reorder=0.0, inspect=rec, wall_timeout_s=60) as relay:
        c = Proc(companion(cport, "decentralized", 30.0, summary), "companion")
        procs.append(c)
        v = Proc(vehicle(relay.port, 40.0, "--speed", "1", "--rate", "20", wall_timeout=45), "vehicle")
        procs.append(v)
        assert c.wait_line("flying decentralized", timeout=40), c.stderr
        relay.flap(every_s=1.0, down_s=0.15, count=5)
        time.sleep(5.5)
        assert c.p.poll() is None, f"the companion did not fly through the flapping link: {c.stderr}"
        relay.cut()
        t_cut = time.monotonic()
        rc = c.wait(timeout=15)
        elapsed = time.monotonic() - t_cut
        counts = dict(relay.counts)
    s = json.loads(summary.read_text())
    print(f"\nflapping link {counts}; companion exit {rc} {elapsed:.2f} s after the cut, {s['steps']} periods")
    assert "Traceback" not in c.stderr
    assert rc == 3 and "LOCAL_POSITION_NED stale" in s["reason"], (s["reason"], c.stderr)
    assert elapsed < 5.0
    assert counts["outage"] > 20                  # five outages of 0.15 s, telemetry at 20 Hz: ~3 datagrams each
    assert s["steps"] >= 50                       # the 5.5 s of flapping flown at 10 Hz
    check_setpoints(rec, m1_limits())


def m1_limits() -> SetpointLimits:
    """The companion's clamps for M1 on the default plant."""
    mission = ms.get_mission("M1", 0)
    return SetpointLimits.for_vehicle(default(), reference_speed_limit_m_s(mission))


def check_setpoints(rec: "_SetpointRecorder", lim: SetpointLimits) -> None:
    """Every decoded position target finite and inside ``lim``; every battery setpoint NaN (passive) or inside the
    widest charge/discharge window the pack has at any SOC."""
    assert rec.targets
    for m in rec.targets:
        mask = m.type_mask
        pos = None if mask & 0x7 else (m.x, m.y, m.z)
        vel = None if mask & 0x38 else (m.vx, m.vy, m.vz)
        acc = None if mask & 0x1C0 else (m.afx, m.afy, m.afz)
        vals = [x for g in (pos, vel, acc) if g is not None for x in g] + ([m.yaw] if not mask & 0x400 else [])
        assert all(math.isfinite(x) for x in vals)
        assert lim.check_position_target(pos, vel, acc), (pos, vel, acc)
    params = default()
    socs = np.linspace(params.battery.soc_min, params.battery.soc_max, 61)
    worst_chg = max(soc_limits_w(x, params)[0] for x in socs)
    worst_dis = max(soc_limits_w(x, params)[1] for x in socs)
    for p in rec.battery:
        assert math.isnan(p) or -worst_chg - 1e-3 <= p <= worst_dis + 1e-3


# ------------------------------------------------------------------------------------------------ quick ones
@pytest.mark.parametrize("argv, says", [
    (["--connect", "udpin:127.0.0.1:14550", "--policy", "nonsense"], "unknown 'nonsense'"),
    (["--connect", "tcp:127.0.0.1", "--policy", "passive"], "bad --connect"),
    (["--connect", "udpin:127.0.0.1:99999", "--policy", "passive"], "bad --connect"),
    (["--connect", "udpin:127.0.0.1:14550", "--policy", "passive", "--signing-key", "/nonexistent/key"],
     "--signing-key"),
    (["--connect", "udpin:127.0.0.1:14550", "--policy", "passive", "--mission", "M9"], "--mission"),
    (["--connect", "udpin:127.0.0.1:14550", "--policy", "passive", "--params", "nope"], "--params nope"),
])
def test_bad_input_exits_2_one_line(argv, says, capsys, tmp_path):
    from companion.run_cli import main
    summary = tmp_path / "s.json"
    assert main(argv + ["--summary", str(summary)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and says in err and "Traceback" not in err
    assert not summary.exists()


def test_signing_key_file_formats(tmp_path):
    raw = bytes(range(1, 33))
    (tmp_path / "raw").write_bytes(raw)
    (tmp_path / "hex").write_text(raw.hex().upper() + "\n")
    (tmp_path / "short").write_bytes(b"abc")
    (tmp_path / "zero").write_bytes(bytes(32))
    assert load_signing_key(tmp_path / "raw") == raw
    assert load_signing_key(tmp_path / "hex") == raw
    for bad in ("short", "zero", "missing"):
        with pytest.raises(ValueError):
            load_signing_key(tmp_path / bad)


def _sender(port: int, key: bytes | None):
    from pymavlink import mavutil

    from infra.mavlink import dialect
    mod = dialect.load()
    conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1)
    conn.mav = mod.MAVLink(conn, srcSystem=1, srcComponent=1)
    if key is not None:
        conn.setup_signing(key, sign_outgoing=True)
    return conn, mod


def test_signed_link_drops_unsigned_and_wrong_key_and_signs_its_own():
    key = bytes(range(1, 33))
    port = free_port()
    link = Link(f"udpin:127.0.0.1:{port}", signing_key=key).open()
    try:
        for sender_key in (None, bytes(range(2, 34))):
            conn, mod = _sender(port, sender_key)
            conn.mav.heartbeat_send(mod.MAV_TYPE_HEXAROTOR, mod.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 4, 3)
            time.sleep(0.05)
            link.poll(0.2)
            assert "HEARTBEAT" not in link.tel.last_seen
            conn.close()
        assert link.counters.get("bad_data", 0) >= 2
        conn, mod = _sender(port, key)
        conn.mav.heartbeat_send(mod.MAV_TYPE_HEXAROTOR, mod.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 4, 3)
        assert link.wait_heartbeat(2.0)
        link.send_battery_setpoint(None)
        got = None
        end = time.monotonic() + 2.0
        while got is None and time.monotonic() < end:
            got = conn.recv_match(type="HYBRID_BATTERY_SETPOINT", blocking=True, timeout=0.2)
        assert got is not None and got.get_signed() and math.isnan(got.power_w)
        conn.close()
    finally:
        link.close()


def test_setpoints_are_clamped_and_nan_is_never_sent():
    from sitl.model.params import default
    params = default()
    port = free_port()
    link = Link(f"udpin:127.0.0.1:{port}", limits=SetpointLimits.for_vehicle(params, 13.0)).open()
    try:
        lim = link.limits
        pos, vel, acc = lim.clamp_position((9e3, 0, -500)), lim.clamp_velocity((30, 40, -9)), \
            lim.clamp_accel((50, 0, 20))
        assert math.hypot(*pos[:2]) == pytest.approx(lim.fence_radius_m) and pos[2] == -lim.fence_alt_m
        assert math.hypot(*vel[:2]) == pytest.approx(13.0) and vel[2] == -lim.speed_up_m_s
        assert acc[0] == pytest.approx(9.80665 * math.tan(params.airframe.max_tilt_rad)) and acc[2] == 5.0
        lo, hi = lim.battery_window_w(0.5)
        assert lim.clamp_battery_w(1e6, 0.5) == hi and lim.clamp_battery_w(-1e6, 0.5) == lo and lo < 0 < hi
        # at the top of the SOC window the pack takes no charge
        assert lim.clamp_battery_w(-500.0, params.battery.soc_max) == pytest.approx(0.0, abs=1e-6)
        link.vehicle_addr = ("127.0.0.1", 9)      # a sink, so sending works without a vehicle
        link.conn.clients = {link.vehicle_addr}
        n = link.sent_setpoints, link.sent_battery
        for bad in (lambda: link.send_position_target((0, math.nan, -1)),
                    lambda: link.send_position_target((0, 0, -1), (1, 0, math.inf)),
                    lambda: link.send_accel_target((0, 0, math.nan)),
                    lambda: link.send_battery_setpoint(math.nan, 0.5),
                    lambda: link.send_battery_setpoint(math.inf, 0.5)):
            with pytest.raises(NonFiniteSetpoint):
                bad()
        assert (link.sent_setpoints, link.sent_battery) == n
    finally:
        link.close()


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


def _record_battery_setpoints(link: Link) -> list[float]:
    """The list every battery setpoint the link sends is appended to (as sent: clamped, NaN = passive)."""
    sent: list[float] = []
    real = link.send_battery_setpoint

    def spy(power_w, soc=None):
        v = real(power_w, soc)
        sent.append(v)
        return v

    link.send_battery_setpoint = spy
    return sent


class _NanAfter(object):
    """A dispatch policy that goes NaN after 2 s (a numerical bug)."""

    name = "nan-after-2s"
    active = True

    def reset(self, *a, **k):
        pass

    def engine_command(self, obs):
        return "run", None

    def dispatch(self, obs):
        return math.nan if obs.t_s >= 2.0 else 100.0


def test_nan_setpoint_is_a_failsafe_and_never_sent(procs, monkeypatch):
    from companion import dispatch as dp
    from companion.loop import RunConfig, fly_link
    from sitl.model.params import default
    monkeypatch.setitem(dp.DISPATCH_POLICIES, "nan-after-2s", _NanAfter)
    port = free_port()
    procs.append(Proc(vehicle(port, 30.0, "--lockstep", wall_timeout=30), "vehicle"))
    link = Link(f"udpin:127.0.0.1:{port}").open()
    sent = _record_battery_setpoints(link)
    try:
        res = fly_link(link, RunConfig("nan-after-2s", default(), lockstep=True, duration_s=30.0,
                                       connect_timeout_s=20.0))
    finally:
        link.close()
    assert res.exit_code == 3 and "non-finite" in res.reason
    assert res.summary["steps"] == 20                     # 2 s at 10 Hz flown, the NaN step not
    # every setpoint sent was finite and inside the window; the last one is the failsafe's passive (NaN on the wire)
    assert all(math.isfinite(v) and v == pytest.approx(100.0) for v in sent[:-1]) and math.isnan(sent[-1])


class _SlowPlanner:
    """A dispatch policy whose every 5th decision takes 2.5 control periods (a re-plan: the wait releases the GIL, as
    HiGHS does while it solves); decision k is 100 + k W, so what was sent tells which decision it was."""

    name = "slow-planner"
    active = True
    SLOW_S = 0.25

    def reset(self, *a, **k):
        self.calls = 0

    def engine_command(self, obs):
        return "run", None

    def dispatch(self, obs):
        self.calls += 1
        if self.calls % 5 == 0:
            time.sleep(self.SLOW_S)
        return 100.0 + self.calls


def test_a_plan_that_does_not_fit_the_period_leaves_the_last_good_one_in_force(procs, monkeypatch):
    """Real time at 10 Hz: the policy runs off the loop thread; a decision not ready within half a period leaves the
    last good setpoint in force (``plan_late``), and the loop keeps its rate instead of waiting for it."""
    from companion import dispatch as dp
    from companion.loop import RunConfig, fly_link
    from sitl.model.params import default
    monkeypatch.setitem(dp.DISPATCH_POLICIES, "slow-planner", _SlowPlanner)
    port = free_port()
    procs.append(Proc(vehicle(port, 40.0, "--speed", "1", "--rate", "10", wall_timeout=40), "vehicle"))
    link = Link(f"udpin:127.0.0.1:{port}").open()
    sent = _record_battery_setpoints(link)
    duration = 4.0
    try:
        res = fly_link(link, RunConfig("slow-planner", default(), duration_s=duration, connect_timeout_s=20.0))
    finally:
        link.close()
    s = res.summary
    print(f"\nslow planner: {s['steps']} periods, plan_late {s['plan_late']}, overruns {s['loop_overruns']}")
    assert res.exit_code == 0, res.reason
    # a loop that waited for each slow decision would lose 2 of every 5 periods (about 24 of 40)
    assert s["steps"] >= 0.85 * duration * 10
    assert len(sent) == s["steps"] and all(math.isfinite(v) for v in sent)
    # every late period re-sent the last good value; nothing else repeats (each decision is a new value)
    repeats = sum(b == a for a, b in zip(sent, sent[1:]))
    assert repeats == s["plan_late"]
    # runs of one value: 1 period, or 1 + the periods a slow decision is late (3: the periods that wake 0, 0.1 and
    # 0.2 s into its 0.25 s; fewer when a stall of the machine delays a wake-up past its end)
    runs = [len(list(g)) for _, g in itertools.groupby(sent)]
    assert all(1 <= n <= 4 for n in runs), runs
    assert sum(n > 1 for n in runs) >= 4, runs               # 5 slow decisions in 4 s
    # the late decision itself is never sent: once it is in, the next (fast) one replaces it in the same period
    assert all(b > a for a, b in zip(sent, sent[1:]) if b != a)
    assert all(b - a == 1 or b - a == 2 for a, b in zip(sent, sent[1:]) if b != a)


def test_signed_flight_end_to_end_and_wrong_key_refused(tmp_path, procs):
    """``sitl run --signing-key K``: a companion with K flies; one with another key never sees a heartbeat (its
    packets are all dropped as badly signed) and exits 3."""
    good, bad = tmp_path / "good.key", tmp_path / "bad.key"
    good.write_bytes(bytes(range(1, 33)))
    bad.write_text(bytes(range(2, 34)).hex())
    runs = {}
    for name, key in (("good", good), ("bad", bad)):
        port = free_port()
        procs.append(Proc(vehicle(port, 5.0, "--lockstep", "--signing-key", str(good), wall_timeout=30), name))
        c = Proc(companion(port, "decentralized", 5.0, tmp_path / f"{name}.json", "--lockstep", "--signing-key",
                           str(key)) + ["--connect-timeout", "5"], name)
        procs.append(c)
        runs[name] = c
    assert runs["good"].wait(timeout=40) == 0, runs["good"].stderr
    assert runs["bad"].wait(timeout=40) == 3, runs["bad"].stderr
    s_good = json.loads((tmp_path / "good.json").read_text())
    s_bad = json.loads((tmp_path / "bad.json").read_text())
    assert s_good["steps"] == 50 and s_good["link_counters"].get("bad_data", 0) == 0
    assert s_bad["steps"] == 0 and s_bad["link_counters"].get("bad_data", 0) > 0 and "heartbeat" in s_bad["reason"]
    assert "Traceback" not in runs["good"].stderr + runs["bad"].stderr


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
    server = subprocess.Popen([rerun_bin, "--bind", "127.0.0.1", "--port", str(rport), "--save", str(got)], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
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
        server.send_signal(signal.SIGINT)               # its documented stop: the file is flushed and closed
        try:
            server.wait(timeout=15)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait(timeout=5)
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
