"""``companion run`` in real time against ``sitl run`` (127.0.0.1 UDP): loop timing at 10 and 50 Hz, with and
without ``--rerun-save``.

Each case flies ~20 s of M1 (decentralized dispatch, the default lqr-aware lateral law with the online estimator)
with ``--rate R`` on both sides, real time (no lockstep), and reads the summary JSON: loop overruns, latency p50/p99
and wake-up jitter p50/p99, each also as a fraction of the control period (the anchor), plus the estimator's step
p99 and outliers. Both processes are started here, bounded by ``--wall-timeout`` / ``timeout=``, and killed by pid.

The machine's own stalls are the second anchor: a probe process per CPU (:func:`probe`, pinned) sleeps 1 ms at a
time through each case and records every wake-up more than ``STALL_MS`` late, on the same CLOCK_MONOTONIC as the
companion's overrun records. An overrun whose period overlaps such a stall is counted as "during a machine stall".
On this shared virtual machine most stalls hold both virtual CPUs at once (measured: 10 of 12 in 20 s seen by both
probes, 20-50 ms each, up to ~140 ms at times, with nothing else running and no steal time reported): every process
stops, the vehicle and the companion alike, and no code in the loop can prevent it.

    python -m bench.bench_companion_loop [--duration 20] [--rates 10 50] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PY = sys.executable
if __package__ in (None, ""):  # run as a script: make the repository importable
    sys.path.insert(0, str(REPO))
from bench.bench_sitl import _free_port  # noqa: E402


def _kill(p: subprocess.Popen) -> None:
    if p.poll() is None:
        os.kill(p.pid, signal.SIGKILL)
        p.wait(5)


STALL_MS = 20.0
_PROBE = """
import sys, time
end = time.monotonic() + float(sys.argv[2])
limit = float(sys.argv[3]) / 1e3
prev = time.monotonic()
with open(sys.argv[1], "w") as out:
    while prev < end:
        time.sleep(0.001)
        now = time.monotonic()
        if now - prev > limit:
            out.write(f"{prev!r} {now - prev!r}\\n")
            out.flush()
        prev = now
