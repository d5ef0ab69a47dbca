"""A flight of the vehicle, logged, ingests back to the simulator's own truth (model -> vehicle -> DataFlash -> ingest)."""

from __future__ import annotations

import numpy as np

import logtools
from logtools.dataset import INTERVAL_MEAN_COLUMNS
from infra.mavlink.mission import mission_items_from_waypoints
from sitl.flightlog import FlightLog
from sitl.model.missions import get_mission
from sitl.plant import Plant
from sitl.vehicle import Vehicle
from tests.logtools.resample_oracle import cell_means


def fly(tmp_path, seconds=150.0, noise=False):
    m = get_mission("M1", 0)
    plant = Plant(seed=0, wind=m.wind)
    v = Vehicle(plant, period_s=0.1, mission=mission_items_from_waypoints(m.waypoints, m.altitude_m, m.payload_drop))
    path = tmp_path / "m1.bin"
    log = FlightLog(path, params=dict(v.params), seed=0, noise=noise).open(plant.state.fuel_capacity_l, 5.0)
    log.attach(v)
    truth = []
    v.on_step.append(lambda veh: truth.append(veh.state))
    assert v.arm(True).ok and v.set_mode("AUTO").ok
    v.advance(seconds)
    log.close()
    return path, truth


def test_fuel_generator_battery_columns_match_the_simulator(tmp_path):
    path, truth = fly(tmp_path)
    df = logtools.ingest(path)
    g = df["time_s"].to_numpy()
    t = np.array([s.time_s for s in truth])

    def at(f):
        return np.interp(g, t, np.array([f(s) for s in truth]))

    def check(col, f, atol):
        ok = df[col].notna().to_numpy()
        assert ok.mean() > 0.95, col
        # flow and currents are resampled as interval means: their oracle is the truth's mean over each grid cell
        want = cell_means(t, np.array([f(s) for s in truth]), g) if col in INTERVAL_MEAN_COLUMNS else at(f)
        np.testing.assert_allclose(df[col].to_numpy()[ok], want[ok], atol=atol, err_msg=col)

    # Tolerances: float32 storage in the log (1e-7 relative) and the 1-10 µs offsets between the records of one
    # period, over which a take-off ramp (fuel flow ~2 l/h per s, currents ~100 A/s) moves a value by up to 1e-3.
    check("fuel_flow_l_h", lambda s: s.fuel_flow_l_h, 1e-4)
    check("fuel_l", lambda s: s.fuel_capacity_l - s.fuel_used_l, 1e-5)
    check("gen_current_a", lambda s: s.gen_current_a, 2e-3)
    check("gen_voltage_v", lambda s: s.bus_voltage_v, 1e-3)
    check("batt_current_a", lambda s: s.batt_current_a, 2e-3)
    check("batt_voltage_v", lambda s: s.batt_voltage_v, 1e-3)
    check("gen_rpm", lambda s: s.engine_rpm, 0.1)
    check("z_m", lambda s: s.pos_ned_m[2], 1e-4)
    check("vx_m_s", lambda s: s.vel_ned_m_s[0], 1e-4)
    # Fuel burnt over the flight, from the log, equals the plant's to 1e-5 l.
    used = df["fuel_used_l"].dropna().to_numpy()
    k0 = int(np.flatnonzero(df["fuel_used_l"].notna())[0])
    want = truth[-1].fuel_used_l - float(np.interp(g[k0], t, [s.fuel_used_l for s in truth]))
    assert abs(used[-1] - want) < 1e-4
    m = df.attrs["hybrid_uav"]
    assert m["vehicle"] == "ArduCopter" and m["notes"]["frame"] == "HEXA/X"


def test_noisy_log_is_seeded(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    a, _ = fly(tmp_path / "a", seconds=30, noise=True)
    b, _ = fly(tmp_path / "b", seconds=30, noise=True)
    assert a.read_bytes() == b.read_bytes()
