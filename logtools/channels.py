"""What vendor messages mean: from a decoded log to time series of canonical channels, in SI units.

The readers (``logtools.readers``) know bytes; this module knows that ArduPilot's ``XKF1.PN`` is north position of an
EKF3 core in metres, that a ``BAT`` instance whose ``BATTn_MONITOR`` is 11 logs litres per hour in its ``Curr`` field,
and which unit labels in the logs are wrong (LOGS.md §B.1). Every conversion from a logged unit to the canonical one
is here, once. The result is an :class:`Extraction`: one :class:`Series` per canonical column that the log can fill,
plus what a user needs to trust it (the message that fed each column, overrides applied, warnings).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field

import numpy as np

# --- units -----------------------------------------------------------------------------------------------------------
DEG = math.pi / 180.0

# Unit corrections for ArduPilot logs (LOGS.md §B.1, §B.5): (message, field) -> (true unit, true multiplier).
# The FMTU label (and sometimes the multiplier) of these fields disagrees with what the firmware actually stores;
# the true ones apply whatever the log says, and a log that says otherwise gets the override recorded.
UNIT_OVERRIDES: dict[tuple[str, str], tuple[str, float]] = {
    ("LOEG", "FF"): ("l/h", 1.0),  # labelled l/s; forwarded from LOWEHEISER_GOV_EFI in l/h
    ("LOEG", "PW"): ("ms", 1.0),  # labelled s x 1e-6 (µs); injector pulse width in ms
    ("LOEG", "EP"): ("kPa", 1.0),  # labelled Pa
    ("EFI", "ATM"): ("kPa", 1.0),  # pressures labelled Pa
    ("EFI", "IMP"): ("kPa", 1.0),
    ("EFI", "OilP"): ("kPa", 1.0),
    ("EFI", "FP"): ("kPa", 1.0),
    ("EFI", "IMT"): ("K", 1.0),  # EFI_State stores kelvin; labelled degC
    ("EFI", "ECT"): ("K", 1.0),
    ("EFI", "OilT"): ("K", 1.0),
    ("ECYL", "CHT"): ("K", 1.0),
    ("ECYL", "EGT"): ("K", 1.0),
    ("IEFC", "Tank"): ("fraction", 1.0),  # 0..1 despite the % label
    ("IE24", "FUEL"): ("fraction", 1.0),  # 0..1; the logged multiplier 1e2 would make it percent
    ("POS", "Lng"): ("deglongitude", 1.0),  # 3.6-era logs reuse 'U' (us) for longitude; 'L' carries its own scale
}

# BATTn_MONITOR types whose BAT instance is not an electrical battery (LOGS.md §B.2).
MONITOR_FUEL_FLOW = 11
MONITOR_FUEL_LEVEL_PWM = 12
MONITOR_GENERATOR_ELEC = 17
MONITOR_GENERATOR_FUEL = 18
MONITOR_FUEL_LEVEL_ANALOG = 24
MONITOR_NAMES = {0: "Off", 3: "Analog voltage", 4: "Analog voltage and current", 5: "Solo", 6: "Bebop",
                 7: "SMBus-Generic", 8: "DroneCAN", 9: "BLHeli ESC", 10: "Sum", 11: "FuelFlow", 12: "FuelLevel_PWM",
                 13: "SMBUS-SUI3", 14: "SMBUS-SUI6", 15: "NeoDesign", 16: "SMBus-Maxell", 17: "Generator_Elec",
                 18: "Generator_Fuel", 19: "Rotoye", 20: "MPPT", 21: "INA2XX", 22: "LTC2946", 23: "Torqeedo",
                 24: "FuelLevel_Analog", 25: "Synthetic current", 26: "INA239_SPI", 27: "EFI", 28: "AD7091R5",
                 29: "Scripting"}
_NOT_ELECTRICAL = {MONITOR_FUEL_FLOW, MONITOR_FUEL_LEVEL_PWM, MONITOR_GENERATOR_ELEC, MONITOR_GENERATOR_FUEL,
                   MONITOR_FUEL_LEVEL_ANALOG, 27}


@dataclass
class Series:
    """One channel as logged: sample times (s since boot) and values (canonical SI unit).

    ``rule`` tells the resampler how to fill the grid: ``linear`` interpolation, ``hold`` (last value, for counters
    and states) or ``angle`` (linear on the unwrapped angle, wrapped back to (-pi, pi]).
    """

    time_s: np.ndarray
    values: np.ndarray
    source: str
    rule: str = "linear"


@dataclass
class Extraction:
    """Everything a log says about the canonical channels, before resampling."""

    format: str  # "dataflash" | "tlog" | "ulog"
    vendor: str
    firmware: str | None
    vehicle: str | None
    series: dict[str, Series] = field(default_factory=dict)
    unit_overrides: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    message_counts: dict[str, int] = field(default_factory=dict)
    params: dict[str, float] = field(default_factory=dict)
    notes: dict[str, str] = field(default_factory=dict)

    def put(self, column: str, time_s, values, source: str, rule: str = "linear") -> None:
        t = np.asarray(time_s, np.float64)
        v = np.asarray(values, np.float64)
        ok = np.isfinite(t)
        if not ok.all():  # keep the time array shared between channels of one message where possible
            t, v = t[ok], v[ok]
        if t.size == 0:
            return
        if np.any(np.diff(t) < 0):
            order = np.argsort(t, kind="stable")
            t, v = t[order], v[order]
        self.series[column] = Series(t, v, source, rule)


def wrap_pi(angle_rad):
    """Wrap angles to (-pi, pi]."""
    a = np.asarray(angle_rad, float)
    return np.pi - np.mod(np.pi - a, 2 * np.pi)


# --- ArduPilot DataFlash ---------------------------------------------------------------------------------------------
_SCALED_FORMATS = set("cCeEL")


# The fields this module reads of each message (the reader then decodes just these, in one pass).
_TIME = ("TimeUS", "TimeMS")
_FIELDS_USED = {
    "XKF1": _TIME + ("C", "PN", "PE", "PD", "VN", "VE", "VD", "Roll", "Pitch", "Yaw"),
    "NKF1": _TIME + ("PN", "PE", "PD", "VN", "VE", "VD", "Roll", "Pitch", "Yaw"),
    "EKF1": _TIME + ("PN", "PE", "PD", "VN", "VE", "VD", "Roll", "Pitch", "Yaw"),
    "ATT": _TIME + ("Roll", "Pitch", "Yaw"),
    "BAT": _TIME + ("Inst", "Instance", "Volt", "Curr", "CurrTot", "RemPct"),
    "CURR": _TIME + ("Volt", "Curr", "CurrTot"),
}


def battery_param_prefix(instance: int) -> str:
    """ArduPilot's parameter prefix of battery monitor ``instance`` (0-based): BATT_, BATT2_ .. BATT9_, BATTA_ .."""
    if instance == 0:
        return "BATT_"
    if instance < 9:
        return f"BATT{instance + 1}_"
    return f"BATT{chr(ord('A') + instance - 9)}_"


