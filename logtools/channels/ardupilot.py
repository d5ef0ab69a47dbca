"""ArduPilot DataFlash (``.bin``): what its messages mean. Firmware, vehicle and frame, parameters, position and
velocity of the primary EKF core, attitude; the field access with the log's unit metadata is
:mod:`~logtools.channels.ardupilot_fields`, the batteries, generators and EFIs :mod:`~logtools.channels.ardupilot_power`.
"""

from __future__ import annotations

import re

import numpy as np

from logtools.channels.ardupilot_fields import DEG, ArduPilotFields
from logtools.channels.ardupilot_power import extract_batteries, extract_generators
from logtools.channels.extraction import Extraction, wrap_pi
from logtools.channels.position import (Origin, Track, first_fix, project_ned, put_position_and_velocity,
                                        valid_latlon, velocity_from_course)


def _params(log) -> dict[str, float]:
    t = log.read("PARM")
    if t is None or "Name" not in t.columns:
        return {}
    out = {}
    for n, v in zip(t.columns["Name"], t.columns["Value"]):
        out[str(n)] = float(v)  # the last value logged wins (parameters changed in flight)
    return out


def _firmware(log) -> tuple[str | None, str | None]:
    """(firmware string, vehicle) from VER/MSG, e.g. ('ArduCopter V4.6.2 (1ebd4d99)', 'ArduCopter')."""
    fw = None
    t = log.read("MSG")
    if t is not None and "Message" in t.columns:
        for m in t.columns["Message"][:50]:
            if re.match(r"^(Ardu\w+|APM:\w+|ArduPilot)\s+V\d", str(m)):
                fw = str(m)
                break
    vehicle = None
    if fw:
        head = fw.split()[0]
        vehicle = {"APM:Copter": "ArduCopter", "APM:Plane": "ArduPlane", "APM:Rover": "ArduRover"}.get(head, head)
    return fw, vehicle


def _frame(log, params, vehicle) -> str | None:
    t = log.read("MSG")
    if t is not None and "Message" in t.columns:
        for m in t.columns["Message"][:50]:
            if str(m).startswith("Frame:"):
                return str(m).split(":", 1)[1].strip()
    fc = params.get("FRAME_CLASS")
    names = {1: "QUAD", 2: "HEXA", 3: "OCTA", 4: "OCTAQUAD", 5: "Y6", 7: "TRI", 10: "DODECAHEXA", 12: "DECA"}
    if fc is not None and vehicle == "ArduCopter":
        return names.get(int(fc))
    return None


def _primary_ekf(f: ArduPilotFields, params) -> tuple[object, np.ndarray | None, str] | None:
    """The table of the EKF used for navigation, a row mask for its primary core, and a source label."""
    ekf_type = int(params.get("AHRS_EKF_TYPE", 0) or 0)
    order = ["XKF1", "NKF1", "EKF1"] if ekf_type != 2 else ["NKF1", "XKF1", "EKF1"]
    for name in order:
        t = f.table(name)
        if t is None or len(t) == 0 or "PN" not in t.columns:
            continue
        if "C" in t.columns:
            prim_param = {"XKF1": "EK3_PRIMARY", "NKF1": "EK2_PRIMARY"}.get(name, "")
            cores = np.unique(t.columns["C"])
            core = int(params.get(prim_param, cores.min()))
            if core not in cores:
                core = int(cores.min())
            return t, t.columns["C"] == core, f"{name}[core {core}]"
        return t, None, name
    return None


def gps_time_s(f: ArduPilotFields, t) -> np.ndarray:
    """Seconds since boot of GPS records. Logs up to ArduCopter 3.3 have no TimeUS in GPS: their ``TimeMS`` is the
    GPS time of week and ``T`` the autopilot's milliseconds since boot (``log_GPS.gps_week_ms`` and ``apm_time`` in
    that era's libraries/DataFlash/DataFlash.h)."""
    if "TimeUS" not in t.columns and "T" in t.columns:
        return t.columns["T"].astype(np.float64) * 1e-3
    return f.time_s(t)


def _dataflash_origin(f: ArduPilotFields) -> Origin | None:
    """The EKF origin (ORGN type 0), else home (ORGN type 1; AP_AHRS LogOriginType), in degrees and metres AMSL."""
    t = f.table("ORGN")
    if t is None or len(t) == 0 or not {"Type", "Lat", "Lng", "Alt"} <= set(t.columns):
        return None
    lat, lon = f.value(t, "Lat", "deglatitude"), f.value(t, "Lng", "deglongitude")
    alt = f.value(t, "Alt", "m")
    ok = valid_latlon(lat, lon)
    for kind, is_origin in ((0, True), (1, False)):
        rows = np.flatnonzero(ok & (t.columns["Type"] == kind))
        if rows.size:
            i = int(rows[0] if is_origin else rows[-1])  # the origin is set once; home may be moved
            return Origin(float(lat[i]), float(lon[i]), float(alt[i]), f"ORGN type {kind}", is_origin)
    return None


