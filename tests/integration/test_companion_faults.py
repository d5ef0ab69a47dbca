"""``companion run`` against ``sitl run`` over real UDP on 127.0.0.1 when something goes wrong.

(a) the vehicle killed mid-flight: exit 3 within 5 s, no traceback, the summary written; both processes frozen at
once (a stall of the machine) not blamed on the link; (b) a lossy relay (20 % loss, duplicates, reordering) in real
time: no crash, every setpoint the companion sent within the vehicle's limits; a flapping link flown through, then
a lasting outage failing safe; (c) a NaN decision a failsafe and never sent; a decision that does not fit the period
leaving the last good one in force. Plus the quick ones: bad input (exit 2, one line), the setpoint limits and NaN
refusal.

Every subprocess has a wall-clock bound (``--wall-timeout`` on the vehicle, ``timeout=`` on every wait) and is
killed by its pid at teardown. Measured numbers are printed (``pytest -s``) and kept in ``flights.MEASURED``.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import signal
import time

import pytest

os.environ.setdefault("MAVLINK20", "1")

from companion.limits import NonFiniteSetpoint, SetpointLimits  # noqa: E402
from companion.link import Link  # noqa: E402
from tests.integration.flights import (MEASURED, Proc, _record_battery_setpoints, _SetpointRecorder,  # noqa: E402
                                       check_setpoints, companion, m1_limits, vehicle)
from tests.integration.relay import LossyRelay  # noqa: E402
from tests.net import free_port  # noqa: E402


# ------------------------------------------------------------------------------------------ (a) vehicle killed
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


# ----------------------------------------------------------------------------------- (b) lossy link, real time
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


# ---------------------------------------------------------------------- (c) a decision that is NaN, or late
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


# ------------------------------------------------------------------------------------------------ quick ones
@pytest.mark.parametrize("argv, says", [
    (["--connect", "udpin:127.0.0.1:14550", "--policy", "nonsense"], "unknown 'nonsense'"),
    (["--connect", "tcp:127.0.0.1", "--policy", "passive"], "bad --connect"),
    (["--connect", "udpin:127.0.0.1:99999", "--policy", "passive"], "bad --connect"),
    (["--connect", "udpin:127.0.0.1:14550", "--policy", "passive", "--signing-key", "/nonexistent/key"],
     "--signing-key"),
    (["--connect", "udpin:127.0.0.1:14550", "--policy", "passive", "--mission", "M9"], "--mission"),
    (["--connect", "udpin:127.0.0.1:14550", "--policy", "passive", "--params", "nope"], "--params nope"),
    (["--connect", "udpin:127.0.0.1:14550", "--policy", "passive", "--yaw", "north"], "--yaw"),
    (["--connect", "udpin:127.0.0.1:14550", "--policy", "passive", "--yaw", "nan"], "--yaw"),
])
def test_bad_input_exits_2_one_line(argv, says, capsys, tmp_path):
    from companion.run_cli import main
    summary = tmp_path / "s.json"
    assert main(argv + ["--summary", str(summary)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and says in err and "Traceback" not in err
    assert not summary.exists()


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


# ----------------------------------------------------------------------------------- lockstep on one end only
def test_a_companion_without_lockstep_against_a_lockstep_vehicle_names_the_cause(tmp_path, procs):
    """The vehicle waits for clock ticks nobody sends: the companion says so in one line (exit 3), within its
    5 s set-up wait; it used to blame a missing LOCAL_POSITION_NED."""
    port = free_port()
    procs.append(Proc(vehicle(port, 30.0, "--lockstep", wall_timeout=30), "vehicle"))
    c = Proc(companion(port, "passive", 10.0, tmp_path / "s.json"), "companion")
    procs.append(c)
    assert c.wait(timeout=40) == 3, c.stderr
    lines = [ln for ln in c.err_lines if "failsafe" in ln]
    assert lines == ["companion run: failsafe: the vehicle waits for lockstep ticks: add --lockstep\n"], c.stderr
    assert "Traceback" not in c.stderr


def test_a_lockstep_companion_against_a_vehicle_on_its_own_clock_is_told_by_both(tmp_path, procs):
    """Ticks reach a vehicle that runs in real time: the vehicle prints one line naming it (and says so over the
    link), and the companion fails safe naming it too."""
    port = free_port()
    v = Proc(vehicle(port, 30.0, "--speed", "1", wall_timeout=30), "vehicle")
    procs.append(v)
    c = Proc(companion(port, "passive", 10.0, tmp_path / "s.json", "--lockstep"), "companion")
    procs.append(c)
    assert c.wait(timeout=40) == 3, c.stderr
    lines = [ln for ln in c.err_lines if "failsafe" in ln]
    assert lines == ["companion run: failsafe: the vehicle runs on its own clock, not in lockstep: drop --lockstep "
                     "(or start the vehicle with --lockstep)\n"], c.stderr
    assert v.wait_line("this vehicle runs on its own clock: start it with --lockstep", timeout=5), v.stderr
    said = [ln for ln in v.err_lines if "lockstep clock ticks" in ln]
    assert len(said) == 1, v.stderr                       # once, however many ticks came
