"""How long a dispatch decision, the clairvoyant LP and ``companion evaluate`` take (issue 5's speed goals).

Three workloads, each against an anchor measured in the same run:

* ``policy step``  ``dispatch(obs)`` + ``engine_command(obs)`` of every online policy over 6000 control periods of a
  600-s forecast (the MPC re-solves its LP every 2 s: its mean step includes that share, its solve time is shown
  apart); goal < 1 ms per step. Anchor: one 0.1-s step of the plant the policy commands (``sitl.plant.Plant``).
* ``1-h LP``       :func:`companion.optimal.optimal_dispatch_lp` on a 3600-step, 1-s load profile (the filling form;
  HiGHS); goal < 5 s. Anchor: the same LP on 600 steps (so the ratio shows how it scales with the horizon).
* ``evaluate``     ``companion evaluate --missions M1,M2 --seeds 2`` with every policy on 2 processes; goal < 10 min.
  Anchor: the plant alone flying the same 4 missions × 14 flights (what any harness would pay at least).

Run: ``.venv/bin/python -m bench.bench_dispatch [--skip-evaluate]``.
"""

from __future__ import annotations

import argparse
import pathlib
import subprocess
import sys
import tempfile
import time

if __package__ in (None, ""):  # run as a script: make the repository importable
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))

REPO = pathlib.Path(__file__).resolve().parent.parent


def _profile(n: int, seed: int = 0):
    import numpy as np
    rng = np.random.default_rng(seed)
    t = np.arange(n)
    base = np.where((t // 120) % 3 == 0, 1820.0, 1480.0) + np.where((t % 60) < 12, 350.0, 0.0)
    return np.clip(base + rng.normal(0.0, 120.0, n), 300.0, 2450.0)


def plant_step_s(n: int = 3000) -> float:
    import numpy as np
    from sitl.plant import Command, Plant
    plant = Plant(seed=0)
    cmd = Command(np.array([0.0, 0.0, -0.3]))
    for _ in range(50):
        plant.step(cmd, 0.1)
    cmd = Command(np.array([0.5, 0.0, 0.0]))
    t0 = time.perf_counter()
    for _ in range(n):
        plant.step(cmd, 0.1)
    return (time.perf_counter() - t0) / n


def policy_steps() -> dict:
    import numpy as np
    from companion import dispatch as dp
    from sitl.model import params as P
    p = P.default()
    f = _profile(600)
    rng = np.random.default_rng(1)
    out = {}
    for name in dp.DISPATCH_POLICIES:
        pol = dp.make_policy(name)
        pol.reset(p, 0.8, f, 1.0, 600.0)
        soc = 0.8
        t0 = time.perf_counter()
        n = 6000
        for k in range(n):
            load = float(f[k // 10] + rng.normal(0.0, 50.0))
            o = dp.Observation(0.1 * k, 0.1, load, load, 0.0, soc, 47.0, 47.5, 8000.0, True, 2.0, 20.0)
            pol.engine_command(o)
            sp = pol.dispatch(o)
            soc -= (sp or 0.0) * 0.1 / (5.0 * 3600.0 * 46.0)
        out[name] = (time.perf_counter() - t0) / n
    return out


def mpc_solve_s() -> float:
    from companion import dispatch as dp
    from sitl.model import params as P
    pol = dp.Mpc()
    f = _profile(3600)
    pol.reset(P.default(), 0.8, f, 1.0, 3600.0)
    o = dp.Observation(0.0, 0.1, 1500.0, 1500.0, 0.0, 0.8, 47.0, 47.5, 8000.0, True, 2.0, 20.0)
    t0 = time.perf_counter()
    for _ in range(20):
        pol._solve(o)
    return (time.perf_counter() - t0) / 20


def lp_s(n: int, repeats: int = 3) -> float:
    from companion import optimal as opt
    from sitl.model import params as P
    p = P.default()
    load = _profile(n)
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        opt.optimal_dispatch_lp(load, 1.0, p, 0.8)
        best = min(best, time.perf_counter() - t0)
    return best


def evaluate_s() -> tuple[float, float]:
    from companion import dispatch as dp
    from companion import evaluate as ev
    from sitl.model import missions as ms
    from sitl.model import params as P
    p = P.default()
    t0 = time.perf_counter()
    for m in ("M1", "M2"):
        for seed in range(2):
            mission = ms.get_mission(m, seed)
            ev.fly(mission, p, dp.Passive(), 0.8)
    anchor = (time.perf_counter() - t0) * 14 / 2          # 14 flights per group, 2 processes
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        r = subprocess.run([sys.executable, "-m", "companion.cli", "evaluate", "--missions", "M1,M2", "--seeds", "2",
                            "--workers", "2", "-q", "--no-plots", "-o", str(pathlib.Path(tmp) / "r.csv")],
                           cwd=REPO, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        if r.returncode != 0:
            raise SystemExit(f"companion evaluate failed: {r.stderr.strip()}")
    return wall, anchor


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--skip-evaluate", action="store_true")
    args = ap.parse_args(argv)
    anchor = plant_step_s()
    print(f"anchor: one 0.1-s plant step {anchor * 1e3:.3f} ms")
    for name, s in policy_steps().items():
        if s is None:
            continue
        print(f"policy step {name:14s} {s * 1e3:7.3f} ms  = {s / anchor:6.2f}x a plant step  (goal < 1 ms)")
    print(f"mpc: one receding-horizon LP solve (60 x 1 s + 10-s blocks to 30 min) {mpc_solve_s() * 1e3:.1f} ms, "
          f"every 2 s")
    t600, t3600 = lp_s(600), lp_s(3600)
    print(f"clairvoyant LP: 600 steps {t600:.2f} s (anchor), 3600 steps {t3600:.2f} s = {t3600 / t600:.1f}x "
          f"(goal < 5 s)")
    if not args.skip_evaluate:
        wall, anchor_e = evaluate_s()
        print(f"companion evaluate --missions M1,M2 --seeds 2 (2 processes): {wall:.0f} s = {wall / anchor_e:.2f}x "
              f"the plant alone flying the same flights ({anchor_e:.0f} s)  (goal < 600 s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
