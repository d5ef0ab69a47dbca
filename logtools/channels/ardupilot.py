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


def extract_dataflash(log) -> Extraction:
    """Canonical channels of an ArduPilot DataFlash log (an opened :class:`~logtools.readers.dataflash.DataFlashLog`)."""
    params = _params(log)
    fw, vehicle = _firmware(log)
    ex = Extraction("dataflash", "ArduPilot", fw, vehicle, params=params, message_counts=log.counts())
    frame = _frame(log, params, vehicle)
    if frame:
        ex.notes["frame"] = frame
    f = ArduPilotFields(log, ex)

    # Position and velocity: the primary EKF core.
    ekf = _primary_ekf(f, params)
    if ekf is not None:
        t, mask, src = ekf
        sel = (lambda a: a[mask]) if mask is not None else (lambda a: a)
        ts = sel(f.time_s(t))
        for col, fld, unit in (("x_m", "PN", "m"), ("y_m", "PE", "m"), ("z_m", "PD", "m"),
                               ("vx_m_s", "VN", "m/s"), ("vy_m_s", "VE", "m/s"), ("vz_m_s", "VD", "m/s")):
            if fld in t.columns:
                ex.put(col, ts, sel(f.value(t, fld, unit)), f"{src}.{fld}")
    else:
        ex.warnings.append("no EKF position/velocity (XKF1/NKF1/EKF1) in the log")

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
