"""Synthetic hybrid-drone DataFlash logs with a known truth (no public log with generator data exists).

Each writer lays down what an ArduCopter 4.6 hybrid would log for one power-unit configuration, in the exact layouts
of ``sitl.logformats``, and returns the truth it was written from, so that ingest can be checked number by number.
"""

from __future__ import annotations

import numpy as np

from sitl.flightlog.writer import DataFlashWriter

TANK_ML = 4000.0


def _time(duration_s, hz, t0_s=30.0):
    return (t0_s + np.arange(int(duration_s * hz)) / hz)


def _nav(w, t_s, rng, primary_core=1):
    """XKF1 for two cores (the primary carries the truth, the other is 5 m off) and ATT at the same rate."""
    n = t_s.size
    us = (t_s * 1e6).astype(np.int64)
    pn = 10.0 * np.sin(0.05 * t_s)
    pe = 0.2 * t_s
    vn = 0.5 * np.cos(0.05 * t_s)
    ve = np.full(n, 0.2)
    roll = 3.0 * np.sin(0.3 * t_s)
    pitch = -2.0 * np.cos(0.2 * t_s)
    yaw = np.mod(40.0 * t_s / 60.0 + 170.0, 360.0)  # crosses 180 deg
    for core in (0, 1):
        off = 0.0 if core == primary_core else 5.0
        w.write_columns("XKF1", {"TimeUS": us + core, "C": core, "Roll": roll, "Pitch": pitch, "Yaw": yaw,
                                 "VN": vn + off, "VE": ve, "VD": 0.0, "dPD": 0.0, "PN": pn + off, "PE": pe,
                                 "PD": -10.0, "GX": 0.0, "GY": 0.0, "GZ": 0.0, "OH": 0.0})
    w.write_columns("ATT", {"TimeUS": us + 5, "DesRoll": roll, "Roll": roll, "DesPitch": pitch, "Pitch": pitch,
                            "DesYaw": yaw, "Yaw": yaw, "AEKF": 3})
    return {"x_m": pn, "y_m": pe, "vx_m_s": vn, "roll_rad": np.deg2rad(roll), "yaw_deg": yaw}


def _bat(inst, us, volt, curr, curr_tot, rem_pct):
    n = us.size
    return {"TimeUS": us, "Inst": inst, "Volt": volt, "VoltR": volt, "Curr": curr, "CurrTot": curr_tot,
            "EnrgTot": np.zeros(n), "Temp": 25.0, "Res": 0.05, "RemPct": rem_pct, "H": 1, "SH": 100}


def _params(w, monitors: dict[int, int], capacities: dict[int, float], extra=None):
    prefix = {0: "BATT_", 1: "BATT2_", 2: "BATT3_"}
    for inst, mt in monitors.items():
        w.param(prefix[inst] + "MONITOR", mt, default=0)
    for inst, cap in capacities.items():
        w.param(prefix[inst] + "CAPACITY", cap, default=3300)
    w.param("AHRS_EKF_TYPE", 3, default=3)
    w.param("EK3_PRIMARY", 1, default=0)
    w.param("FRAME_CLASS", 2, default=1)
    for k, v in (extra or {}).items():
        w.param(k, v)


def write_richenpower(path, seed=0, duration_s=120.0, name="GEN"):
    """RichenPower genset: GEN (or RICH) at 1 Hz, BAT[0] flight pack, BAT[1] Generator-Elec, BAT[2] Generator-Fuel."""
    rng = np.random.default_rng(seed)
    t10 = _time(duration_s, 10)
    t1 = _time(duration_s, 1)
    us10 = (t10 * 1e6).astype(np.int64)
    us1 = (t1 * 1e6).astype(np.int64) + 7
    v_bus = 48.5 + 0.3 * np.sin(0.1 * t10)
    i_batt = 8.0 + rng.normal(0, 0.5, t10.size)
    i_gen = 30.0 + 2.0 * np.sin(0.2 * t10)
    used_mah = np.cumsum(i_batt) / 10 / 3.6
    fuel_used_pct = 0.02 * (t10 - t10[0])  # % of tank
    rpm = 13000 - 300 * np.sin(0.2 * t1)
    with DataFlashWriter(path) as w:
        w.message("ArduCopter V4.6.2 (1ebd4d99)", 1000)
        w.message("Frame: HEXA/X", 1001)
        _params(w, {0: 4, 1: 17, 2: 18}, {0: 16000, 2: 100})
        truth = _nav(w, t10, rng)
        w.write_records_interleaved([
            ("BAT", _bat(0, us10 + 11, v_bus, i_batt, used_mah, 100 - used_mah / 160)),
            ("BAT", _bat(1, us10 + 12, v_bus, i_gen, np.cumsum(i_gen) / 36, 0)),
            ("BAT", _bat(2, us10 + 13, 1.0, 0.0, fuel_used_pct, 100 - fuel_used_pct)),
            (name, {"TimeUS": us1, "runTime": 1000 + t1, "maintTime": 50000, "errors": 0, "rpm": rpm,
                    "ovolt": 48.7, "ocurr": 30.0 + 2.0 * np.sin(0.2 * t1), "mode": 1}),
        ])
    truth.update({"t10": t10, "t1": t1, "batt_voltage_v": v_bus, "batt_current_a": i_batt,
                  "gen_current_a": i_gen, "gen_voltage_v": v_bus, "fuel_frac": 1 - fuel_used_pct / 100,
                  "gen_rpm": np.rint(rpm), "batt_soc": (100 - used_mah / 160) / 100})
    return truth


