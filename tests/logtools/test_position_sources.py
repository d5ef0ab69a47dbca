"""Position and velocity from the best source per span (logtools.channels.position): the projection of geodetic
fixes against the EKF's local position on real logs, the merge on the swift tlog (LOCAL_POSITION_NED for 26 % of
the flight, GLOBAL_POSITION_INT for 98 %), and an ArduCopter 3.1 log (GPS, no EKF) written here byte by byte."""

from __future__ import annotations

import math
import os
import struct

import numpy as np
import pytest

import logtools
from logtools.channels.ardupilot import position_tracks
from logtools.channels.ardupilot_fields import ArduPilotFields
from logtools.channels.extraction import Extraction
from logtools.channels.position import Origin, Track, measure_offset, merge, project_ned
from tests.logpaths import REPO, shared_log

# The comparison of projected GLOBAL_POSITION_INT with LOCAL_POSITION_NED (issue 13): horizontal, metres.
HORIZONTAL_TOL_M = 2.0


def _tlog_positions(path):
    """LOCAL_POSITION_NED and GLOBAL_POSITION_INT of system 1 as pymavlink decodes them, each row tagged with its
    boot session (a new session where time_boot_ms goes back), on time_boot_ms in seconds."""
    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil

    m = mavutil.mavlink_connection(str(path))
    lp, gp = [], []
    session, last_boot = 0, None
    while True:
        r = m.recv_match(type=["LOCAL_POSITION_NED", "GLOBAL_POSITION_INT"])
        if r is None:
            break
        if r.get_srcSystem() != 1:
            continue
        if r.get_type() == "GLOBAL_POSITION_INT":
            if last_boot is not None and r.time_boot_ms < last_boot - 1000:
                session += 1
            last_boot = r.time_boot_ms
            if r.lat != 0 or r.lon != 0:
                gp.append((session, r.time_boot_ms * 1e-3, r.lat * 1e-7, r.lon * 1e-7, r.alt * 1e-3))
        else:
            lp.append((session, r.time_boot_ms * 1e-3, r.x, r.y, r.z, r.vx, r.vy, r.vz))
    m.close()
    return np.array(lp), np.array(gp)


def _longest_session(lp, gp):
    """The LOCAL_POSITION_NED rows of the boot session a dataset holds: the longest (as the tlog reader keeps)."""
    ids = np.unique(gp[:, 0])
    longest = ids[np.argmax([np.ptp(gp[gp[:, 0] == s, 1]) for s in ids])]
    return lp[lp[:, 0] == longest]


def _residuals_per_session(lp, gp, project):
    """For each boot session with both messages: LOCAL_POSITION_NED minus the projected GLOBAL_POSITION_INT
    (interpolated at the LOCAL_POSITION_NED times, where two fixes less than 1 s apart bracket them), less the
    session's median offset (the fixes are projected about the first one, the EKF origin is not in these tlogs)."""
    out = []
    for s in np.unique(lp[:, 0]):
        L, G = lp[lp[:, 0] == s], gp[gp[:, 0] == s]
        if len(G) < 2:
            continue
        n, e, d = project(G)
        tg, tl = G[:, 1], L[:, 1]
        j = np.clip(np.searchsorted(tg, tl), 1, len(tg) - 1)
        ok = (tl >= tg[0]) & (tl <= tg[-1]) & (tg[j] - tg[j - 1] < 1.0)
        if not ok.any():
            continue
        r = np.stack([L[ok, 2 + k] - np.interp(tl[ok], tg, c) for k, c in enumerate((n, e, d))], axis=1)
        out.append(r - np.median(r, axis=0))
    return np.concatenate(out)