def position_tracks(f: ArduPilotFields, ekf) -> tuple:
    """The position and velocity sources of a DataFlash log, best first, for
    :func:`~logtools.channels.position.put_position_and_velocity`: the EKF core's local position, the AHRS position
    (POS) and the GPS fix (instance 0) projected about the EKF origin / home / first fix, the GPS velocity."""
    ekf_pos = ekf_vel = None
    if ekf is not None:
        t, mask, src = ekf
        sel = (lambda a: a[mask]) if mask is not None else (lambda a: a)
        ts = sel(f.time_s(t))
        if {"PN", "PE", "PD"} <= set(t.columns):
            ekf_pos = Track.of(ts, [sel(f.value(t, k, "m")) for k in ("PN", "PE", "PD")],
                               [f"{src}.{k}" for k in ("PN", "PE", "PD")])
        if {"VN", "VE", "VD"} <= set(t.columns):
            ekf_vel = Track.of(ts, [sel(f.value(t, k, "m/s")) for k in ("VN", "VE", "VD")],
                               [f"{src}.{k}" for k in ("VN", "VE", "VD")])
    origin = _dataflash_origin(f)
    geo = []
    gps_vel = None
    gps = f.table("GPS")
    gps_fix = None
    if gps is not None and len(gps) and {"Lat", "Lng", "Alt"} <= set(gps.columns):
        rows = np.ones(len(gps), bool)
        for inst in ("I", "Instance"):
            if inst in gps.columns:
                rows &= gps.columns[inst] == 0
        if "Status" in gps.columns:
            rows &= gps.columns["Status"] >= 3  # AP_GPS::GPS_Status: 3 = 3D fix and better
        lat, lon = f.value(gps, "Lat", "deglatitude"), f.value(gps, "Lng", "deglongitude")
        alt = f.value(gps, "Alt", "m")
        rows &= valid_latlon(lat, lon)
        ts = gps_time_s(f, gps)
        gps_fix = (ts[rows], lat[rows], lon[rows], alt[rows])
        if rows.any() and {"Spd", "GCrs", "VZ"} <= set(gps.columns):
            vel = velocity_from_course(f.value(gps, "Spd", "m/s")[rows], f.value(gps, "GCrs", "degheading")[rows],
                                       f.value(gps, "VZ", "m/s")[rows])
            gps_vel = Track.of(ts[rows], vel, ("GPS.Spd×cos(GCrs)", "GPS.Spd×sin(GCrs)", "GPS.VZ"))
    pos = f.table("POS")
    pos_fix = None
    if pos is not None and len(pos) and {"Lat", "Lng", "Alt"} <= set(pos.columns):
        lat, lon = f.value(pos, "Lat", "deglatitude"), f.value(pos, "Lng", "deglongitude")
        alt = f.value(pos, "Alt", "m")
        ok = valid_latlon(lat, lon)
        pos_fix = (f.time_s(pos)[ok], lat[ok], lon[ok], alt[ok])
    if origin is None:
        for name, fix in (("GPS", gps_fix), ("POS", pos_fix)):
            if fix is not None and fix[0].size:
                origin = first_fix(fix[1], fix[2], fix[3], np.ones(fix[0].size, bool), name)
                break
    if origin is not None:
        about = "the EKF origin" if origin.is_ekf_origin else origin.source
        for name, fix in (("POS", pos_fix), ("GPS", gps_fix)):
            if fix is not None and fix[0].size:
                n, e, d = project_ned(fix[1], fix[2], fix[3], origin)
                geo.append(Track.of(fix[0], (n, e, d), (f"{name}.Lat projected north of {about}",
                                                        f"{name}.Lng projected east of {about}",
                                                        f"{name}.Alt below {about}"), origin))
    return ekf_pos, geo, ekf_vel, [gps_vel]


def extract_dataflash(log) -> Extraction:
    """Canonical channels of an ArduPilot DataFlash log (an opened :class:`~logtools.readers.dataflash.DataFlashLog`)."""
    params = _params(log)
    fw, vehicle = _firmware(log)
    ex = Extraction("dataflash", "ArduPilot", fw, vehicle, params=params, message_counts=log.counts())
    frame = _frame(log, params, vehicle)
    if frame:
        ex.notes["frame"] = frame
    f = ArduPilotFields(log, ex)

    # Position and velocity: the primary EKF core, else POS or GPS projected into its frame.
    ekf = _primary_ekf(f, params)
    put_position_and_velocity(ex, *position_tracks(f, ekf))
    if ekf is None:
        ex.warnings.append("no EKF position/velocity (XKF1/NKF1/EKF1) in the log"
                           + ("; position from the GPS/POS fixes instead" if "x_m" in ex.series else ""))

    # Attitude: ATT is what the attitude controller used (primary AHRS); degrees in every era once scaled.
    att = f.table("ATT")
    if att is not None and len(att) and "Roll" in att.columns:
        ts = f.time_s(att)
        ex.put("roll_rad", ts, f.value(att, "Roll", "deg") * DEG, "ATT.Roll", "angle")
        ex.put("pitch_rad", ts, f.value(att, "Pitch", "deg") * DEG, "ATT.Pitch", "angle")
        ex.put("yaw_rad", ts, wrap_pi(f.value(att, "Yaw", "degheading") * DEG), "ATT.Yaw", "angle")
    elif ekf is not None:
        t, mask, src = ekf
        sel = (lambda a: a[mask]) if mask is not None else (lambda a: a)
        ts = sel(f.time_s(t))
        for col, fld, unit in (("roll_rad", "Roll", "deg"), ("pitch_rad", "Pitch", "deg"),
                               ("yaw_rad", "Yaw", "degheading")):
            ex.put(col, ts, wrap_pi(sel(f.value(t, fld, unit)) * DEG), f"{src}.{fld}", "angle")

    extract_batteries(f, ex, params)
    extract_generators(f, ex)
    return ex