class _ArduPilotFields:
    """Field access with the log's own unit metadata, the override table and legacy scalings applied."""

    def __init__(self, log, ex: Extraction):
        self.log = log
        self.ex = ex
        self.units = log.units()
        self._tables: dict = {}
        self._overrides_seen: set = set()

    def table(self, name):
        if name not in self._tables:
            self._tables[name] = self.log.read(name, fields=_FIELDS_USED.get(name))
        return self._tables[name]

    def time_s(self, t) -> np.ndarray:
        if "TimeUS" in t.columns:
            return t.columns["TimeUS"].astype(np.float64) * 1e-6
        if "TimeMS" in t.columns:
            return t.columns["TimeMS"].astype(np.float64) * 1e-3
        raise KeyError("no time field")

    def value(self, t, fld: str, expect: str, legacy_scale: dict | None = None) -> np.ndarray:
        """Field ``fld`` of table ``t`` in the unit ``expect`` names (the unit we know the firmware stores).

        The multiplier comes from the log's FMTU where there is one and the format character carries no scaling of
        its own (LOGS.md §B.5: never both); logs older than FMTU use ``legacy_scale`` keyed by format character.
        Fields in :data:`UNIT_OVERRIDES` take the true unit and multiplier instead.
        """
        v = t.columns[fld].astype(np.float64)
        fch = t.format.format[t.format.columns.index(fld)]
        label, mult = self.units.get(t.name, {}).get(fld, (None, None))
        key = (t.name, fld)
        if key in UNIT_OVERRIDES:
            true_unit, true_mult = UNIT_OVERRIDES[key]
            if fch not in _SCALED_FORMATS:
                v = v * true_mult
            logged_mult = 1.0 if mult is None else mult
            if label is not None and (label != true_unit or (fch not in _SCALED_FORMATS and logged_mult != true_mult)) \
                    and key not in self._overrides_seen:
                self._overrides_seen.add(key)
                shown = label if logged_mult == 1.0 or fch in _SCALED_FORMATS else f"{label} x {logged_mult:g}"
                self.ex.unit_overrides.append(f"{t.name}.{fld}: logged as '{shown}', read as '{true_unit}'")
            return v
        if fch not in _SCALED_FORMATS:
            if mult is not None:
                v = v * mult
            elif not self.units.get(t.name) and legacy_scale and fch in legacy_scale:
                v = v * legacy_scale[fch]
        if label is not None and expect and label != expect and key not in self._overrides_seen:
            self._overrides_seen.add(key)
            self.ex.warnings.append(f"{t.name}.{fld}: the log labels it '{label}', read as '{expect}'")
        return v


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