@pytest.mark.parametrize("name", ["pymavlink_swift_flight.tlog", "dronekit_python_flight.tlog"])
def test_projected_global_position_matches_local_position_ned(name):
    lp, gp = _tlog_positions(shared_log(name))

    def ours(G):
        o = Origin(G[0, 2], G[0, 3], G[0, 4], "first fix", False)
        return project_ned(G[:, 2], G[:, 3], G[:, 4], o)

    r = _residuals_per_session(lp, gp, ours)
    assert len(r) > 1000
    h = np.hypot(r[:, 0], r[:, 1])
    # 2 m: the bound. Measured 1.06 / 1.57 m (swift, its two sessions with both) and 1.5 m (dronekit)
    # at worst, 0.6-0.7 m at the 95th percentile: the messages are sent at different instants and interpolated.
    assert h.max() < HORIZONTAL_TOL_M, f"{name}: worst horizontal difference {h.max():.2f} m"
    # Down: GLOBAL_POSITION_INT.alt against LOCAL_POSITION_NED.z, measured 2.1 m at worst (swift).
    assert np.abs(r[:, 2]).max() < 3.0

    def without_longitude_scale(G):  # the same comparison with a projection that forgets cos(latitude)
        n, e, d = ours(G)
        return n, e / math.cos(math.radians(G[0, 2])), d

    bad = _residuals_per_session(lp, gp, without_longitude_scale)
    assert np.hypot(bad[:, 0], bad[:, 1]).max() > 2 * HORIZONTAL_TOL_M, "the comparison must be able to fail"


def test_swift_tlog_position_from_both_sources():
    path = shared_log("pymavlink_swift_flight.tlog")
    df = logtools.ingest(path)
    m = df.attrs["hybrid_uav"]
    t = df["time_s"].to_numpy()
    x, y = df["x_m"].to_numpy(), df["y_m"].to_numpy()
    span = t[-1] - t[0]
    assert np.isfinite(x).mean() >= 0.90 and np.isfinite(df["vx_m_s"]).mean() >= 0.90  # measured 97.9 %
    spans = m["source_spans"]["x_m"]
    ekf_s = sum(s["end_s"] - s["start_s"] for s in spans if s["source"] == "LOCAL_POSITION_NED.x")
    geo_s = sum(s["end_s"] - s["start_s"] for s in spans if s["source"].startswith("GLOBAL_POSITION_INT.lat"))
    assert 0.20 < ekf_s / span < 0.32, "LOCAL_POSITION_NED covers about 26 % of this flight"
    assert (ekf_s + geo_s) / span > 0.90
    assert "LOCAL_POSITION_NED.x" in m["sources"]["x_m"] and "GLOBAL_POSITION_INT.lat" in m["sources"]["x_m"]
    assert "shifted into the EKF's frame" in m["notes"]["position_alignment"]

    # Where LOCAL_POSITION_NED has a run, the dataset is LOCAL_POSITION_NED (linear between its samples; float32 on
    # the wire, so 1e-4 m).
    kept = _longest_session(*_tlog_positions(path))
    for s in spans:
        if s["source"] != "LOCAL_POSITION_NED.x":
            continue
        inside = (t >= s["start_s"]) & (t <= s["end_s"]) & np.isfinite(x)
        np.testing.assert_allclose(x[inside], np.interp(t[inside], kept[:, 1], kept[:, 2]), atol=1e-4)

    # No jump at the seams beyond the projection's difference: each grid step across a seam moves by at most the
    # speed times the step plus the 2 m bound (measured: 0.27 m at worst).
    v = np.hypot(df["vx_m_s"].to_numpy(), df["vy_m_s"].to_numpy())
    seams = 0
    for a, b in zip(spans[:-1], spans[1:]):
        i, j = np.searchsorted(t, a["end_s"]) - 1, np.searchsorted(t, b["start_s"]) + 1
        seg = slice(max(i, 0), min(j + 1, t.size))
        step = np.hypot(np.diff(x[seg]), np.diff(y[seg]))
        ok = np.isfinite(step)
        if ok.any():
            seams += 1
            assert np.max(step[ok] - 0.1 * np.nanmax(v[seg])) < HORIZONTAL_TOL_M
    assert seams >= 10
    # Down has no jump either (alt's 587 m step when home is set is not used about a first fix; measured 2.6 m
    # between grid points at worst, where relative_alt meets LOCAL_POSITION_NED.z).
    assert np.nanmax(np.abs(np.diff(df["z_m"].to_numpy()))) < 3.5


