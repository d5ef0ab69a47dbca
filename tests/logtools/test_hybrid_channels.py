"""Hybrid power-unit channels from synthetic ArduCopter 4.6 logs with a known truth (hybrid_logs.py)."""

from __future__ import annotations

import numpy as np
import pytest

import logtools
from tests.logtools import hybrid_logs
from tests.logtools.resample_oracle import cell_means


def at(df, t, values):
    """Truth interpolated onto the dataset's grid."""
    return np.interp(df["time_s"].to_numpy(), t, values)


def mean_at(df, t, values):
    """Truth as the dataset holds power, current and flow: its mean over each grid cell (interval means, issue 13)."""
    return cell_means(t, values, df["time_s"].to_numpy())


def meta(df):
    return df.attrs["hybrid_uav"]


@pytest.mark.parametrize("name", ["GEN", "RICH"])
def test_richenpower_generator_and_battery_instances(tmp_path, name):
    p = tmp_path / "rich.bin"
    truth = hybrid_logs.write_richenpower(p, name=name)
    df = logtools.ingest(p)
    m = meta(df)
    ok = df["gen_rpm"].notna()
    assert ok.mean() > 0.95
    # GEN is 1 Hz (rpm stored as uint16); on the 10 Hz grid it is interpolated between its samples.
    np.testing.assert_allclose(df["gen_rpm"][ok], at(df, truth["t1"] + 7e-6, truth["gen_rpm"])[ok], atol=1e-6)
    assert m["sources"]["gen_rpm"] == f"{name}.rpm"
    # Generator electrical comes from the Generator-Elec BAT instance (BATT2_MONITOR=17), battery from instance 0.
    assert m["sources"]["gen_current_a"] == "BAT[1].Curr"
    assert m["sources"]["batt_current_a"] == "BAT[0].Curr"
    g = df["time_s"].to_numpy()
    ok = df["gen_current_a"].notna().to_numpy()
    # Current is an interval mean (charge kept): the truth's mean over each grid cell, to the same 1e-4 A as the
    # point interpolation was held to before (f32 storage of ~30 A: 4e-6 A; the sine between samples: 1e-4 A).
    np.testing.assert_allclose(df["gen_current_a"][ok],
                               mean_at(df, truth["t10"] + 12e-6, truth["gen_current_a"])[ok], atol=1e-4)
    # Power is V*I at each logged sample, then resampled as an interval mean (energy kept): the cell means of the
    # truth's V*I to 1e-6 (f32 storage: 6e-8). This replaces "the product of the resampled V and I to 1e-6", which
    # holds for point values but not in a cell the log covers only in part (the last one), and it is the stronger
    # check: against the truth, not against two other columns of the dataset.
    np.testing.assert_allclose(df["gen_power_w"][ok],
                               mean_at(df, truth["t10"] + 12e-6, truth["gen_voltage_v"] * truth["gen_current_a"])[ok],
                               rtol=1e-6)
    inner = ok.copy()
    inner[[0, -1]] = False  # away from the ends, the product of the resampled V and I still agrees to 1e-6
    np.testing.assert_allclose(df["gen_power_w"][inner], (df["gen_voltage_v"] * df["gen_current_a"])[inner],
                               rtol=1e-6)
    # Generator-Fuel (BATT3_MONITOR=18): CurrTot is % of tank used -> fuel fraction.
    ok = df["fuel_frac"].notna().to_numpy()
    np.testing.assert_allclose(df["fuel_frac"][ok], at(df, truth["t10"] + 13e-6, truth["fuel_frac"])[ok], atol=1e-6)
    assert any("MONITOR=18" in o for o in m["unit_overrides"])
    # Load is what generator and battery give together.
    ok = df["load_power_w"].notna().to_numpy()
    np.testing.assert_allclose(df["load_power_w"][ok], (df["gen_power_w"] + df["batt_power_w"])[ok], rtol=1e-12)
    # Primary EKF core: EK3_PRIMARY=1, whose position is the truth; core 0 is 5 m off.
    assert m["sources"]["x_m"] == "XKF1[core 1].PN"
    ok = df["x_m"].notna().to_numpy()
    np.testing.assert_allclose(df["x_m"][ok], at(df, truth["t10"] + 1e-6, truth["x_m"])[ok], atol=1e-3)
    assert m["vehicle"] == "ArduCopter" and m["notes"]["frame"] == "HEXA/X"
    assert m["notes"]["battery_instance_1"].startswith("BATT2_MONITOR=17")