def _primary_ekf(f: _ArduPilotFields, params) -> tuple[object, np.ndarray | None, str] | None:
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


def _bat_instances(f: _ArduPilotFields):
    """Battery monitor records per instance: {instance: table-like dict of arrays} across BAT/CURR naming eras."""
    out = {}
    for name in ("BAT", "CURR"):
        t = f.table(name)
        if t is None or len(t) == 0:
            continue
        if "Inst" in t.columns or "Instance" in t.columns:
            key = "Inst" if "Inst" in t.columns else "Instance"
            for inst in np.unique(t.columns[key]):
                out.setdefault(int(inst), (t, t.columns[key] == inst))
        else:
            out.setdefault(0, (t, None))
        t2 = f.table(name + "2")
        if t2 is not None and len(t2):
            out.setdefault(1, (t2, None))
        if out:
            break
    return out


def extract_dataflash(log) -> Extraction:
    """Canonical channels of an ArduPilot DataFlash log (an opened :class:`~logtools.readers.dataflash.DataFlashLog`)."""
    params = _params(log)
    fw, vehicle = _firmware(log)
    ex = Extraction("dataflash", "ArduPilot", fw, vehicle, params=params, message_counts=log.counts())
    frame = _frame(log, params, vehicle)
    if frame:
        ex.notes["frame"] = frame
    f = _ArduPilotFields(log, ex)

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

    _extract_batteries(f, ex, params)
    _extract_generators(f, ex)
    return ex


def _monitor_type(params, inst) -> int | None:
    v = params.get(battery_param_prefix(inst) + "MONITOR")
    return None if v is None else int(v)


