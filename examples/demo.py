"""The main job on the embedded default: ``make demo``.

For now (issue 2 is the first brick): ingest a real public ArduCopter log shipped with the repository into the
canonical dataset, write it as Parquet and print what it holds. Later issues grow this into the closed-loop demo
(vehicle, companion, identification, fuel table).
"""

from __future__ import annotations

import os
import pathlib
import sys

import numpy as np

REPO = pathlib.Path(__file__).resolve().parent.parent
DEFAULT_LOG = REPO / "tests" / "data" / "logs" / "spark404_log.bin"  # ArduCopter (EKF2 era), Apache-2.0


def run(log: str | os.PathLike = DEFAULT_LOG, out_dir: str | os.PathLike = REPO / "out" / "demo") -> dict:
    """Ingest ``log`` into ``out_dir``/<name>.parquet and return a summary dict."""
    from logtools.dataset import read_parquet
    from logtools.pipeline import ingest_to_file

    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    out = out_dir / (pathlib.Path(log).stem + ".parquet")
    meta = ingest_to_file(log, out)
    df, _ = read_parquet(str(out))
    t = df["time_s"].to_numpy()
    speed = np.hypot(df["vx_m_s"], df["vy_m_s"])
    dist = float(np.nansum(speed.to_numpy()[:-1] * np.diff(t)))
    energy_wh = float(np.nansum(df["batt_power_w"].to_numpy()[:-1] * np.diff(t)) / 3600.0)
    return {"log": str(log), "out": str(out), "rows": len(df), "duration_s": float(t[-1] - t[0]),
            "distance_m": dist, "battery_energy_wh": energy_wh, "max_speed_m_s": float(np.nanmax(speed)),
            "vendor": meta["vendor"], "firmware": meta["firmware"], "sources": meta["sources"],
            "missing": meta["missing_columns"]}


def main() -> int:
    s = run(*sys.argv[1:2])
    print(f"ingested {s['log']}")
    print(f"  -> {s['out']}: {s['rows']} rows at 10 Hz, {s['duration_s']:.1f} s of log")
    print(f"  {s['vendor']} {s['firmware'] or '(firmware not logged)'}")
    print(f"  flown {s['distance_m']:.0f} m (max {s['max_speed_m_s']:.1f} m/s), battery gave {s['battery_energy_wh']:.2f} Wh")
    for col, src in sorted(s["sources"].items()):
        print(f"  {col:<15} <- {src}")
    print(f"  no data (not in this log): {', '.join(s['missing'])}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
