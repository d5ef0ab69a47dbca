"""ArduPilot DataFlash (``.bin``): what its messages mean. The log's own FMTU/UNIT/MULT metadata with the fields
whose labels are known to be wrong (:data:`UNIT_OVERRIDES`), the primary EKF core, ``BATTn_MONITOR`` roles (a
``BAT`` instance may be a fuel-flow meter or a generator), and the generators and EFIs ArduPilot logs.
"""

from __future__ import annotations

import math
import re

import numpy as np

from infra.dataflash import FORMAT_CHARS
from logtools.channels.extraction import Extraction, unreset_counter, wrap_pi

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
NOT_ELECTRICAL_MONITORS = {MONITOR_FUEL_FLOW, MONITOR_FUEL_LEVEL_PWM, MONITOR_GENERATOR_ELEC, MONITOR_GENERATOR_FUEL,
                           MONITOR_FUEL_LEVEL_ANALOG, 27}



# Format characters that carry their own scaling (c C e E L): the reader has applied it, and FMTU never adds one.
_SCALED_FORMATS = frozenset(c for c, spec in FORMAT_CHARS.items() if spec.scale != 1.0)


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
    flight = [i for i in sorted(insts) if roles[i] is None or roles[i] not in NOT_ELECTRICAL_MONITORS]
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
        if mt not in NOT_ELECTRICAL_MONITORS:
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