def _extract_batteries(f: _ArduPilotFields, ex: Extraction, params) -> None:
    insts = _bat_instances(f)
    roles = {}
    for inst in sorted(insts):
        mt = _monitor_type(params, inst)
        roles[inst] = mt
        ex.notes[f"battery_instance_{inst}"] = (f"{battery_param_prefix(inst)}MONITOR={mt} "
                                                f"({MONITOR_NAMES.get(mt, 'unknown') if mt is not None else 'not logged'})")
    flight = [i for i in sorted(insts) if roles[i] is None or roles[i] not in _NOT_ELECTRICAL]
    if flight:
        inst = flight[0]
        t, mask = insts[inst]
        sel = (lambda a: a[mask]) if mask is not None else (lambda a: a)
        label = f"{t.name}[{inst}]" if mask is not None else t.name
        ts = sel(f.time_s(t))
        legacy = {"h": 0.01, "H": 0.01}  # ≤3.3 CURR stores centivolts / centiamps as int16
        v = sel(f.value(t, "Volt", "V", legacy)) if "Volt" in t.columns else None
        i = sel(f.value(t, "Curr", "A", legacy)) if "Curr" in t.columns else None
        if v is not None:
            ex.put("batt_voltage_v", ts, v, f"{label}.Volt")
        if i is not None:
            ex.put("batt_current_a", ts, i, f"{label}.Curr")
        if v is not None and i is not None:
            ex.put("batt_power_w", ts, v * i, f"{label}.Volt*Curr")
        cap_mah = params.get(battery_param_prefix(inst) + "CAPACITY")
        if "RemPct" in t.columns:
            ex.put("batt_soc", ts, sel(t.columns["RemPct"].astype(float)) / 100.0, f"{label}.RemPct")
        elif "CurrTot" in t.columns and cap_mah:
            used_mah = sel(t.columns["CurrTot"].astype(float))  # mAh in every era (FMTU: Ah with mult 1e-3)
            ex.put("batt_soc", ts, 1.0 - used_mah / cap_mah,
                   f"{label}.CurrTot / {battery_param_prefix(inst)}CAPACITY")
    for inst in sorted(insts):
        mt = roles[inst]
        if mt not in _NOT_ELECTRICAL:
            continue
        t, mask = insts[inst]
        sel = (lambda a: a[mask]) if mask is not None else (lambda a: a)
        label = f"{t.name}[{inst}]"
        ts = sel(f.time_s(t))
        prefix = battery_param_prefix(inst)
        cap_ml = params.get(prefix + "CAPACITY")
        raw_curr = sel(t.columns["Curr"].astype(float)) if "Curr" in t.columns else None
        raw_tot = sel(t.columns["CurrTot"].astype(float)) if "CurrTot" in t.columns else None  # "mAh" as logged
        if mt == MONITOR_GENERATOR_ELEC:
            if "Volt" in t.columns:
                ex.put("gen_voltage_v", ts, sel(f.value(t, "Volt", "V")), f"{label}.Volt")
            if raw_curr is not None:
                ex.put("gen_current_a", ts, raw_curr, f"{label}.Curr")
                if "Volt" in t.columns:
                    ex.put("gen_power_w", ts, sel(f.value(t, "Volt", "V")) * raw_curr, f"{label}.Volt*Curr")
        elif mt == MONITOR_FUEL_FLOW:
            ex.unit_overrides.append(f"{label}.Curr: logged as 'A', read as 'l/h' ({prefix}MONITOR=11 FuelFlow)")
            ex.unit_overrides.append(f"{label}.CurrTot: logged as 'mAh', read as 'ml' ({prefix}MONITOR=11)")
            if raw_curr is not None:
                ex.put("fuel_flow_l_h", ts, raw_curr, f"{label}.Curr")
            if raw_tot is not None:
                ex.put("fuel_consumed_l_total", ts, raw_tot / 1000.0, f"{label}.CurrTot")
            if cap_ml:
                ex.notes["tank_l"] = repr(cap_ml / 1000.0)
                ex.notes["tank_l_source"] = f"{prefix}CAPACITY"
        elif mt in (MONITOR_FUEL_LEVEL_PWM, MONITOR_FUEL_LEVEL_ANALOG):
            ex.unit_overrides.append(f"{label}.CurrTot: logged as 'mAh', read as 'ml used' ({prefix}MONITOR={mt})")
            if raw_tot is not None and cap_ml:
                ex.put("fuel_l", ts, (cap_ml - raw_tot) / 1000.0, f"{label}.CurrTot, {prefix}CAPACITY")
                ex.notes["tank_l"] = repr(cap_ml / 1000.0)
                ex.notes["tank_l_source"] = f"{prefix}CAPACITY"
            elif "RemPct" in t.columns:
                ex.put("fuel_frac", ts, sel(t.columns["RemPct"].astype(float)) / 100.0, f"{label}.RemPct")
        elif mt == MONITOR_GENERATOR_FUEL:
            # Capacity is forced to 100 and CurrTot is "% of tank used" (LOGS.md §B.2).
            ex.unit_overrides.append(f"{label}.CurrTot: logged as 'mAh', read as '% of tank used' ({prefix}MONITOR=18)")
            if raw_tot is not None:
                ex.put("fuel_frac", ts, 1.0 - raw_tot / 100.0, f"{label}.CurrTot")


