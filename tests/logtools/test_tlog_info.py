"""`info` and `ingest` agree, no-monitor sentinels are NaN, and a tlog's firmware comes from AUTOPILOT_VERSION."""

from __future__ import annotations

import os

import numpy as np
import pytest

import logtools
from logtools.pipeline import info
from tests.logtools.test_ingest_tlog import TlogFile
from tests.logpaths import LARGE_BIN, LARGE_TLOG, LARGE_ULOG, SMALL_BIN, SMALL_TLOG, SMALL_ULOG, any_log, shared_log

BATTERY = ("batt_voltage_v", "batt_current_a", "batt_power_w", "batt_soc")
# Columns logtools.dataset computes from others (its _derive): filled in the dataset without being a channel of the
# log; fuel_consumed_l_total is the channel that becomes fuel_used_l.
DERIVED = {"fuel_used_l", "fuel_l", "fuel_frac", "load_power_w", "batt_power_w", "fx_n", "fy_n"}


def _vehicle(path):
    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil

    out = TlogFile(path, t_us=1_700_000_000_000_000)
    return mavutil.mavlink, out, mavutil.mavlink.MAVLink(out, srcSystem=1, srcComponent=1)


def _write_no_monitor_tlog(path, real_voltage_from_s=None):
    """60 s of an ArduCopter without a battery monitor: SYS_STATUS voltage 0 (first half) and UINT16_MAX (second),
    current -1, remaining -1; BATTERY_STATUS with every cell UINT16_MAX, current -1, remaining -1 (common.xml's
    "not sent / unknown" values). With ``real_voltage_from_s``, SYS_STATUS reports 12.6 V and 4.2 A from then on."""
    mav, out, veh = _vehicle(path)
    for k in range(600):
        t_s = k / 10
        out.t_us = 1_700_000_000_000_000 + k * 100_000
        boot_ms = 20_000 + k * 100
        if k % 10 == 0:
            veh.heartbeat_send(2, 3, 0, 0, 4)  # QUADROTOR, ARDUPILOTMEGA
        veh.attitude_send(boot_ms, 0.01 * k % 1, 0.0, 0.0, 0.0, 0.0, 0.0)
        if k % 5 == 0:
            real = real_voltage_from_s is not None and t_s >= real_voltage_from_s
            volt = 12600 if real else (0 if t_s < 30 else 65535)
            curr = 420 if real else -1
            veh.sys_status_send(0, 0, 0, 300, volt, curr, 80 if real else -1, 0, 0, 0, 0, 0, 0)
            veh.battery_status_send(0, 0, 0, 32767, [65535] * 10, -1, -1, -1, -1)
    out.close()


def test_no_monitor_sentinels_are_no_channel(tmp_path):
    p = tmp_path / "nomon.tlog"
    _write_no_monitor_tlog(p)
    d = info(p)
    assert not set(BATTERY) & set(d["channels"]), d["channels"]
    assert "roll_rad" in d["channels"]
    df = logtools.ingest(p)
    m = df.attrs["hybrid_uav"]
    for c in BATTERY:
        assert df[c].isna().all(), c  # not 0 V, not -0.01 A, not -1 %
        assert c not in m["sources"] and c in m["missing_columns"]


def test_sentinels_are_nan_where_a_monitor_reports_part_of_the_time(tmp_path):
    p = tmp_path / "half.tlog"
    _write_no_monitor_tlog(p, real_voltage_from_s=40.0)
    assert {"batt_voltage_v", "batt_current_a", "batt_soc"} <= set(info(p)["channels"])
    df = logtools.ingest(p)
    t = df["time_s"].to_numpy() - 20.0
    v, i = df["batt_voltage_v"].to_numpy(), df["batt_current_a"].to_numpy()
    assert df.attrs["hybrid_uav"]["sources"]["batt_voltage_v"] == "SYS_STATUS.voltage_battery"
    late = t >= 40.5
    np.testing.assert_allclose(v[late & np.isfinite(v)], 12.6, atol=1e-9)
    np.testing.assert_allclose(i[late & np.isfinite(i)], 4.2, atol=1e-9)
    early = t <= 39.0  # the sentinels (0 mV, then UINT16_MAX; -1 cA): NaN, never 0 V or -0.01 A
    assert np.isnan(v[early]).all() and np.isnan(i[early]).all()
    assert np.isfinite(v[late]).mean() > 0.95


FIXTURES = SMALL_BIN + LARGE_BIN + SMALL_TLOG + LARGE_TLOG + SMALL_ULOG + LARGE_ULOG