def test_loweheiser_fuel_flow_label_is_corrected(tmp_path):
    p = tmp_path / "loeg.bin"
    truth = hybrid_logs.write_loweheiser(p)
    df = logtools.ingest(p)
    m = meta(df)
    assert "LOEG.FF: logged as 'l/s', read as 'l/h'" in m["unit_overrides"]
    ok = df["fuel_flow_l_h"].notna().to_numpy()
    assert ok.mean() > 0.95
    # 1.2 l/h, not 1.2 l/s (4320 l/h): the override, checked against the truth to f32 resolution.
    # (Flow is an interval mean: the truth's cell means, at the same tolerance the point values were held to.)
    np.testing.assert_allclose(df["fuel_flow_l_h"][ok], mean_at(df, truth["t"] + 13e-6, truth["fuel_flow_l_h"])[ok],
                               atol=2e-3)
    # Fuel level from the FuelLevel_PWM instance: capacity (ml) minus "mAh" used (really ml).
    ok = df["fuel_l"].notna().to_numpy()
    np.testing.assert_allclose(df["fuel_l"][ok], at(df, truth["t"] + 12e-6, truth["fuel_l"])[ok], atol=1e-5)
    np.testing.assert_allclose(df["fuel_frac"][ok], df["fuel_l"][ok] / 4.0, rtol=1e-12)
    # Fuel used since start from LOEG.FC (litres consumed): the burn over the log.
    used = df["fuel_used_l"].dropna().to_numpy()
    assert abs(used[0]) < 1e-9
    assert used[-1] == pytest.approx(truth["fuel_consumed_l"][-1] - truth["fuel_consumed_l"][0], abs=2e-4)
    np.testing.assert_allclose(df["gen_power_w"].dropna(), 49.0 * 35.0, rtol=1e-6)


def test_efi_consumed_counter_resets_are_joined(tmp_path):
    p = tmp_path / "efi.bin"
    truth = hybrid_logs.write_efi(p)
    df = logtools.ingest(p)
    m = meta(df)
    assert any("MONITOR=11" in o for o in m["unit_overrides"])
    # FuelFlow instance (BATT2_MONITOR=11): Curr is l/h, CurrTot is ml; it is preferred over EFI.
    ok = df["fuel_flow_l_h"].notna().to_numpy()
    np.testing.assert_allclose(df["fuel_flow_l_h"][ok], mean_at(df, truth["t"] + 12e-6, truth["fuel_flow_l_h"])[ok],
                               atol=2e-3)  # an interval mean, as above
    used = df["fuel_used_l"].dropna().to_numpy()
    want = truth["burnt_l"][-1] - truth["burnt_l"][0]
    assert used[-1] == pytest.approx(want, rel=1e-3)
    assert np.all(np.diff(used) >= -1e-9), "fuel used never decreases"
    # Tank from BATT2_CAPACITY: fuel left = 4 l minus what the counter says was burnt.
    assert df["fuel_l"].dropna().iloc[-1] == pytest.approx(4.0 - truth["burnt_l"][-1], abs=1e-4)


def test_efi_counter_alone_is_unreset(tmp_path):
    from logtools.channels import unreset_counter

    v = np.array([0.0, 1.0, 2.0, 0.5, 1.5, 0.2])
    np.testing.assert_allclose(unreset_counter(v), [0.0, 1.0, 2.0, 2.5, 3.5, 3.7])


def test_fuel_cell_tank_fraction(tmp_path):
    p = tmp_path / "iefc.bin"
    truth = hybrid_logs.write_fuel_cell(p)
    df = logtools.ingest(p)
    ok = df["fuel_frac"].notna().to_numpy()
    np.testing.assert_allclose(df["fuel_frac"][ok], at(df, truth["t"] + 3e-6, truth["fuel_frac"])[ok], atol=1e-6)
    assert "IEFC.Tank: logged as '%', read as 'fraction'" in meta(df)["unit_overrides"]
    assert (df["gen_power_w"].dropna() == 650).all()


def test_yaw_crossing_180_is_continuous(tmp_path):
    p = tmp_path / "rich.bin"
    truth = hybrid_logs.write_richenpower(p)
    df = logtools.ingest(p)
    y = df["yaw_rad"].dropna().to_numpy()
    assert (np.abs(y) <= np.pi).all()
    jumps = np.abs(np.angle(np.exp(1j * np.diff(y))))
    assert jumps.max() < np.deg2rad(2.0)  # 40 deg/min: 0.07 deg per 0.1 s step, never a spurious 360
    # and the values are the logged heading, wrapped: the truth (unwrapped so that interpolating it onto the grid
    # does not cut across 360) against the dataset, as an angle difference. 1e-6 rad: ATT.Yaw is float32 degrees (half
    # a unit in the last place near 360 deg is 2.7e-7 rad) and the grid lies microseconds from the samples (0.7 deg/s
    # moves the heading 6e-8 rad in 5 us).
    ok = df["yaw_rad"].notna().to_numpy()
    want = at(df, truth["t10"] + 5e-6, np.unwrap(np.deg2rad(truth["yaw_deg"])))[ok]
    err = np.angle(np.exp(1j * (df["yaw_rad"].to_numpy()[ok] - want)))
    assert np.abs(err).max() < 1e-6, np.abs(err).max()