def _extract_generators(f: _ArduPilotFields, ex: Extraction) -> None:
    # RichenPower: GEN (≤4.6) or RICH (renamed May 2025).
    for name in ("RICH", "GEN"):
        t = f.table(name)
        if t is None or len(t) == 0 or "rpm" not in t.columns:
            continue
        ts = f.time_s(t)
        ex.put("gen_rpm", ts, t.columns["rpm"].astype(float), f"{name}.rpm")
        if "gen_voltage_v" not in ex.series and "ovolt" in t.columns:
            ex.put("gen_voltage_v", ts, f.value(t, "ovolt", ""), f"{name}.ovolt")
        if "gen_current_a" not in ex.series and "ocurr" in t.columns:
            ex.put("gen_current_a", ts, f.value(t, "ocurr", ""), f"{name}.ocurr")
        if "gen_power_w" not in ex.series and "ovolt" in t.columns and "ocurr" in t.columns:
            ex.put("gen_power_w", ts, f.value(t, "ovolt", "") * f.value(t, "ocurr", ""), f"{name}.ovolt*ocurr")
        ex.notes["generator"] = "RichenPower"
        break
    # Loweheiser generator + EFI.
    t = f.table("LOEG")
    if t is not None and len(t):
        ts = f.time_s(t)
        ex.notes["generator"] = "Loweheiser"
        if "RPM" in t.columns and "gen_rpm" not in ex.series:
            ex.put("gen_rpm", ts, f.value(t, "RPM", "rpm"), "LOEG.RPM")
        if "CG" in t.columns and "gen_current_a" not in ex.series:
            ex.put("gen_current_a", ts, f.value(t, "CG", "A"), "LOEG.CG")
        if "VB" in t.columns and "gen_voltage_v" not in ex.series:
            # The unit's battery and generator share the bus it measures.
            ex.put("gen_voltage_v", ts, f.value(t, "VB", "V"), "LOEG.VB")
        if "VB" in t.columns and "CG" in t.columns and "gen_power_w" not in ex.series:
            ex.put("gen_power_w", ts, f.value(t, "VB", "V") * f.value(t, "CG", "A"), "LOEG.VB*CG")
        if "FF" in t.columns and "fuel_flow_l_h" not in ex.series:
            ex.put("fuel_flow_l_h", ts, f.value(t, "FF", "l/h"), "LOEG.FF")
        if "FC" in t.columns and "fuel_consumed_l_total" not in ex.series:
            ex.put("fuel_consumed_l_total", ts, f.value(t, "FC", "l"), "LOEG.FC", "hold")
    # EFI (any ECU): engine speed, fuel rate, consumed fuel (resets when the engine stops).
    t = f.table("EFI")
    if t is not None and len(t):
        ts = f.time_s(t)
        if "Rpm" in t.columns and "gen_rpm" not in ex.series:
            ex.put("gen_rpm", ts, f.value(t, "Rpm", "rpm"), "EFI.Rpm")
        if "FCR" in t.columns and "fuel_flow_l_h" not in ex.series:
            ex.put("fuel_flow_l_h", ts, t.columns["FCR"].astype(float) * 0.06, "EFI.FCR (cm³/min × 0.06)")
        if "CFV" in t.columns and "fuel_consumed_l_total" not in ex.series:
            cfv = t.columns["CFV"].astype(float) / 1000.0
            ex.put("fuel_consumed_l_total", ts, unreset_counter(cfv), "EFI.CFV (resets joined)", "hold")
    # Intelligent Energy fuel cells: hydrogen "fuel" as a tank fraction; output power.
    for name, tank, pout in (("IEFC", "Tank", "OutPwr"), ("IE24", "FUEL", "POUT")):
        t = f.table(name)
        if t is None or len(t) == 0:
            continue
        ts = f.time_s(t)
        ex.notes["generator"] = "Intelligent Energy fuel cell"
        if tank in t.columns and "fuel_frac" not in ex.series:
            ex.put("fuel_frac", ts, f.value(t, tank, "fraction"), f"{name}.{tank}")
        if pout in t.columns and "gen_power_w" not in ex.series:
            ex.put("gen_power_w", ts, t.columns[pout].astype(float), f"{name}.{pout}")


