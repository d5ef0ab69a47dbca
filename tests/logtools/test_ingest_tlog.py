"""Ingest of MAVLink telemetry logs: the vehicle's system, boot time, and the hybrid messages' units."""

from __future__ import annotations

import struct

import numpy as np
import pytest

import logtools
from tests.logpaths import LARGE_TLOG, SMALL_TLOG, any_log
from tests.logtools.resample_oracle import cell_means


class TlogFile:
    """pymavlink's encoder writing into a tlog: each frame after its 8-byte big-endian receive time in µs."""

    def __init__(self, path, t_us: int = 0):
        self.f = open(path, "wb")
        self.t_us = t_us

    def write(self, frame):
        self.f.write(struct.pack(">Q", self.t_us) + bytes(frame))

    def close(self):
        self.f.close()


def write_hybrid_tlog(path, reboot_at_s=None):
    """60 s at 10 Hz of what an ArduCopter hybrid streams, received from 1.7e9 s UNIX time; optional reboot."""
    from pymavlink import mavutil

    mav2 = mavutil.mavlink
    out = TlogFile(path)
    veh = mav2.MAVLink(out, srcSystem=1, srcComponent=1)
    gcs = mav2.MAVLink(out, srcSystem=255, srcComponent=190)
    t0 = 1_700_000_000_000_000
    boot0_ms = 50_000
    truth = {"t": [], "x": [], "roll": [], "rpm": [], "flow": [], "consumed": [], "v": [], "i": [], "pg": []}
    for k in range(600):
        t_s = k / 10
        out.t_us = t0 + k * 100_000
        boot_ms = boot0_ms + k * 100
        if reboot_at_s is not None and t_s >= reboot_at_s:
            boot_ms = 2_000 + (k - int(reboot_at_s * 10)) * 100  # back to a few seconds after boot
        if k % 10 == 0:
            veh.heartbeat_send(13, 3, 0, 4, 4)  # HEXAROTOR, ARDUPILOTMEGA
            gcs.heartbeat_send(6, 8, 0, 0, 0)
        x = 0.5 * t_s
        roll = 0.1 * np.sin(t_s)
        veh.local_position_ned_send(boot_ms, x, 0.0, -10.0, 0.5, 0.0, 0.0)
        out.t_us += 1000
        veh.attitude_send(boot_ms, roll, 0.0, 0.0, 0.0, 0.0, 0.0)
        out.t_us += 1000
        v, i = 49.0 - 0.01 * t_s, 5.0 + t_s / 60
        veh.sys_status_send(0, 0, 0, 500, int(v * 1000), int(i * 100), 80, 0, 0, 0, 0, 0, 0)
        rpm = 6000 + 10 * k
        pg = 1500.0 + t_s
        veh.generator_status_send(4, rpm, i, 40.0, pg, v, 50, float("nan"), 70, 100 + k // 10, 10000)
        flow = 20.0 + np.cos(t_s)  # cm³/min
        consumed = 100.0 + 0.35 * k
        veh.efi_status_send(1, 0.0, float(rpm), consumed, flow, 50.0, 40.0, 1.0, 101.0, 80.0, 30.0, 150.0, 10.0, 2.0,
                            900.0, 40.0, 0.0)
        truth["t"].append((boot_ms / 1000.0))
        for key, val in (("x", x), ("roll", roll), ("rpm", rpm), ("flow", flow), ("consumed", consumed),
                         ("v", v), ("i", i), ("pg", pg)):
            truth[key].append(val)
    out.f.close()
    return {k: np.array(v, float) for k, v in truth.items()}


def test_hybrid_tlog_channels(tmp_path):
    p = tmp_path / "h.tlog"
    tr = write_hybrid_tlog(p)
    df = logtools.ingest(p)
    m = df.attrs["hybrid_uav"]
    assert m["vendor"] == "ArduPilot" and m["vehicle"] == "HEXAROTOR"
    g = df["time_s"].to_numpy()
    assert g[0] == pytest.approx(50.0) and g[-1] == pytest.approx(109.9)

    def at(key):
        return np.interp(g, tr["t"], tr[key])

    def mean_at(key):
        return cell_means(tr["t"], tr[key], g)

    np.testing.assert_allclose(df["x_m"], at("x"), atol=1e-5)  # float32 on the wire
    np.testing.assert_allclose(df["roll_rad"], at("roll"), atol=1e-6)
    ok = df["gen_rpm"].notna()
    np.testing.assert_allclose(df["gen_rpm"][ok], at("rpm")[ok], atol=1.0)  # GENERATOR_STATUS rpm is uint16
    # EFI fuel flow is cm³/min on the wire: 20 cm³/min = 1.2 l/h.
    ok = df["fuel_flow_l_h"].notna()
    # (An interval mean, energy-conserving: the truth's mean over each grid cell, at the point values' tolerance.)
    np.testing.assert_allclose(df["fuel_flow_l_h"][ok], 0.06 * mean_at("flow")[ok], atol=1e-4)
    used = df["fuel_used_l"].dropna().to_numpy()
    assert used[-1] == pytest.approx((tr["consumed"][-1] - tr["consumed"][0]) / 1000, abs=1e-3)
    # SYS_STATUS: mV and cA; receive-time placement onto boot time, within one 10 Hz period.
    ok = df["batt_voltage_v"].notna()
    np.testing.assert_allclose(df["batt_voltage_v"][ok], at("v")[ok], atol=2e-3)
    np.testing.assert_allclose(df["gen_power_w"].dropna(), mean_at("pg")[df["gen_power_w"].notna()], atol=0.2)
    # Load power (40 A times the bus voltage) is an interval mean: against the truth's cell means, at the tolerance the
    # product with the point-resampled voltage was held to (a cell half outside the log differs from that product).
    ok = df["load_power_w"].notna()
    np.testing.assert_allclose(df["load_power_w"][ok], 40.0 * mean_at("v")[ok], rtol=1e-6)


def test_reboot_keeps_the_longest_boot_session(tmp_path):
    p = tmp_path / "r.tlog"
    write_hybrid_tlog(p, reboot_at_s=20.0)
    df = logtools.ingest(p)
    m = df.attrs["hybrid_uav"]
    assert any("booted 2 times" in w for w in m["warnings"])
    t = df["time_s"].to_numpy()
    # The 40 s after the reboot (boot time 2.0..41.9 s) is longer than the 20 s before it.
    assert t[0] == pytest.approx(2.0) and t[-1] == pytest.approx(41.9)
    assert np.isfinite(df["x_m"]).all()


@pytest.mark.parametrize("name", SMALL_TLOG + LARGE_TLOG)
def test_fixture_tlogs_ingest(name, tmp_path):
    df = logtools.ingest(any_log(name))
    assert np.all(np.diff(df["time_s"]) > 0)
    m = df.attrs["hybrid_uav"]
    if name != "pymavlink_battery_status.tlog":
        assert m["vendor"] == "ArduPilot" and np.isfinite(df["x_m"]).any() and np.isfinite(df["roll_rad"]).any()
    assert (df["batt_voltage_v"].dropna() > 0).all()