def test_global_position_alone_after_local_is_removed(tmp_path):
    """The swift tlog without its LOCAL_POSITION_NED: every position comes from GLOBAL_POSITION_INT, about the first
    fix; after one constant shift it is LOCAL_POSITION_NED to 2 m wherever the original had both."""
    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil

    src = shared_log("pymavlink_swift_flight.tlog")
    out = tmp_path / "no_local.tlog"
    m = mavutil.mavlink_connection(str(src))
    with open(out, "wb") as f:
        while True:
            r = m.recv_match()
            if r is None:
                break
            if r.get_type() in ("LOCAL_POSITION_NED", "BAD_DATA"):
                continue
            f.write(struct.pack(">Q", int(round(r._timestamp * 1e6))) + bytes(r.get_msgbuf()))
    m.close()
    df = logtools.ingest(out)
    meta = df.attrs["hybrid_uav"]
    assert meta["sources"]["x_m"] == "GLOBAL_POSITION_INT.lat projected north of first valid GLOBAL_POSITION_INT fix"
    assert "no EKF position in the log" in meta["notes"]["position_alignment"]
    t, x, y = df["time_s"].to_numpy(), df["x_m"].to_numpy(), df["y_m"].to_numpy()
    assert np.isfinite(x).mean() >= 0.90
    kept = _longest_session(*_tlog_positions(src))
    ok = np.isfinite(np.interp(kept[:, 1], t, x))
    dx = kept[ok, 2] - np.interp(kept[ok, 1], t, x)
    dy = kept[ok, 3] - np.interp(kept[ok, 1], t, y)
    h = np.hypot(dx - np.median(dx), dy - np.median(dy))
    assert ok.sum() > 500 and h.max() < HORIZONTAL_TOL_M  # measured 1.06 m (95th percentile 0.58 m)
    # Velocity: GLOBAL_POSITION_INT's (cm/s) against LOCAL_POSITION_NED's. This firmware sends vz positive up,
    # which the sign test finds (its correction is recorded); measured 95th percentiles 0.28, 0.20, 0.20 m/s and
    # 0.59, 0.49, 0.71 m/s at worst (different instants, 3-5 Hz): 0.5 and 1 m/s.
    assert any(o.startswith("GLOBAL_POSITION_INT.vz: sent positive up") for o in meta["unit_overrides"])
    # Down from relative_alt (alt jumps by the home altitude, 587 m, when home is set at 89 s): against
    # LOCAL_POSITION_NED.z after one shift, measured 2.93 m at worst, 1.05 m at the 95th percentile.
    assert meta["sources"]["z_m"] == "minus GLOBAL_POSITION_INT.relative_alt"
    dz = kept[ok, 4] - np.interp(kept[ok, 1], t, df["z_m"].to_numpy())
    assert np.abs(dz - np.median(dz)).max() < 3.5
    for k, col in ((5, "vx_m_s"), (6, "vy_m_s"), (7, "vz_m_s")):
        dv = kept[ok, k] - np.interp(kept[ok, 1], t, df[col].to_numpy())
        assert np.percentile(np.abs(dv), 95) < 0.5 and np.abs(dv).max() < 1.0, col