def unreset_counter(values: np.ndarray) -> np.ndarray:
    """A cumulative counter that restarts from zero (e.g. EFI consumed fuel at each engine stop), made monotone."""
    v = np.asarray(values, float)
    if v.size == 0:
        return v
    d = np.diff(v, prepend=v[0])
    d = np.where(d < 0, np.maximum(v, 0.0), d)  # after a reset the new reading is what was burnt since
    return v[0] + np.cumsum(np.where(np.isfinite(d), d, 0.0))


# --- PX4 ULog --------------------------------------------------------------------------------------------------------
def quaternion_to_euler(w, x, y, z):
    """ZYX Euler angles (roll, pitch, yaw; rad) of unit quaternions (Hamilton, body FRD to NED, as PX4 logs them)."""
    w, x, y, z = (np.asarray(a, float) for a in (w, x, y, z))
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


_MAV_TYPES = {1: "FIXED_WING", 2: "QUADROTOR", 4: "HELICOPTER", 13: "HEXAROTOR", 14: "OCTOROTOR", 15: "TRICOPTER",
              19: "VTOL_TAILSITTER_DUOROTOR", 20: "VTOL_TAILSITTER_QUADROTOR", 21: "VTOL_TILTROTOR",
              22: "VTOL_FIXEDROTOR", 29: "DODECAROTOR"}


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
    vehicle = _MAV_TYPES.get(int(mav_type), f"MAV_TYPE {int(mav_type)}") if mav_type is not None else None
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


# --- MAVLink telemetry log -------------------------------------------------------------------------------------------
_AUTOPILOTS = {3: "ArduPilot", 12: "PX4", 0: "generic"}
_UINT16_MAX = 65535


def _vehicle_system(tlog):
    """(sysid, autopilot, mav_type) of the vehicle: the system whose component 1 heartbeats as an autopilot."""
    hb = tlog.read("HEARTBEAT")
    if hb is None or len(hb) == 0:
        return None, None, None
    ok = (hb.columns["autopilot"] != 8) & (hb.columns["type"] != 6)  # not INVALID, not a GCS
    if not ok.any():
        return None, None, None
    sys_ids, counts = np.unique(hb.sysid[ok], return_counts=True)
    sysid = int(sys_ids[np.argmax(counts)])
    sel = ok & (hb.sysid == sysid)
    return sysid, int(np.bincount(hb.columns["autopilot"][sel]).argmax()), int(np.bincount(hb.columns["type"][sel]).argmax())


class _BootClock:
    """Maps tlog receive times to the vehicle's time since boot, for the longest boot session in the log.

    Messages with ``time_boot_ms`` give the map directly; others (SYS_STATUS, BATTERY_STATUS, ...) are placed by
    interpolating the receive-time -> boot-time pairs of the session. A reboot shows as boot time going back.
    """

    def __init__(self, recv_us, boot_s, boots, t0_us, t1_us):
        self.recv_us, self.boot, self.boots, self.t0_us, self.t1_us = recv_us, boot_s, boots, t0_us, t1_us

    @classmethod
    def from_tables(cls, tables):
        recv, boot = [], []
        for t, m in tables:
            if t is not None:
                recv.append(t.timestamp_us[m].astype(np.int64))
                boot.append(t.columns["time_boot_ms"][m] * 1e-3)
        if not recv:
            return None
        recv = np.concatenate(recv)
        boot = np.concatenate(boot)
        order = np.argsort(recv, kind="stable")
        recv, boot = recv[order], boot[order]
        cuts = np.flatnonzero(np.diff(boot) < -1.0) + 1  # boot time going back by more than 1 s: a reboot
        edges = np.concatenate([[0], cuts, [recv.size]])
        k = int(np.argmax([recv[e - 1] - recv[s] for s, e in zip(edges[:-1], edges[1:])]))
        s, e = edges[k], edges[k + 1]
        # Within a session the boot time is monotone; a stray late packet must not fold the map.
        b = np.maximum.accumulate(boot[s:e])
        return cls(recv[s:e], b, len(edges) - 1, int(recv[s]), int(recv[e - 1]))

    def boot_s(self, recv_us, time_boot_ms=None):
        recv_us = np.asarray(recv_us, np.int64)
        inside = (recv_us >= self.t0_us - 500_000) & (recv_us <= self.t1_us + 500_000)
        if time_boot_ms is not None:
            b = np.asarray(time_boot_ms, float) * 1e-3
            expect = np.interp(recv_us, self.recv_us, self.boot)
            ok = inside & (np.abs(b - expect) < 5.0)  # a message from another boot session
            return np.where(ok, b, np.nan)
        return np.where(inside, np.interp(recv_us, self.recv_us, self.boot), np.nan)


