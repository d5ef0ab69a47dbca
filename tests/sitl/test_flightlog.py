"""The vehicle's DataFlash log reads back through pymavlink and ingests to the simulator's truth."""

from __future__ import annotations

import dataclasses
import math
import os

import numpy as np

import logtools
from tests.logtools.resample_oracle import cell_means
from sitl.flightlog import write_log


@dataclasses.dataclass(frozen=True)
class S:  # the fields of sitl.plant.PlantState that the log uses
    time_s: float
    pos_ned_m: np.ndarray
    vel_ned_m_s: np.ndarray
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    thrust_n: float
    mass_kg: float
    batt_voltage_v: float
    batt_current_a: float
    batt_consumed_ah: float
    soc: float
    bus_voltage_v: float
    gen_current_a: float
    gen_power_w: float
    engine_rpm: float
    throttle_pct: float
    fuel_flow_l_h: float
    fuel_used_l: float
    batt_power_w: float
    fuel_capacity_l: float = 4.0


def flight(n=3000, dt=0.1):
    out = []
    used = 0.0
    ah = 0.0
    for k in range(n):
        t = 20.0 + k * dt
        flow = 1.2 + 0.3 * math.sin(0.01 * t)
        used += flow * dt / 3600
        i_b = 5.0 * math.sin(0.05 * t)
        ah += i_b * dt / 3600
        v = 48.0 - 0.05 * i_b
        gi = 35.0 + 3 * math.cos(0.03 * t)
        out.append(S(t, np.array([5 * math.sin(0.02 * t), 0.3 * t, -10.0]), np.array([0.1 * math.cos(0.02 * t), 0.3, 0]),
                     0.05 * math.sin(t), -0.03, math.radians(170 + 0.5 * t) % (2 * math.pi) - 0.0, 180.0, 18.0, v, i_b,
                     ah, 0.8 - ah / 5.0, v, gi, v * gi, 7000 + 100 * math.sin(t), 60.0, flow, used, v * i_b))
    return out


def test_log_reads_back_with_pymavlink(tmp_path):
    os.environ["MAVLINK20"] = "1"
    from pymavlink import DFReader

    p = tmp_path / "f.bin"
    write_log(p, flight(300), modes=[4] * 300, noise=False)
    r = DFReader.DFReader_binary(str(p), zero_time_base=True)
    names = set()
    while (m := r.recv_msg()) is not None:
        names.add(m.get_type())
    assert {"ATT", "XKF1", "POS", "CTUN", "RCOU", "BAT", "LOEG", "EFI", "MODE", "PARM", "MSG", "VER", "ORGN"} <= names


def test_round_trip_to_truth(tmp_path):
    st = flight()
    p = tmp_path / "f.bin"
    write_log(p, st, modes=[3] * len(st), noise=False)
    df = logtools.ingest(p)
    m = df.attrs["hybrid_uav"]
    t = np.array([s.time_s for s in st])
    g = df["time_s"].to_numpy()

    def truth(f):
        return np.interp(g, t, np.array([f(s) for s in st]))

    def cells(f):
        # flow and currents are resampled as interval means (logtools.dataset.INTERVAL_MEAN_COLUMNS): their oracle
        # is the truth's mean over each grid cell, as point interpolation is for the other channels
        return cell_means(t, np.array([f(s) for s in st]), g)

    ok = df["fuel_used_l"].notna().to_numpy()
    # Fuel: written as f32 ml (CurrTot) -> 1e-6 l; interpolation across 10 µs of record offset: negligible.
    used = truth(lambda s: s.fuel_used_l)[ok]
    np.testing.assert_allclose(df["fuel_used_l"][ok], used - used[0], atol=1e-5)  # "used since the dataset starts"
    np.testing.assert_allclose(df["fuel_flow_l_h"].dropna(), cells(lambda s: s.fuel_flow_l_h)[df["fuel_flow_l_h"].notna()],
                               atol=1e-4)
    np.testing.assert_allclose(df["fuel_l"].dropna(), 4.0 - truth(lambda s: s.fuel_used_l)[df["fuel_l"].notna()],
                               atol=1e-5)
    np.testing.assert_allclose(df["gen_current_a"].dropna(), cells(lambda s: s.gen_current_a)[df["gen_current_a"].notna()],
                               atol=1e-3)
    np.testing.assert_allclose(df["batt_current_a"].dropna(), cells(lambda s: s.batt_current_a)[df["batt_current_a"].notna()],
                               atol=1e-3)
    np.testing.assert_allclose(df["batt_voltage_v"].dropna(), truth(lambda s: s.batt_voltage_v)[df["batt_voltage_v"].notna()],
                               atol=1e-4)
    np.testing.assert_allclose(df["gen_rpm"].dropna(), truth(lambda s: s.engine_rpm)[df["gen_rpm"].notna()], atol=0.05)
    np.testing.assert_allclose(df["x_m"].dropna(), truth(lambda s: s.pos_ned_m[0])[df["x_m"].notna()], atol=1e-4)
    assert m["sources"]["fuel_flow_l_h"] == "BAT[2].Curr" and m["sources"]["gen_current_a"] == "BAT[1].Curr"
    assert m["notes"]["battery_instance_2"].startswith("BATT3_MONITOR=11")
    assert m["firmware"].startswith("ArduCopter V4.6.2")


def test_noise_is_seeded_and_of_the_stated_size(tmp_path):
    st = flight(2000)
    a, b = tmp_path / "a.bin", tmp_path / "b.bin"
    write_log(a, st, seed=3)
    write_log(b, st, seed=3)
    assert a.read_bytes() == b.read_bytes()
    df = logtools.ingest(a)
    t = np.array([s.time_s for s in st])
    err = df["x_m"] - np.interp(df["time_s"], t, [s.pos_ned_m[0] for s in st])
    assert 0.01 < np.nanstd(err) < 0.03  # 2 cm EKF position noise
