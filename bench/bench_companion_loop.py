"""``companion run`` in real time against ``sitl run`` (127.0.0.1 UDP): loop timing at 10 and 50 Hz, with and
without ``--rerun-save``.

Each case flies ~20 s of M1 (decentralized dispatch, the default lqr-aware lateral law with the online estimator)
with ``--rate R`` on both sides, real time (no lockstep), and reads the summary JSON: loop overruns, latency p50/p99
and wake-up jitter p50/p99, each also as a fraction of the control period (the anchor), plus the estimator's step
p99 and outliers. Both processes are started here, bounded by ``--wall-timeout`` / ``timeout=``, and killed by pid.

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


def run_case(rate_hz: float, duration_s: float, rerun: bool, folder: Path) -> dict:
    port = _free_port()
    tag = f"{rate_hz:g}hz_{'rerun' if rerun else 'plain'}"
    summary = folder / f"{tag}.json"
    env = dict(os.environ, MAVLINK20="1")
    veh = subprocess.Popen([PY, "-m", "sitl.cli", "run", "--mission", "M1", "--out", f"udp:127.0.0.1:{port}",
                            "--duration", str(duration_s + 30.0), "--rate", f"{rate_hz:g}", "--speed", "1",
                            "--wall-timeout", str(duration_s + 60.0)], cwd=REPO, env=env,
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    args = [PY, "-m", "companion.run_cli", "--connect", f"udpin:127.0.0.1:{port}", "--policy", "decentralized",
            "--mission", "M1", "--duration", str(duration_s), "--rate", f"{rate_hz:g}", "--summary", str(summary),
            "--connect-timeout", "20"]
    if rerun:
        args += ["--rerun-save", str(folder / f"{tag}.rrd")]
    comp = subprocess.Popen(args, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        rc = comp.wait(timeout=duration_s + 60.0)
        err = comp.stderr.read()
    except subprocess.TimeoutExpired:
        rc, err = None, "timeout"
    finally:
        _kill(comp)
        _kill(veh)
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
                tracking_rms_m=s["tracking_rms_m"])


def _f(v, fmt):
    return "-" if v is None else format(v, fmt)


def table(rows: list[dict]) -> str:
    head = (f"{'case':<14}{'steps':>6}{'overruns':>9}{'lat p50 ms':>11}{'lat p99 ms':>11}{'jit p50 ms':>11}"
            f"{'jit p99 ms':>11}{'lat99/T':>8}{'jit99/T':>8}{'est p99 ms':>11}{'outl':>5}")
    lines = [head, "-" * len(head)]
    for r in rows:
        if "error" in r:
            lines.append(f"{r['case']:<14} failed (rc {r['rc']}): {r['error'][0]}")
            continue
        lines.append(f"{r['case']:<14}{r['steps']:>6}{r['loop_overruns']:>9}{_f(r['latency_p50_ms'], '.2f'):>11}"
                     f"{_f(r['latency_p99_ms'], '.2f'):>11}{_f(r['jitter_p50_ms'], '.2f'):>11}"
                     f"{_f(r['jitter_p99_ms'], '.2f'):>11}{_f(r['latency_p99_of_period'], '.3f'):>8}"
                     f"{_f(r['jitter_p99_of_period'], '.3f'):>8}{_f(r['estimator_step_ms_p99'], '.3f'):>11}"
                     f"{_f(r['estimator_outliers'], 'd'):>5}"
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
    print("(lat99/T, jit99/T: p99 as a fraction of the control period T)")
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1))
    return 0 if all("error" not in r for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
