"""How long ``companion plan`` takes on a long mission (issue 17's goal: < 30 s for a 1-h mission).

Workload: :func:`companion.planner.plan` on M3 (the 90-min lawn-mower, 105 legs cut into ~3300 distance steps:
longer than the goal's hour, so a pass is conservative), once without the bound (the plan) and once with it (the
finer DP and two bound LPs). Anchor: :func:`companion.optimal.optimal_dispatch_lp` on a 3600-step, 1-s load
profile, the clairvoyant LP the benchmark already runs, measured in the same run.

Run: ``.venv/bin/python -m bench.bench_plan``.
"""

from __future__ import annotations

import pathlib
import sys
import time

if __package__ in (None, ""):  # run as a script: make the repository importable
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))


def main(argv: list[str] | None = None) -> int:
    import numpy as np

    from companion import optimal as opt
    from companion import planner as pl
    from sitl.model import missions as ms
    from sitl.model import params as P
    p = P.default()
    rng = np.random.default_rng(0)
    load = np.clip(1500.0 + rng.normal(0.0, 150.0, 3600), 300.0, 2450.0)
    t0 = time.perf_counter()
    opt.optimal_dispatch_lp(load, 1.0, p, 0.8)
    t_lp = time.perf_counter() - t0
    m = ms.get_mission("M3", 0)
    t0 = time.perf_counter()
    r = pl.plan(m, p, with_bound=False)
    t_plan = time.perf_counter() - t0
    t0 = time.perf_counter()
    rb = pl.plan(m, p)
    t_bound = time.perf_counter() - t0
    print(f"companion plan M3 ({ms.path_time_s(m):.0f} s path, {len(pl.legs_of(m, pl.PlanLimits().segment_m))} "
          f"pieces -> {len(r.planned.waypoints)} waypoints)")
    print(f"  1-h LP anchor        {t_lp:6.2f} s")
    print(f"  plan (no bound)      {t_plan:6.2f} s   {t_plan / t_lp:5.1f} x the LP   goal < 30 s: "
          f"{'pass' if t_plan < 30.0 else 'FAIL'}")
    print(f"  plan with the bound  {t_bound:6.2f} s   {t_bound / t_lp:5.1f} x the LP   goal < 30 s: "
          f"{'pass' if t_bound < 30.0 else 'FAIL'}   (gap {rb.bound['gap_pct']:.2f} %)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
