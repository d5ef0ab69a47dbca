"""PX4 ULog: what its topics mean (``vehicle_local_position``, ``vehicle_attitude``, ``battery_status``)."""

from __future__ import annotations

import numpy as np

from logtools.channels.extraction import MAV_TYPE_NAMES, Extraction


def quaternion_to_euler(w, x, y, z):
    """ZYX Euler angles (roll, pitch, yaw; rad) of unit quaternions (Hamilton, body FRD to NED, as PX4 logs them)."""
    w, x, y, z = (np.asarray(a, float) for a in (w, x, y, z))
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def extract_ulog(ulog) -> Extraction:
    """Canonical channels of a parsed pyulog ``ULog``."""
    info = ulog.msg_info_dict
    fw = info.get("ver_sw_release") or info.get("ver_sw")
    fw = f"PX4 {info.get('ver_sw', '')}".strip() if fw is not None else None
    params = {}
    for k, v in ulog.initial_parameters.items():
        try:
            params[k] = float(v)
        except (TypeError, ValueError):  # a corrupt parameter record decodes as bytes
            continue
    mav_type = params.get("MAV_TYPE")
    vehicle = MAV_TYPE_NAMES.get(int(mav_type), f"MAV_TYPE {int(mav_type)}") if mav_type is not None else None
    counts = {}
    for d in ulog.data_list:
        key = d.name if d.multi_id == 0 else f"{d.name}[{d.multi_id}]"
        counts[key] = int(len(d.data["timestamp"]))
    ex = Extraction("ulog", "PX4", fw, vehicle, params=params, message_counts=dict(sorted(counts.items())))
    if info.get("ver_hw"):
        ex.notes["hardware"] = str(info["ver_hw"])

    def topic(name, multi=0):
        for d in ulog.data_list:
            if d.name == name and d.multi_id == multi:
                return d.data
        return None

    lp = topic("vehicle_local_position")
    if lp is not None:
        ts = lp["timestamp"] * 1e-6
        for col, fld in (("x_m", "x"), ("y_m", "y"), ("z_m", "z"), ("vx_m_s", "vx"), ("vy_m_s", "vy"),
                         ("vz_m_s", "vz")):
            ex.put(col, ts, lp[fld], f"vehicle_local_position.{fld}")
    else:
        ex.warnings.append("no vehicle_local_position topic")
    att = topic("vehicle_attitude")
    if att is not None:
        r, p, y = quaternion_to_euler(att["q[0]"], att["q[1]"], att["q[2]"], att["q[3]"])
        ts = att["timestamp"] * 1e-6
        ex.put("roll_rad", ts, r, "vehicle_attitude.q", "angle")
        ex.put("pitch_rad", ts, p, "vehicle_attitude.q", "angle")
        ex.put("yaw_rad", ts, y, "vehicle_attitude.q", "angle")
    bats = sorted(d.multi_id for d in ulog.data_list if d.name == "battery_status")
    if bats:
        b = topic("battery_status", bats[0])
        label = f"battery_status[{bats[0]}]"
        ts = b["timestamp"] * 1e-6
        v = np.where(b["voltage_v"] > 0, b["voltage_v"], np.nan)
        i = np.where(b["current_a"] >= 0, b["current_a"], np.nan)  # -1 = not measured
        ex.put("batt_voltage_v", ts, v, f"{label}.voltage_v")
        ex.put("batt_current_a", ts, i, f"{label}.current_a")
        ex.put("batt_power_w", ts, v * i, f"{label}.voltage_v*current_a")
        soc = np.where(b["remaining"] >= 0, b["remaining"], np.nan)
        ex.put("batt_soc", ts, soc, f"{label}.remaining")
        if len(bats) > 1:
            ex.notes["other_batteries"] = ", ".join(f"battery_status[{k}]" for k in bats[1:])
    return ex
