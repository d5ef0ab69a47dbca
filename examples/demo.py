"""The main job on the embedded default: ``make demo``, the closed loop log -> model -> companion -> vehicle.

1. an identification flight over MAVLink: ``sitl run --mission ID --lockstep`` (slow seeded legs) flown by
   ``companion run --policy excitation --yaw 0`` (the battery stepped, the heading held), its ArduCopter 4.6-format
   DataFlash log through ``logtools ingest`` + ``logtools identify``: the corrected flight-and-fuel model, printed
   beside the plant's own coefficients;
2. two simulated vehicles (``sitl run --mission M1 --lockstep``), each writing a DataFlash log, and ``companion run
   --policy decentralized --compare passive --lockstep --params default --params ident.json``: the companion flies M1
   with the lateral law designed on the identified model (composite LQR with preview) and the decentralized dispatch,
   then the passive baseline, and records the Rerun dashboard (``m1.rrd``; the viewer opens when a display is
   present);
3. the fuel table (raw and SOC-corrected fuel, end SOC, tracking, loop timing) and a real public ArduCopter log
   ingested, to show ingest on real data.
"""

from __future__ import annotations

import json
import os
import pathlib
import socket
import subprocess
import sys

import numpy as np

REPO = pathlib.Path(__file__).resolve().parent.parent
REAL_LOG = REPO / "tests" / "data" / "logs" / "spark404_log.bin"  # ArduCopter (EKF2 era), Apache-2.0
#: the default airframe's take-off mass: dry + payload + a full tank (sitl.model.params: 18 kg)


def _take_off_mass_kg() -> float:
    from sitl.model.params import default
    p = default()
    return p.airframe.take_off_mass_kg + p.fuel.tank_l * p.fuel.density_kg_l


def _tool(name: str) -> list[str]:
    """The console script of this environment (or the module when run from a checkout)."""
    exe = pathlib.Path(sys.executable).with_name(name)
    return [str(exe)] if exe.exists() else [sys.executable, "-m", f"{name}.cli"]