def test_log171_gps_projected_against_ekf1():
    """ArduCopter 3.3 (GPS in the 3.1 layout, timed by T; EKF1): the raw GPS fix projected about the first fix and
    shifted by the measured offset, against EKF1 where both exist."""
    from logtools.readers.dataflash import DataFlashLog

    with DataFlashLog(str(shared_log("dronekit_log171.bin"))) as log:
        ex = Extraction("dataflash", "ArduPilot", None, None)
        f = ArduPilotFields(log, ex)
        t = f.table("EKF1")
        ekf = (t, None, "EKF1")
        ekf_pos, geo, ekf_vel, (gps_vel,) = position_tracks(f, ekf)
    (gps,) = geo
    assert gps.origin.source == "first valid GPS fix" and gps.labels[0].startswith("GPS.Lat")
    # GPS.T is milliseconds since boot: the fixes fall inside EKF1's time span (TimeMS, the GPS time of week, would
    # put them days away).
    assert ekf_pos.time_s[0] <= gps.time_s[0] and gps.time_s[-1] <= ekf_pos.time_s[-1] + 1.0
    off, p95, n = measure_offset(ekf_pos, gps)
    assert n > 1500
    # Different sensors: GPS noise and its ~0.3 s lag. Measured: offset 0.6 m, 95th percentile 1.44 m, median
    # 0.32 m over a flight 83 m across; 2.5 m / 0.6 m allow for neither more.
    assert np.hypot(off[0], off[1]) < 2.0
    assert p95[0] < 2.5
    sel = (gps.time_s >= ekf_pos.time_s[0]) & (gps.time_s <= ekf_pos.time_s[-1])
    h = np.hypot(*[gps.ned[k][sel] + off[k] - np.interp(gps.time_s[sel], ekf_pos.time_s, ekf_pos.ned[k])
                   for k in range(2)])
    assert np.median(h) < 0.6
    # Velocity from Spd/GCrs/VZ against EKF1's: 95 % within 2.5 m/s (measured 1.95 m/s; the log ends in a fall the
    # EKF sees at 12 m/s down and the GPS does not, so the worst case is no bound).
    sel = (gps_vel.time_s >= ekf_vel.time_s[0]) & (gps_vel.time_s <= ekf_vel.time_s[-1])
    dv = np.hypot(*[gps_vel.ned[k][sel] - np.interp(gps_vel.time_s[sel], ekf_vel.time_s, ekf_vel.ned[k])
                    for k in range(2)])
    assert np.percentile(dv, 95) < 2.5


@pytest.mark.parametrize("name", ["ie24.bin", "loweheiser.bin", "richenpower.bin"])
def test_pos_about_the_logged_ekf_origin_is_xkf1(name):
    """ArduCopter 4.7 SITL flights (tests/data/ardupilot/): POS (the AHRS position, latitude and longitude of the
    EKF's own estimate) projected about ORGN's EKF origin is XKF1's local position, with no offset to apply."""
    from logtools.readers.dataflash import DataFlashLog

    path = REPO / "tests" / "data" / "ardupilot" / name
    if not path.exists():
        pytest.skip(f"{path} not found")
    with DataFlashLog(str(path)) as log:
        f = ArduPilotFields(log, Extraction("dataflash", "ArduPilot", None, None))
        t = f.table("XKF1")
        ekf_pos, geo, _, _ = position_tracks(f, (t, t.columns["C"] == 0, "XKF1[core 0]"))
    pos = next(g for g in geo if g.labels[0].startswith("POS."))
    assert pos.origin.is_ekf_origin and pos.origin.source == "ORGN type 0"
    off, _, n = measure_offset(ekf_pos, pos)
    assert n > 300
    # 1e-7 degree is 1.1 cm north (less east): the median offset is below it, and every sample agrees to 5 cm
    # (both fixes quantised, and XKF1 interpolated at POS's instants; measured 2.4 cm at worst).
    assert np.hypot(off[0], off[1]) < 0.011
    sel = (pos.time_s >= ekf_pos.time_s[0]) & (pos.time_s <= ekf_pos.time_s[-1])
    h = np.hypot(*[pos.ned[k][sel] - np.interp(pos.time_s[sel], ekf_pos.time_s, ekf_pos.ned[k]) for k in range(2)])
    assert h.max() < 0.05
    # Down: POS.Alt against XKF1.PD about ORGN.Alt (centimetres): measured 3.9 cm at worst.
    dz = pos.ned[2][sel] - np.interp(pos.time_s[sel], ekf_pos.time_s, ekf_pos.ned[2])
    assert np.abs(dz).max() < 0.06
    m = logtools.ingest(path).attrs["hybrid_uav"]
    assert m["sources"]["x_m"] == "XKF1[core 0].PN"  # the EKF covers the whole flight: nothing else is used
    assert "POS projected about the EKF origin" in m["notes"]["position_alignment"]
    assert "not applied" in m["notes"]["position_alignment"]


