"""The main job on the embedded default: ``make demo``.

What exists so far, end to end (issue 6 turns this into the closed-loop demo with the companion):

1. ``sitl run --mission M1 --auto --speed max --log``: the simulated hybrid hexacopter flies the thesis-like
   10-minute mission with its built-in ArduCopter-like autopilot and writes an ArduCopter 4.6-format DataFlash log;
2. ``logtools ingest``: that log to the canonical dataset (Parquet);
3. ``logtools identify``: the corrected flight-and-fuel model from it, with uncertainty and the time-scale check;
4. the same for a real public ArduCopter log shipped with the repository, to show ingest on real data.
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

import numpy as np

REPO = pathlib.Path(__file__).resolve().parent.parent
REAL_LOG = REPO / "tests" / "data" / "logs" / "spark404_log.bin"  # ArduCopter (EKF2 era), Apache-2.0
MASS_KG = 18.0 + 4.0 * 0.74  # the default airframe's take-off mass with a full 4 l tank (sitl.model.params)


def _tool(name: str) -> list[str]:
    """The console script of this environment (or the module when run from a checkout)."""
    exe = pathlib.Path(sys.executable).with_name(name)
    return [str(exe)] if exe.exists() else [sys.executable, "-m", f"{name}.cli"]


def run(out_dir: str | os.PathLike = REPO / "out" / "demo", mission: str = "M1") -> dict:
    """Fly, log, ingest and identify; returns a summary dict."""
    from logtools.dataset import read_parquet

    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    log = out / f"{mission.lower()}.bin"
    ds = out / f"{mission.lower()}.parquet"
    params = out / f"{mission.lower()}_params.json"
    subprocess.run(_tool("sitl") + ["run", "--mission", mission, "--auto", "--speed", "max", "--log", str(log)],
                   check=True, capture_output=True, text=True, timeout=600)
    subprocess.run(_tool("logtools") + ["ingest", str(log), "-o", str(ds), "--mass-kg", str(MASS_KG), "-q"],
                   check=True, capture_output=True, text=True, timeout=600)
    subprocess.run(_tool("logtools") + ["identify", str(ds), "-o", str(params)], check=True, capture_output=True,
                   text=True, timeout=600)
    df, meta = read_parquet(str(ds))
    ident = json.loads(params.read_text())
    t = df["time_s"].to_numpy()
    speed = np.hypot(df["vx_m_s"], df["vy_m_s"]).to_numpy()
    real = out / "spark404_log.parquet"
    subprocess.run(_tool("logtools") + ["ingest", str(REAL_LOG), "-o", str(real), "-q"], check=True,
                   capture_output=True, text=True, timeout=600)
    real_df, real_meta = read_parquet(str(real))
    used = df["fuel_used_l"].dropna().to_numpy()
    return {
        "log": str(log), "dataset": str(ds), "params": str(params), "rows": len(df),
        "duration_s": float(t[-1] - t[0]), "distance_m": float(np.nansum(speed[:-1] * np.diff(t))),
        "fuel_used_l": float(used[-1]) if used.size else float("nan"),
        "soc_start": float(df["batt_soc"].dropna().iloc[0]), "soc_end": float(df["batt_soc"].dropna().iloc[-1]),
        "mean_gen_power_w": float(np.nanmean(df["gen_power_w"])),
        "identified": {k: v for k, v in ident["params"].items() if k in ("b_x", "b_y", "cda_x", "theta0", "gamma")},
        "not_identifiable": ident.get("not_identifiable", []), "timescale": ident.get("timescale", {}).get("summary"),
        "notes": ident.get("notes", []),
        "real_log": {"file": str(REAL_LOG.name), "rows": len(real_df), "firmware": real_meta.get("firmware"),
                     "vendor": real_meta.get("vendor"), "filled": sorted(real_meta["sources"])},
    }


def main() -> int:
    s = run()
    print(f"sitl M1 flown and logged: {s['log']}")
    print(f"  {s['duration_s']:.0f} s, {s['distance_m']:.0f} m, fuel used {s['fuel_used_l']:.3f} l, "
          f"SOC {s['soc_start']:.2f} -> {s['soc_end']:.2f}, mean generator power {s['mean_gen_power_w']:.0f} W")
    print(f"ingested: {s['dataset']} ({s['rows']} rows at 10 Hz)")
    print(f"identified (hybrid model): {s['params']}")
    for k, v in s["identified"].items():
        if v.get("value") is not None:
            print(f"  {k:<7} {v['value']:.5g} ± {v['std']:.2g} {v['unit']}")
    print(f"  not identifiable from this flight: {', '.join(s['not_identifiable'])}")
    for n in s["notes"]:
        print(f"  note: {n}")
    if s["timescale"]:
        print(f"  {s['timescale']}")
    r = s["real_log"]
    print(f"real log {r['file']} ({r['vendor']}, {r['firmware'] or 'firmware not logged'}): {r['rows']} rows, "
          f"channels {', '.join(r['filled'])}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