"""


def probe(path: Path, seconds: float, cpu: int | None = None) -> subprocess.Popen:
    """Start the stall probe (pinned to ``cpu`` when given): each line of ``path`` is ``monotonic start s, length
    s`` of a stall (at most ``seconds`` long; killed when the case ends)."""
    pre = (lambda: os.sched_setaffinity(0, {cpu})) if cpu is not None else None
    return subprocess.Popen([PY, "-c", _PROBE, str(path), f"{seconds:g}", f"{STALL_MS:g}"], preexec_fn=pre)


def read_stalls(path: Path) -> list[tuple[float, float]]:
    if not path.exists():
        return []
    return [tuple(map(float, ln.split())) for ln in path.read_text().splitlines() if ln.count(" ") == 1]


def stalls_during(overruns: list[dict], stalls: list, period_s: float) -> int:
    """How many overruns overlap a probe stall (deadline .. end of the late work)."""
    n = 0
    for o in overruns:
        a = o["monotonic_s"]
        b = a + period_s + o["late_ms"] / 1e3
        n += any(s0 < b and a < s0 + d for s0, d in stalls)
    return n


def run_case(rate_hz: float, duration_s: float, rerun: bool, folder: Path) -> dict:
    port = _free_port()
    tag = f"{rate_hz:g}hz_{'rerun' if rerun else 'plain'}"
    summary = folder / f"{tag}.json"
    env = dict(os.environ, MAVLINK20="1")
    veh = subprocess.Popen([PY, "-m", "sitl.cli", "run", "--mission", "M1", "--out", f"udp:127.0.0.1:{port}",
                            "--duration", str(duration_s + 30.0), "--rate", f"{rate_hz:g}", "--speed", "1",
                            "--wall-timeout", str(duration_s + 60.0), "--armed-guided"], cwd=REPO, env=env,
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    args = [PY, "-m", "companion.run_cli", "--connect", f"udpin:127.0.0.1:{port}", "--policy", "decentralized",
            "--mission", "M1", "--duration", str(duration_s), "--rate", f"{rate_hz:g}", "--summary", str(summary),
            "--connect-timeout", "20"]
    if rerun:
        args += ["--rerun-save", str(folder / f"{tag}.rrd")]
    comp = subprocess.Popen(args, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    # one probe per CPU, pinned: a stall of one virtual CPU only is seen by its own probe
    cpus = sorted(os.sched_getaffinity(0))
    probe_files = [folder / f"{tag}.stalls.{c}.txt" for c in cpus]
    probes = [probe(f, duration_s + 60.0, c) for f, c in zip(probe_files, cpus)]
    try:
        rc = comp.wait(timeout=duration_s + 60.0)
        err = comp.stderr.read()
    except subprocess.TimeoutExpired:
        rc, err = None, "timeout"
    finally:
        _kill(comp)
        _kill(veh)
        for pr in probes:
            _kill(pr)
    stalls = [st for f in probe_files for st in read_stalls(f)]
    if not summary.exists():
        return dict(case=tag, rate_hz=rate_hz, rerun=rerun, rc=rc, error=err.strip().splitlines()[-1:] or ["?"])
    s = json.loads(summary.read_text())
    period_ms = 1e3 * s["control_period_s"]

    def frac(key):
        v = s.get(key)
        return None if v is None else v / period_ms

    return dict(case=tag, rate_hz=rate_hz, rerun=rerun, rc=rc, reason=s.get("reason", ""), steps=s["steps"],
                period_ms=period_ms,
                loop_overruns=s["loop_overruns"], overrun_frac=s["loop_overruns"] / max(s["steps"], 1),
                plan_late=s["plan_late"],
                latency_p50_ms=s["latency_p50_ms"], latency_p99_ms=s["latency_p99_ms"],
                jitter_p50_ms=s["jitter_p50_ms"], jitter_p99_ms=s["jitter_p99_ms"],
                latency_p50_of_period=frac("latency_p50_ms"), latency_p99_of_period=frac("latency_p99_ms"),
                jitter_p50_of_period=frac("jitter_p50_ms"), jitter_p99_of_period=frac("jitter_p99_ms"),
                estimator_step_ms_p99=s.get("estimator_step_ms_p99"), estimator_outliers=s.get("estimator_outliers"),
                tracking_rms_m=s["tracking_rms_m"],
                overruns_in_stall=stalls_during(s.get("overruns", []), stalls, s["control_period_s"]),
                machine_stalls=len(stalls), machine_stall_max_ms=1e3 * max((d for _, d in stalls), default=0.0),
                machine_stalls_over_period=sum(d > s["control_period_s"] for _, d in stalls),
                deaf_count=s.get("deaf_count"), deaf_max_ms=s.get("deaf_max_ms"))


def _f(v, fmt):
    return "-" if v is None else format(v, fmt)


def table(rows: list[dict]) -> str:
    head = (f"{'case':<14}{'steps':>6}{'overruns':>9}{'in stall':>9}{'lat p50 ms':>11}{'lat p99 ms':>11}"
            f"{'jit p50 ms':>11}{'jit p99 ms':>11}{'lat99/T':>8}{'jit99/T':>8}{'est p99 ms':>11}{'outl':>5}"
            f"{'stalls':>7}{'>T':>4}{'max ms':>7}")
    lines = [head, "-" * len(head)]
    for r in rows:
        if "error" in r:
            lines.append(f"{r['case']:<14} failed (rc {r['rc']}): {r['error'][0]}")
            continue
        lines.append(f"{r['case']:<14}{r['steps']:>6}{r['loop_overruns']:>9}{r['overruns_in_stall']:>9}"
                     f"{_f(r['latency_p50_ms'], '.2f'):>11}"
                     f"{_f(r['latency_p99_ms'], '.2f'):>11}{_f(r['jitter_p50_ms'], '.2f'):>11}"
                     f"{_f(r['jitter_p99_ms'], '.2f'):>11}{_f(r['latency_p99_of_period'], '.3f'):>8}"
                     f"{_f(r['jitter_p99_of_period'], '.3f'):>8}{_f(r['estimator_step_ms_p99'], '.3f'):>11}"
                     f"{_f(r['estimator_outliers'], 'd'):>5}{r['machine_stalls']:>7}{r['machine_stalls_over_period']:>4}"
                     f"{r['machine_stall_max_ms']:>7.0f}"
                     + ("" if r["rc"] == 0 else f"  exit {r['rc']}: {r.get('reason', '')}"))
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--rates", type=float, nargs="+", default=[10.0, 50.0])
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-companion-") as tmp:
        for rate in a.rates:
            for rerun in (False, True):
                t0 = time.monotonic()
                rows.append(run_case(rate, a.duration, rerun, Path(tmp)))
                rows[-1]["wall_s"] = time.monotonic() - t0
    print(table(rows))
    print("(lat99/T, jit99/T: p99 as a fraction of the control period T; in stall: overruns whose period overlaps "
          f"a stall of the machine seen by the probe; stalls: the probe's wake-ups > {STALL_MS:g} ms late, >T: "
          "of those longer than the period, max ms: the longest)")
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1))
    return 0 if all("error" not in r for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