@pytest.mark.parametrize("positive_up", [False, True])
def test_global_position_vz_sign_read_from_the_altitude(tmp_path, positive_up):
    """A tlog written here: climb at 1 m/s, hover, descend. GLOBAL_POSITION_INT.vz as common.xml says (positive
    down), or as ArduPilot 3.x sent it (positive up): the dataset's vz_m_s is down speed either way."""
    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil

    class Out:
        def __init__(self, f):
            self.f, self.t_us = f, 1_700_000_000_000_000

        def write(self, frame):
            self.f.write(struct.pack(">Q", self.t_us) + bytes(frame))

    p = tmp_path / "climb.tlog"
    with open(p, "wb") as f:
        out = Out(f)
        veh = mavutil.mavlink.MAVLink(out, srcSystem=1, srcComponent=1)
        for k in range(900):  # 90 s at 10 Hz
            ts = k / 10
            out.t_us = 1_700_000_000_000_000 + k * 100_000
            climb = 1.0 if ts < 30 else (0.0 if ts < 60 else -1.0)  # m/s up
            up_m = min(ts, 30.0) - max(ts - 60.0, 0.0)
            if k % 10 == 0:
                veh.heartbeat_send(2, 3, 0, 0, 4)
            veh.attitude_send(10_000 + 100 * k, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
            vz_cm = int(round(100 * climb)) if positive_up else int(round(-100 * climb))
            veh.global_position_int_send(10_000 + 100 * k, -353632000, 1491652000, int(round((584.0 + up_m) * 1000)),
                                         int(round(up_m * 1000)), 0, 0, vz_cm, 0)
    df = logtools.ingest(p)
    m = df.attrs["hybrid_uav"]
    t, vz, z = df["time_s"].to_numpy() - 10.0, df["vz_m_s"].to_numpy(), df["z_m"].to_numpy()
    climbing, descending = (t > 1) & (t < 29), (t > 61) & (t < 89)
    np.testing.assert_allclose(vz[climbing], -1.0, atol=1e-9)
    np.testing.assert_allclose(vz[descending], 1.0, atol=1e-9)
    np.testing.assert_allclose(z[climbing], -t[climbing], atol=1e-3)  # mm altitudes
    flagged = any(o.startswith("GLOBAL_POSITION_INT.vz: sent positive up") for o in m["unit_overrides"])
    assert flagged == positive_up


def test_merge_prefers_the_better_source_and_drops_stray_samples():
    t1 = np.arange(0.0, 10.0, 0.1)
    t1 = t1[(t1 < 4.0) | (t1 > 6.0)]  # a 2 s hole
    t2 = np.arange(-0.05, 12.0, 0.2)
    one = Track(t1, (t1 * 0 + 1.0, t1 * 0, t1 * 0), ("A.x", "A.y", "A.z"))
    two = Track(t2, (t2 * 0 + 2.0, t2 * 0, t2 * 0), ("B.x", "B.y", "B.z"))
    t, comps, spans, used = merge([one, two])
    assert used == ["A.x", "B.x"]
    # B fills the hole (4..6 s) and the 2 s after A ends, not the one sample of B before A starts (-0.05 s).
    b = comps[0] == 2.0
    assert np.all((t[b] > 3.9) & (t[b] < 6.1) | (t[b] > 9.9))
    assert [s["source"] for s in spans] == ["A.x", "B.x", "A.x", "B.x"]
    assert np.all(comps[0][(t >= 0) & (t <= 3.9)] == 1.0)


# -- an ArduCopter 3.1 log, byte by byte ------------------------------------------------------------------------------
# Layouts of the 3.1 era, from ArduPilot's libraries/DataFlash/DataFlash.h (LOG_COMMON_STRUCTURES: GPS with TimeMS =
# GPS time of week and T = ms since boot) and ArduCopter/Log.cpp (ATT, CTUN, NTUN) of that release.
_STRUCT = {"B": "B", "b": "b", "H": "H", "h": "h", "I": "I", "i": "i", "f": "f", "c": "h", "C": "H", "e": "i",
           "E": "I", "L": "i", "M": "B", "Z": "64s", "N": "16s", "n": "4s"}
_FORMATS_31 = {
    128: ("FMT", "BBnNZ", "Type,Length,Name,Format,Columns"),
    130: ("GPS", "BIHBcLLeeEefI", "Status,TimeMS,Week,NSats,HDop,Lat,Lng,RelAlt,Alt,Spd,GCrs,VZ,T"),
    132: ("MSG", "Z", "Message"),
    1: ("ATT", "IccccCC", "TimeMS,DesRoll,Roll,DesPitch,Pitch,DesYaw,Yaw"),
    4: ("CTUN", "Ihhhffecchh", "TimeMS,ThrIn,AngBst,ThrOut,DAlt,Alt,BarAlt,DSAlt,SAlt,DCRt,CRt"),
    5: ("NTUN", "Iffffffffff", "TimeMS,DPosX,DPosY,PosX,PosY,DVelX,DVelY,VelX,VelY,DAccX,DAccY"),
}


def _record(msg_id: int, *values) -> bytes:
    fmt = "<" + "".join(_STRUCT[c] for c in _FORMATS_31[msg_id][1])
    return bytes([0xA3, 0x95, msg_id]) + struct.pack(fmt, *values)


def _fmt_record(msg_id: int) -> bytes:
    name, fmt, cols = _FORMATS_31[msg_id]
    length = 3 + struct.calcsize("<" + "".join(_STRUCT[c] for c in fmt))
    return _record(128, msg_id, length, name.encode(), fmt.encode(), cols.encode())


# WGS-84 (NIMA TR8350.2): the truth's latitude and longitude use the ellipsoid's radii of curvature at the start,
# so the comparison also checks the stated error bound of ArduPilot's sphere (0.7 % of the distance at most).
_A, _E2 = 6378137.0, 6.69437999014e-3


def _write_copter31(path, lat0=-35.3632, lon0=149.1652, alt0=584.0):
    phi = math.radians(lat0)
    w = 1.0 - _E2 * math.sin(phi) ** 2
    meridian, normal = _A * (1 - _E2) / w ** 1.5, _A / math.sqrt(w)
    radius, speed = 60.0, 5.0
    om = speed / radius
    parts = [_fmt_record(i) for i in _FORMATS_31]
    parts.append(_record(132, b"ArduCopter V3.1.3 (a5c3fc6d)"))
    parts.append(_record(132, b"Frame: X"))
    truth = {"t": [], "n": [], "e": [], "d": [], "vn": [], "ve": [], "vd": []}
    boot0, fix_at = 10_000, 13_000  # ms since boot: logging starts at 10 s, the first 3D fix at 13 s
    week_ms0 = 345_600_000 + 7_777  # GPS time of week, far from the boot time: a reader that takes it is caught
    for k in range(1200):  # 120 s at 10 Hz
        ms = boot0 + 100 * k
        tt = max(ms - fix_at, 0) * 1e-3
        n, e = radius * math.sin(om * tt), radius * (1 - math.cos(om * tt))
        d = -20.0 - 5.0 * math.sin(0.05 * tt)
        vn, ve, vd = speed * math.cos(om * tt), speed * math.sin(om * tt), -0.25 * math.cos(0.05 * tt)
        roll, pitch, yaw = 8.0 * math.sin(0.2 * k / 10), -4.0, (math.degrees(om * tt) + 0.0) % 360
        parts.append(_record(1, ms, int(roll * 100), int(roll * 100), int(pitch * 100), int(pitch * 100),
                             int(yaw * 100), int(yaw * 100)))
        parts.append(_record(4, ms, 500, 0, 480, -d, -d, int(-d * 100), 0, 0, 0, int(-vd * 100)))
        parts.append(_record(5, ms, *[0.0] * 10))
        if k % 2 == 0:  # GPS at 5 Hz
            if ms < fix_at:
                parts.append(_record(130, 1, week_ms0 + ms, 1780, 4, 250, 0, 0, 0, 0, 0, 0, 0.0, ms))
                continue
            lat = lat0 + math.degrees(n / meridian)
            lon = lon0 + math.degrees(e / (normal * math.cos(phi)))
            course_cd = int(round(math.degrees(math.atan2(ve, vn)) * 100)) % 36000
            parts.append(_record(130, 3, week_ms0 + ms, 1780, 10, 120, int(round(lat * 1e7)), int(round(lon * 1e7)),
                                 int(round(-d * 100)), int(round((alt0 - d) * 100)), int(round(speed * 100)),
                                 course_cd, vd, ms))
            for key, val in (("t", ms * 1e-3), ("n", n), ("e", e), ("d", d), ("vn", vn), ("ve", ve), ("vd", vd)):
                truth[key].append(val)
    path.write_bytes(b"".join(parts))
    return {k: np.array(v) for k, v in truth.items()}


def test_arducopter_31_log_position_from_gps(tmp_path):
    p = tmp_path / "copter31.bin"
    truth = _write_copter31(p)
    df = logtools.ingest(p)
    m = df.attrs["hybrid_uav"]
    assert m["firmware"] == "ArduCopter V3.1.3 (a5c3fc6d)"
    assert m["sources"]["x_m"] == "GPS.Lat projected north of first valid GPS fix"
    assert m["sources"]["vx_m_s"] == "GPS.Spd×cos(GCrs)"
    assert any("no EKF position/velocity" in w for w in m["warnings"])
    t = df["time_s"].to_numpy()
    # The boot clock (GPS.T, ATT.TimeMS), not the GPS time of week.
    assert 9.9 < t[0] < 10.1 and t[-1] < 130.0
    x, y, z = (df[c].to_numpy() for c in ("x_m", "y_m", "z_m"))
    assert np.isfinite(x).mean() >= 0.90  # 3 s without a fix out of 120 s
    ok = np.isfinite(x)
    n, e, d = (np.interp(t[ok], truth["t"], truth[k]) for k in ("n", "e", "d"))
    # ArduPilot's sphere against the ellipsoid: at most 0.7 % of the distance from the first fix, plus 1e-7 degree
    # (1.1 cm) quantisation of each of the two fixes and the interpolation between 5 Hz fixes on a 60 m circle at
    # 5 m/s (chord sagitta (0.2 s x 5 m/s)^2 / (8 x 60 m) = 2 mm).
    dist = np.hypot(n, e)
    assert np.all(np.abs(x[ok] - n) <= 0.007 * dist + 0.03)
    assert np.all(np.abs(y[ok] - e) <= 0.007 * dist + 0.03)
    np.testing.assert_allclose(z[ok], d - d[0], atol=0.02)  # cm altitudes, about the first fix
    vx, vy, vz = (df[c].to_numpy()[ok] for c in ("vx_m_s", "vy_m_s", "vz_m_s"))
    vn, ve, vd = (np.interp(t[ok], truth["t"], truth[k]) for k in ("vn", "ve", "vd"))
    # Spd in cm/s and GCrs in centidegrees: 5 m/s x 0.005 deg is 0.4 mm/s; the 5 Hz interpolation of a vector
    # turning at 0.083 rad/s: 5 m/s x (0.083 x 0.2)^2 / 8 = 0.2 mm/s. 2 mm/s bounds both.
    np.testing.assert_allclose(vx, vn, atol=2e-3)
    np.testing.assert_allclose(vy, ve, atol=2e-3)
    np.testing.assert_allclose(vz, vd, atol=1e-6)
    assert np.isfinite(df["roll_rad"]).mean() > 0.99