@pytest.mark.parametrize("name", FIXTURES)
def test_info_and_ingest_agree(name):
    path = any_log(name)
    listed = set(info(path)["channels"])
    try:
        df = logtools.ingest(path)
    except Exception as e:  # a log with no canonical channel at all: info must list none
        assert not listed, f"{name}: info lists {sorted(listed)} but ingest fails ({e})"
        return
    filled = {c for c in df.columns if c != "time_s" and np.isfinite(df[c].to_numpy()).any()}
    as_columns = {"fuel_used_l" if c == "fuel_consumed_l_total" else c for c in listed}
    assert as_columns <= filled, f"{name}: listed by info, all-NaN after ingest: {sorted(as_columns - filled)}"
    extra = filled - as_columns
    assert extra <= DERIVED, f"{name}: filled by ingest, not listed by info: {sorted(extra - DERIVED)}"


def _expected_firmware(msg, vendor="ArduPilot"):
    """The firmware line from pymavlink's decode of AUTOPILOT_VERSION, with its enum's names."""
    from pymavlink import mavutil

    v = msg.flight_sw_version
    kind = mavutil.mavlink.enums["FIRMWARE_VERSION_TYPE"][v & 0xFF].name.removeprefix("FIRMWARE_VERSION_TYPE_")
    text = f"{vendor} V{v >> 24}.{(v >> 16) & 0xFF}.{(v >> 8) & 0xFF}"
    text += "" if kind == "OFFICIAL" else "-" + kind.lower()
    githash = bytes(msg.flight_custom_version).split(b"\0")[0].decode()
    return text + (f" ({githash})" if githash else "")


def test_firmware_from_autopilot_version_of_a_real_tlog():
    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil

    path = shared_log("uavlogviewer_vtol.tlog")
    m = mavutil.mavlink_connection(str(path))
    msg = m.recv_match(type="AUTOPILOT_VERSION")
    m.close()
    want = _expected_firmware(msg)
    assert want == "ArduPilot V3.10.0-dev (f2b4e06)"  # 0x030A0000 and "f2b4e06\0"
    assert info(path)["firmware"] == want
    assert logtools.ingest(path).attrs["hybrid_uav"]["firmware"] == want


@pytest.mark.parametrize("version,custom", [((4 << 24) | (5 << 16) | (5 << 8) | 255, b"1ebd4d99"),
                                            ((4 << 24) | (6 << 16) | (0 << 8) | 192, b"abc1234\0"),
                                            ((3 << 24) | (9 << 16) | (1 << 8) | 128, b"\0" * 8)])
def test_firmware_from_autopilot_version_written_here(tmp_path, version, custom):
    p = tmp_path / "av.tlog"
    mav, out, veh = _vehicle(p)
    veh.heartbeat_send(2, 3, 0, 0, 4)
    veh.attitude_send(1000, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    out.t_us += 100_000
    veh.autopilot_version_send(0, version, 0, 0, 0, list(custom), [0] * 8, [0] * 8, 0, 0, 0)
    out.t_us += 100_000
    veh.attitude_send(1200, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    out.close()
    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil

    m = mavutil.mavlink_connection(str(p))
    msg = m.recv_match(type="AUTOPILOT_VERSION")
    m.close()
    assert info(p)["firmware"] == _expected_firmware(msg)


def test_px4_firmware_hash_is_binary(tmp_path):
    """PX4 sends its git hash as binary (the little-endian image of the hash, low 3 bytes its vendor version):
    'PX4 V1.15.0 (30e763b1a2)' from hash 30e763b1a2..., not text."""
    p = tmp_path / "px4.tlog"
    mav, out, veh = _vehicle(p)
    veh.heartbeat_send(2, 12, 0, 0, 4)  # QUADROTOR, PX4
    veh.attitude_send(1000, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    githash = 0x30E763B1A2C4D5E6
    custom = bytearray(((githash & 0xFFFFFFFFFF000000)).to_bytes(8, "little"))
    custom[0:3] = bytes([1, 2, 3])  # the vendor version PX4 writes over the low bytes
    veh.autopilot_version_send(0, (1 << 24) | (15 << 16) | (0 << 8) | 255, 0, 0, 0, list(custom), [0] * 8, [0] * 8,
                               0, 0, 0)
    veh.attitude_send(1200, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    out.close()
    assert info(p)["firmware"] == "PX4 V1.15.0 (30e763b1a2)"
