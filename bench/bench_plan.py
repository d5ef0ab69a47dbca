"""How long ``companion plan`` takes on a long mission (issue 17's goal: < 30 s for a 1-h mission).

Workloads: :func:`companion.planner.plan`, once without the bound (the plan) and once with it (the finer DP and
two bound LPs), on two missions: the goal's hour (M3's lawn-mower cut after the waypoint where its path passes one
hour, then straight home: :func:`first_hour`) and the whole of M3 (the 90-min lawn-mower, 105 legs cut into ~3500
pieces: half as long again as the goal's hour). Anchor: :func:`companion.optimal.optimal_dispatch_lp` on a
3600-step, 1-s load profile, the clairvoyant LP the benchmark already runs, measured in the same run.

Run: ``.venv/bin/python -m bench.bench_plan``.
"""

from __future__ import annotations

import pathlib
import sys
import time

if __package__ in (None, ""):  # run as a script: make the repository importable
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))


def first_hour(mission):
    """``mission`` flown up to the first waypoint whose leg ends at or after one hour of path time, then home at the
    last leg's speed (its holds kept: M3's first hour has two of its three 5-min hovers)."""
    import dataclasses

    from sitl.model import missions as ms
    wps = mission.waypoints
    for n in range(2, len(wps) + 1):
        cut = dataclasses.replace(mission, waypoints=wps[:n])
        if ms.path_time_s(cut) >= 3600.0:
            break
    home = dataclasses.replace(wps[0], north_m=0.0, east_m=0.0, speed_m_s=wps[n - 1].speed_m_s, hold_s=0.0)
    cut = dataclasses.replace(mission, name=mission.name + "-1h", waypoints=wps[:n] + (home,))
    return dataclasses.replace(cut, duration_s=float(int(ms.path_time_s(cut)) + 10))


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
    m3 = ms.get_mission("M3", 0)
    print(f"  1-h LP anchor        {t_lp:6.2f} s")
    for m in (first_hour(m3), m3):
        t0 = time.perf_counter()
        r = pl.plan(m, p, with_bound=False)
        t_plan = time.perf_counter() - t0
        t0 = time.perf_counter()
        rb = pl.plan(m, p)
        t_bound = time.perf_counter() - t0
        print(f"companion plan {m.name} ({ms.path_time_s(m):.0f} s path, "
              f"{len(pl.legs_of(m, pl.PlanLimits().segment_m))} pieces -> {len(r.planned.waypoints)} waypoints)")
        goal = m.name.endswith("-1h")             # the goal is for an hour; the whole of M3 is shown beside it
        for what, t in (("plan (no bound)    ", t_plan), ("plan with the bound", t_bound)):
            verdict = ("pass" if t < 30.0 else "FAIL") if goal else "(1.5 h: no goal)"
            print(f"  {what}  {t:6.2f} s   {t / t_lp:5.1f} x the LP   goal < 30 s: {verdict}")
        print(f"  gap to the bound     {rb.bound['gap_pct']:.2f} %")
    return 0


if __name__ == "__main__":
    sys.exit(main())