def _free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def _has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def identification_flight(out: pathlib.Path) -> tuple[pathlib.Path, dict]:
    """Mission ID on a lockstep vehicle, flown with the battery stepped and the heading held; its log ingested and
    identified. Returns params.json's path and the flight's summary."""
    port = _free_udp_port()
    log, summary, ds, params = (out / "id.bin", out / "id_summary.json", out / "id.parquet", out / "ident.json")
    veh = subprocess.Popen(_tool("sitl") + ["run", "--mission", "ID", "--lockstep", "--armed-guided", "--out",
                                            f"udp:127.0.0.1:{port}", "--log", str(log), "--wall-timeout", "300"],
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        comp = subprocess.run(_tool("companion") + ["run", "--connect", f"udpin:127.0.0.1:{port}", "--mission", "ID",
                                                    "--policy", "excitation", "--yaw", "0", "--lockstep",
                                                    "--summary", str(summary)],
                              capture_output=True, text=True, timeout=300)
        veh.wait(timeout=60)
    finally:
        if veh.poll() is None:
            veh.kill()
            veh.wait()
    if comp.returncode != 0:
        raise RuntimeError(f"companion run (identification) exited {comp.returncode}: {comp.stderr.strip()[-500:]}")
    subprocess.run(_tool("logtools") + ["ingest", str(log), "-o", str(ds), "--mass-kg", f"{_take_off_mass_kg():.3f}",
                                        "-q"], check=True, capture_output=True, text=True, timeout=600)
    subprocess.run(_tool("logtools") + ["identify", str(ds), "-o", str(params)], check=True, capture_output=True,
                   text=True, timeout=600)
    return params, json.loads(summary.read_text())


def fly_closed_loop(out: pathlib.Path, mission: str = "M1", policy: str = "decentralized",
                    design: pathlib.Path | None = None) -> dict:
    """Two lockstep vehicles on one port, the companion flying ``policy`` then ``passive``; returns its summary."""
    port = _free_udp_port()
    logs = {name: out / f"{mission.lower()}_{name}.bin" for name in (policy, "passive")}

    def vehicle(name):
        return subprocess.Popen(_tool("sitl") + ["run", "--mission", mission, "--lockstep", "--armed-guided", "--out",
                                                 f"udp:127.0.0.1:{port}", "--log", str(logs[name]),
                                                 "--wall-timeout", "300"],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    summary = out / "summary.json"
    rrd = out / f"{mission.lower()}.rrd"
    dash = ["--rerun-spawn"] if _has_display() else ["--rerun-save", str(rrd)]
    started = [vehicle(policy)]
    comp = subprocess.Popen(_tool("companion") + ["run", "--connect", f"udpin:127.0.0.1:{port}", "--policy", policy,
                                                  "--compare", "passive", "--lockstep", "--mission", mission,
                                                  "--summary", str(summary), *dash,
                                                  *(["--params", "default", "--params", str(design)] if design
                                                    else [])],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        started[0].wait(timeout=300)            # the first flight is over: the baseline's vehicle comes up
        started.append(vehicle("passive"))
        _, err = comp.communicate(timeout=300)
    finally:
        for v in (*started, comp):
            if v.poll() is None:
                v.kill()
                v.wait()
    if comp.returncode != 0:
        raise RuntimeError(f"companion run exited {comp.returncode}: {(err or '').strip()[-500:]}")
    s = json.loads(summary.read_text())
    s["logs"] = {k: str(v) for k, v in logs.items()}
    s["rrd"] = str(rrd) if rrd.exists() else None
    return s


def run(out_dir: str | os.PathLike = REPO / "out" / "demo", mission: str = "M1") -> dict:
    """The identification flight and its model, then M1 flown on it (and the baseline); the M1 flight's log
    ingested; returns a summary dict."""
    from logtools.dataset import read_parquet
    from sitl.model import hybrid
    from sitl.model.params import default

    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    params, id_flight = identification_flight(out)
    flight = fly_closed_loop(out, mission, design=params)
    log = pathlib.Path(flight["logs"]["decentralized"])
    ds = out / f"{mission.lower()}.parquet"
    subprocess.run(_tool("logtools") + ["ingest", str(log), "-o", str(ds), "--mass-kg", f"{_take_off_mass_kg():.3f}",
                                        "-q"], check=True, capture_output=True, text=True, timeout=600)
    df, meta = read_parquet(str(ds))
    ident = json.loads(params.read_text())
    truth = hybrid.model_params(default())
    t = df["time_s"].to_numpy()
    speed = np.hypot(df["vx_m_s"], df["vy_m_s"]).to_numpy()
    real = out / "spark404_log.parquet"
    subprocess.run(_tool("logtools") + ["ingest", str(REAL_LOG), "-o", str(real), "-q"], check=True,
                   capture_output=True, text=True, timeout=600)
    real_df, real_meta = read_parquet(str(real))
    used = df["fuel_used_l"].dropna().to_numpy()
    return {
        "flight": flight,
        "log": str(log), "dataset": str(ds), "params": str(params), "rows": len(df),
        "duration_s": float(t[-1] - t[0]), "distance_m": float(np.nansum(speed[:-1] * np.diff(t))),
        "fuel_used_l": float(used[-1]) if used.size else float("nan"),
        "soc_start": float(df["batt_soc"].dropna().iloc[0]), "soc_end": float(df["batt_soc"].dropna().iloc[-1]),
        "mean_gen_power_w": float(np.nanmean(df["gen_power_w"])),
        "identification_flight": id_flight,
        "identified": {k: v for k, v in ident["params"].items() if k in ("b_x", "b_y", "cda_x", "theta0", "gamma")},
        "truth": {"b_x": truth.b_x_n_s_m, "b_y": truth.b_y_n_s_m, "cda_x": truth.cda_x_m2,
                  "theta0": truth.theta0_kg_s, "gamma": truth.gamma_kg_j},
        "not_identifiable": ident.get("not_identifiable", []), "timescale": ident.get("timescale", {}).get("summary"),
        "notes": ident.get("notes", []),
        "real_log": {"file": str(REAL_LOG.name), "rows": len(real_df), "firmware": real_meta.get("firmware"),
                     "vendor": real_meta.get("vendor"), "filled": sorted(real_meta["sources"])},
    }


def main() -> int:
    s = run()
    f = s["flight"]
    i = s["identification_flight"]
    print(f"identification flight (mission ID, battery stepped, heading held): {i['flown_s']:.0f} s, "
          f"tracking {i['tracking_rms_m']:.2f} m")
    print(f"identified (hybrid model): {s['params']}")
    for k, v in s["identified"].items():
        if v.get("value") is not None:
            print(f"  {k:<7} {v['value']:.5g} ± {v['std']:.2g} {v['unit']}   (the plant: {s['truth'][k]:.5g})")
    print(f"  not identifiable from this flight: {', '.join(s['not_identifiable'])}")
    for n in s["notes"]:
        print(f"  note: {n}")
    if s["timescale"]:
        print(f"  {s['timescale']}")
    rows = [("decentralized", f), ("passive", f.get("compare") or {})]
    print(f"M1 flown over MAVLink (lockstep), lateral law {f.get('lateral')} designed on the identified model: "
          f"companion + sitl")
    print(f"  {'policy':<14} {'fuel l':>8} {'corrected l':>12} {'SOC end':>8} {'track RMS m':>12} "
          f"{'violations s':>13} {'x real time':>12} {'overruns':>9}")
    for name, r in rows:
        if not r:
            continue
        print(f"  {name:<14} {r['fuel_used_l']:8.4f} {r['fuel_used_corrected_l']:12.4f} {r['soc_end']:8.3f} "
              f"{r['tracking_rms_m']:12.2f} {r['violations_s']:13.1f} {r.get('speed_x_real_time', float('nan')):12.0f} "
              f"{r['loop_overruns']:9d}")
    if "saving_vs_passive_pct" in f:
        print(f"  decentralized vs passive, corrected fuel: {f['saving_vs_passive_pct']:+.2f} % "
              f"(a passive battery is often within 0.2 % of the optimum: see docs/companion.md's tables)")
    print(f"  loop latency p50 {f['latency_p50_ms']:.2f} ms, p99 {f['latency_p99_ms']:.2f} ms")
    if f.get("rrd"):
        print(f"dashboard recording: {f['rrd']}  (open it with: rerun {f['rrd']})")
    print(f"flight log: {s['log']}")
    print(f"  {s['duration_s']:.0f} s, {s['distance_m']:.0f} m, fuel used {s['fuel_used_l']:.3f} l, "
          f"SOC {s['soc_start']:.2f} -> {s['soc_end']:.2f}, mean generator power {s['mean_gen_power_w']:.0f} W")
    print(f"ingested: {s['dataset']} ({s['rows']} rows at 10 Hz)")
    r = s["real_log"]
    print(f"real log {r['file']} ({r['vendor']}, {r['firmware'] or 'firmware not logged'}): {r['rows']} rows, "
          f"channels {', '.join(r['filled'])}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