def extract_tlog(tlog) -> Extraction:
    """Canonical channels of an opened :class:`~logtools.readers.tlog.TlogLog`."""
    sysid, autopilot, mav_type = _vehicle_system(tlog)
    vendor = _AUTOPILOTS.get(autopilot, f"MAV_AUTOPILOT {autopilot}") if autopilot is not None else "unknown"
    vehicle = _MAV_TYPES.get(mav_type, f"MAV_TYPE {mav_type}") if mav_type is not None else None
    ex = Extraction("tlog", vendor, None, vehicle, message_counts=tlog.counts())

    def table(name):
        t = tlog.read(name)
        if t is None or len(t) == 0:
            return None, None
        mask = (t.sysid == sysid) if sysid is not None else np.ones(len(t), bool)
        return (t, mask) if mask.any() else (None, None)

    clock = _BootClock.from_tables([table(n) for n in ("ATTITUDE", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT")])
    if clock is None:
        ex.notes["time_base"] = "no message with time_boot_ms: time_s counts from the first tlog record"
    elif clock.boots > 1:
        ex.warnings.append(f"the vehicle booted {clock.boots} times during this log; the dataset holds the longest "
                           f"boot session ({clock.t0_us * 1e-6:.0f}..{clock.t1_us * 1e-6:.0f} s UNIX time)")

    def boot_time(t, m):
        """Seconds since boot of the selected rows, NaN for rows outside the boot session kept."""
        if clock is None:
            return t.timestamp_us[m] * 1e-6 - t.timestamp_us[0] * 1e-6
        return clock.boot_s(t.timestamp_us[m], t.columns["time_boot_ms"][m] if "time_boot_ms" in t.columns else None)

    params = {}
    t, m = table("PARAM_VALUE")
    if t is not None:
        for pid, val in zip(t.columns["param_id"][m], t.columns["param_value"][m]):
            params[str(pid)] = float(val)
    ex.params = params

    t, m = table("LOCAL_POSITION_NED")
    if t is not None:
        ts = boot_time(t, m)
        for col, fld in (("x_m", "x"), ("y_m", "y"), ("z_m", "z"), ("vx_m_s", "vx"), ("vy_m_s", "vy"),
                         ("vz_m_s", "vz")):
            ex.put(col, ts, t.columns[fld][m], f"LOCAL_POSITION_NED.{fld}")
    else:
        ex.warnings.append("no LOCAL_POSITION_NED messages")
    t, m = table("ATTITUDE")
    if t is not None:
        ts = boot_time(t, m)
        for col, fld in (("roll_rad", "roll"), ("pitch_rad", "pitch"), ("yaw_rad", "yaw")):
            ex.put(col, ts, t.columns[fld][m], f"ATTITUDE.{fld}", "angle")

    # Flight battery: BATTERY_STATUS id 0 when present (ArduPilot sends one per monitor instance), else SYS_STATUS.
    t, m = table("BATTERY_STATUS")
    fuel_ids = set()
    if t is not None:
        for bid in np.unique(t.columns["id"][m]):
            mt = params.get(battery_param_prefix(int(bid)) + "MONITOR")
            if mt is not None and int(mt) in _NOT_ELECTRICAL:
                fuel_ids.add(int(bid))
        m0 = m & (t.columns["id"] == (min(set(np.unique(t.columns["id"][m]).tolist()) - fuel_ids)
                                       if set(np.unique(t.columns["id"][m]).tolist()) - fuel_ids else -1))
        if m0.any():
            ts = boot_time(t, m0)
            cells = t.columns["voltages"][m0].astype(float)
            cells = np.where(cells == _UINT16_MAX, 0.0, cells)
            v = cells.sum(axis=1) / 1000.0
            if "voltages_ext" in t.columns:
                ext = t.columns["voltages_ext"][m0].astype(float)
                v = v + np.where((ext == _UINT16_MAX) | (ext == 0), 0.0, ext).sum(axis=1) / 1000.0
            v = np.where(v > 0, v, np.nan)
            i = t.columns["current_battery"][m0].astype(float)
            i = np.where(i == -1, np.nan, i / 100.0)
            ex.put("batt_voltage_v", ts, v, "BATTERY_STATUS.voltages")
            ex.put("batt_current_a", ts, i, "BATTERY_STATUS.current_battery")
            ex.put("batt_power_w", ts, v * i, "BATTERY_STATUS.voltages*current_battery")
            rem = t.columns["battery_remaining"][m0].astype(float)
            ex.put("batt_soc", ts, np.where(rem < 0, np.nan, rem / 100.0), "BATTERY_STATUS.battery_remaining")
    if "batt_voltage_v" not in ex.series:
        t, m = table("SYS_STATUS")
        if t is not None:
            ts = boot_time(t, m)
            v = t.columns["voltage_battery"][m].astype(float)
            v = np.where((v == _UINT16_MAX) | (v <= 0), np.nan, v / 1000.0)  # 0: no monitor
            i = t.columns["current_battery"][m].astype(float)
            i = np.where(i == -1, np.nan, i / 100.0)
            rem = t.columns["battery_remaining"][m].astype(float)
            ex.put("batt_voltage_v", ts, v, "SYS_STATUS.voltage_battery")
            ex.put("batt_current_a", ts, i, "SYS_STATUS.current_battery")
            ex.put("batt_power_w", ts, v * i, "SYS_STATUS.voltage_battery*current_battery")
            ex.put("batt_soc", ts, np.where(rem < 0, np.nan, rem / 100.0), "SYS_STATUS.battery_remaining")

    t, m = table("GENERATOR_STATUS")
    if t is not None:
        ts = boot_time(t, m)
        rpm = t.columns["generator_speed"][m].astype(float)
        ex.put("gen_rpm", ts, np.where(rpm == _UINT16_MAX, np.nan, rpm), "GENERATOR_STATUS.generator_speed")
        bus = t.columns["bus_voltage"][m].astype(float)
        pg = t.columns["power_generated"][m].astype(float)
        load_i = t.columns["load_current"][m].astype(float)
        bat_i = t.columns["battery_current"][m].astype(float)
        ex.put("gen_voltage_v", ts, bus, "GENERATOR_STATUS.bus_voltage")
        ex.put("gen_power_w", ts, pg, "GENERATOR_STATUS.power_generated")
        with np.errstate(divide="ignore", invalid="ignore"):
            ex.put("gen_current_a", ts, np.where(bus > 0, pg / bus, np.nan), "GENERATOR_STATUS.power_generated/bus_voltage")
        ex.put("load_power_w", ts, load_i * bus, "GENERATOR_STATUS.load_current*bus_voltage")
        if "batt_current_a" not in ex.series:
            ex.put("batt_current_a", ts, bat_i, "GENERATOR_STATUS.battery_current")
            ex.put("batt_power_w", ts, bat_i * bus, "GENERATOR_STATUS.battery_current*bus_voltage")
    t, m = table("EFI_STATUS")
    if t is not None:
        ts = boot_time(t, m)
        if "gen_rpm" not in ex.series:
            ex.put("gen_rpm", ts, t.columns["rpm"][m], "EFI_STATUS.rpm")
        ex.put("fuel_flow_l_h", ts, t.columns["fuel_flow"][m] * 0.06, "EFI_STATUS.fuel_flow (cm³/min × 0.06)")
        ex.put("fuel_consumed_l_total", ts, unreset_counter(t.columns["fuel_consumed"][m] / 1000.0),
               "EFI_STATUS.fuel_consumed", "hold")
    return ex