def write_loweheiser(path, seed=0, duration_s=120.0):
    """Loweheiser generator + EFI: LOEG at 10 Hz (FF logged as l/s but really l/h), BAT[1] FuelLevel_PWM."""
    rng = np.random.default_rng(seed)
    t = _time(duration_s, 10)
    us = (t * 1e6).astype(np.int64)
    flow_l_h = 1.2 + 0.2 * np.sin(0.05 * t) + rng.normal(0, 0.01, t.size)
    consumed_l = 0.05 + np.cumsum(flow_l_h) / 10 / 3600
    level_used_ml = 300.0 + consumed_l * 1000  # tank already partly used
    with DataFlashWriter(path) as w:
        w.message("ArduCopter V4.6.2 (1ebd4d99)", 1000)
        _params(w, {0: 4, 1: 12}, {0: 5000, 1: TANK_ML})
        truth = _nav(w, t, rng)
        w.write_records_interleaved([
            ("BAT", _bat(0, us + 11, 49.0, 5.0, np.cumsum(np.full(t.size, 5.0)) / 36, 80)),
            ("BAT", _bat(1, us + 12, 1.0, 0.0, level_used_ml, 100 - level_used_ml / TANK_ML * 100)),
            ("LOEG", {"TimeUS": us + 13, "I": 0, "VB": 49.0, "CB": 5.0, "CG": 35.0, "Th": 60.0, "EB": 12.0,
                      "RPM": 7000.0, "PW": 2.5, "FF": flow_l_h, "FC": consumed_l, "EP": 101.3, "EMT": 30.0,
                      "CHT": 150.0, "TPS": 60.0}),
        ])
    truth.update({"t": t, "fuel_flow_l_h": flow_l_h, "fuel_consumed_l": consumed_l,
                  "fuel_l": (TANK_ML - level_used_ml) / 1000, "gen_power_w": np.full(t.size, 49.0 * 35.0)})
    return truth


def write_efi(path, seed=0, duration_s=120.0):
    """An EFI engine: EFI at 10 Hz (consumed fuel resets when the engine restarts), BAT[1] FuelFlow."""
    rng = np.random.default_rng(seed)
    t = _time(duration_s, 10)
    us = (t * 1e6).astype(np.int64)
    fcr_cm3_min = 20.0 + rng.normal(0, 0.2, t.size)  # 1.2 l/h
    burnt_cm3 = np.cumsum(fcr_cm3_min) / 10 / 60
    restart = t.size // 2
    cfv = burnt_cm3.copy()
    cfv[restart:] -= burnt_cm3[restart - 1]  # the ECU's counter starts again at the restart
    with DataFlashWriter(path) as w:
        w.message("ArduCopter V4.6.2 (1ebd4d99)", 1000)
        _params(w, {0: 4, 1: 11}, {0: 5000, 1: TANK_ML})
        truth = _nav(w, t, rng)
        w.write_records_interleaved([
            ("BAT", _bat(0, us + 11, 49.0, 5.0, np.zeros(t.size), 80)),
            ("BAT", _bat(1, us + 12, 1.0, fcr_cm3_min * 0.06, burnt_cm3, 100)),
            ("EFI", {"TimeUS": us + 13, "LP": 50, "Rpm": 6500, "SDT": 1.0, "ATM": 101.0, "IMP": 80.0, "IMT": 300.0,
                     "ECT": 360.0, "OilP": 0.0, "OilT": 0.0, "FP": 300.0, "FCR": fcr_cm3_min, "CFV": cfv,
                     "TPS": 40, "IDX": 0}),
        ])
    truth.update({"t": t, "fuel_flow_l_h": fcr_cm3_min * 0.06, "burnt_l": burnt_cm3 / 1000})
    return truth


def write_fuel_cell(path, seed=0, duration_s=60.0):
    """An Intelligent Energy fuel cell (IEFC): tank as a fraction despite its % label."""
    t = _time(duration_s, 2)
    us = (t * 1e6).astype(np.int64)
    tank = 0.9 - 0.001 * (t - t[0])
    with DataFlashWriter(path) as w:
        w.message("ArduCopter V4.6.2 (1ebd4d99)", 1000)
        _params(w, {0: 4}, {0: 5000})
        _nav(w, t, np.random.default_rng(seed))
        w.write_columns("IEFC", {"TimeUS": us + 3, "Tank": tank, "Inlet": 0.5, "BattV": 48.0, "OutPwr": 650,
                                 "SPMPwr": 30, "FNo": 0, "BPwr": 10, "State": 2, "F1": 0, "F2": 0})
    return {"t": t, "fuel_frac": tank}
