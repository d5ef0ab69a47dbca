"""ArduPilot DataFlash power channels: ``BATTn_MONITOR`` roles (a ``BAT`` instance may be the flight battery, a
fuel-flow meter, a fuel level or a generator), and the generators and EFIs ArduPilot logs under their own names
(RICH/GEN, LOEG, EFI, IEFC/IE24).
"""

from __future__ import annotations

import numpy as np

from logtools.channels.ardupilot_fields import ArduPilotFields, battery_param_prefix
from logtools.channels.extraction import Extraction, unreset_counter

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



def bat_instances(f: ArduPilotFields):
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

def _monitor_type(params, inst) -> int | None:
    v = params.get(battery_param_prefix(inst) + "MONITOR")
    return None if v is None else int(v)


# GEN_TYPE of the Loweheiser driver (AP_Generator.h: GEN_TYPE 4 = Loweheiser).
GEN_TYPE_LOWEHEISER = 4


class _Rows:
    """One BAT instance's records, every value NaN where ArduPilot logged the monitor unhealthy.

    ``Log_Write_BAT`` (AP_BattMonitor_Logging.cpp) writes each monitor's state with ``H`` = ``_state.healthy`` and
    ``RemPct`` = 255 when it has no remaining-capacity estimate; a monitor the firmware cannot read (in SITL: the fuel
    level monitors 12 and 24, "FuelLevelPWM: Failed to attach interrupt") is logged with H = 0 and placeholder
    numbers (Volt 1 or 0, CurrTot 0). Those are not readings: they come out as NaN."""

    def __init__(self, f: ArduPilotFields, t, mask):
        self.f, self.t = f, t
        self.sel = (lambda a: a[mask]) if mask is not None else (lambda a: a)
        self.time_s = self.sel(f.time_s(t))
        self.healthy = self.sel(t.columns["H"] != 0) if "H" in t.columns else np.ones(self.time_s.shape, bool)

    def has(self, fld: str) -> bool:
        return fld in self.t.columns

    def raw(self, fld: str) -> np.ndarray:
        """The field as stored (no unit scaling), NaN where unhealthy."""
        return np.where(self.healthy, self.sel(self.t.columns[fld].astype(np.float64)), np.nan)

    def value(self, fld: str, unit: str, legacy=None) -> np.ndarray:
        return np.where(self.healthy, self.sel(self.f.value(self.t, fld, unit, legacy)), np.nan)

    def rem_frac(self) -> np.ndarray:
        pct = self.raw("RemPct")
        return np.where(pct == 255, np.nan, pct) / 100.0  # 255: (uint8)-1, "no estimate"


def _fuel_monitor_counts_ml(tot: np.ndarray, rem_frac: np.ndarray, cap: float | None, gen_type) -> bool:
    """Whether a Generator-Fuel monitor's CurrTot is millilitres used out of a ``BATTn_CAPACITY`` mL tank (True) or
    percent of the tank used (False).

    Both occur in ArduCopter 4.7 (2598e9d4), seen in its SITL logs: with the IE fuel cell (which reports a fuel
    fraction) CurrTot = 100·(1 − fraction) and RemPct = 100 − CurrTot whatever BATTn_CAPACITY holds (the driver
    forces the capacity to 100 in memory; AP_BattMonitor_Generator.cpp); with the Loweheiser (which reports no fuel
    fraction, only consumption: ``_consumed_mah = accumulated_consumed_fuel_litres * 1000`` in
    AP_Generator_Loweheiser.cpp) CurrTot is the mL burnt and RemPct = floor(100·(1 − CurrTot/BATTn_CAPACITY)). The
    log tells which: RemPct agrees with one capacity or the other. Where it cannot (nothing burnt yet, or the
    capacity is 100), the generator type decides."""
    if not cap or cap == 100:
        return False
    ok = np.isfinite(tot) & np.isfinite(rem_frac)
    if ok.any():
        # RemPct is an integer percent, truncated: within 1 percentage point below the exact value.
        fits_ml = np.all(np.abs(rem_frac[ok] - (1.0 - tot[ok] / cap)) <= 0.0101)
        fits_pct = np.all(np.abs(rem_frac[ok] - (1.0 - tot[ok] / 100.0)) <= 0.0101)
        if fits_ml != fits_pct:
            return bool(fits_ml)
    return gen_type == GEN_TYPE_LOWEHEISER


def extract_batteries(f: ArduPilotFields, ex: Extraction, params) -> None:
    insts = bat_instances(f)
    gen_type = params.get("GEN_TYPE")
    gen_type = None if gen_type is None else int(gen_type)
    roles = {}
    rows = {}
    for inst in sorted(insts):
        mt = _monitor_type(params, inst)
        roles[inst] = mt
        rows[inst] = r = _Rows(f, *insts[inst])
        ex.notes[f"battery_instance_{inst}"] = (f"{battery_param_prefix(inst)}MONITOR={mt} "
                                                f"({MONITOR_NAMES.get(mt, 'unknown') if mt is not None else 'not logged'})")
        if r.time_s.size and not r.healthy.any():
            ex.notes[f"battery_instance_{inst}"] += ": never healthy in the log (BAT.H = 0), its values are NaN"
            ex.warnings.append(f"battery monitor {inst} ({battery_param_prefix(inst)}MONITOR={mt}) is logged "
                               "unhealthy throughout (BAT.H = 0): ArduPilot could not read it, its channels are NaN")
    flight = [i for i in sorted(insts) if roles[i] is None or roles[i] not in NOT_ELECTRICAL_MONITORS]
    if flight:
        inst = flight[0]
        t, mask = insts[inst]
        r = rows[inst]
        label = f"{t.name}[{inst}]" if mask is not None else t.name
        ts = r.time_s
        legacy = {"h": 0.01, "H": 0.01}  # ≤3.3 CURR stores centivolts / centiamps as int16
        v = r.value("Volt", "V", legacy) if r.has("Volt") else None
        i = r.value("Curr", "A", legacy) if r.has("Curr") else None
        if v is not None:
            ex.put("batt_voltage_v", ts, v, f"{label}.Volt")
        if i is not None:
            ex.put("batt_current_a", ts, i, f"{label}.Curr")
        if v is not None and i is not None:
            ex.put("batt_power_w", ts, v * i, f"{label}.Volt*Curr")
        cap_mah = params.get(battery_param_prefix(inst) + "CAPACITY")
        if r.has("RemPct"):
            ex.put("batt_soc", ts, r.rem_frac(), f"{label}.RemPct")
        elif r.has("CurrTot") and cap_mah:
            used_mah = r.raw("CurrTot")  # mAh in every era (FMTU: Ah with mult 1e-3)
            ex.put("batt_soc", ts, 1.0 - used_mah / cap_mah,
                   f"{label}.CurrTot / {battery_param_prefix(inst)}CAPACITY")
    for inst in sorted(insts):
        mt = roles[inst]
        if mt not in NOT_ELECTRICAL_MONITORS:
            continue
        t, mask = insts[inst]
        r = rows[inst]
        label = f"{t.name}[{inst}]"
        ts = r.time_s
        prefix = battery_param_prefix(inst)
        cap_ml = params.get(prefix + "CAPACITY")
        raw_curr = r.raw("Curr") if r.has("Curr") else None
        raw_tot = r.raw("CurrTot") if r.has("CurrTot") else None  # "mAh" as logged
        if mt == MONITOR_GENERATOR_ELEC:
            if gen_type == GEN_TYPE_LOWEHEISER:
                # AP_Generator_Loweheiser hands this monitor the unit's own battery (``_current =
                # packet.curr_batt``) and the fuel it burnt as "mAh" (``_consumed_mah``): the generator's output is
                # LOEG.CG, read with LOEG (extract_generators).
                ex.notes[f"battery_instance_{inst}"] += ("; Loweheiser: Curr is the unit's battery current and "
                                                         "CurrTot the fuel burnt in mL, generator channels from LOEG")
                continue
            if r.has("Volt"):
                ex.put("gen_voltage_v", ts, r.value("Volt", "V"), f"{label}.Volt")
            if raw_curr is not None:
                ex.put("gen_current_a", ts, raw_curr, f"{label}.Curr")
                if r.has("Volt"):
                    ex.put("gen_power_w", ts, r.value("Volt", "V") * raw_curr, f"{label}.Volt*Curr")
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
            if raw_tot is not None and cap_ml and np.isfinite(raw_tot).any():
                ex.put("fuel_l", ts, (cap_ml - raw_tot) / 1000.0, f"{label}.CurrTot, {prefix}CAPACITY")
                ex.notes["tank_l"] = repr(cap_ml / 1000.0)
                ex.notes["tank_l_source"] = f"{prefix}CAPACITY"
            elif r.has("RemPct"):
                ex.put("fuel_frac", ts, r.rem_frac(), f"{label}.RemPct")
        elif mt == MONITOR_GENERATOR_FUEL and raw_tot is not None:
            rem = r.rem_frac() if r.has("RemPct") else np.full(ts.shape, np.nan)
            if _fuel_monitor_counts_ml(raw_tot, rem, cap_ml, gen_type):
                ex.unit_overrides.append(f"{label}.CurrTot: logged as 'mAh', read as 'ml used' ({prefix}MONITOR=18, "
                                         f"RemPct against {prefix}CAPACITY in ml)")
                ex.put("fuel_consumed_l_total", ts, raw_tot / 1000.0, f"{label}.CurrTot", "hold")
                ex.put("fuel_l", ts, (cap_ml - raw_tot) / 1000.0, f"{prefix}CAPACITY minus {label}.CurrTot", "hold")
                ex.notes["tank_l"] = repr(cap_ml / 1000.0)
                ex.notes["tank_l_source"] = f"{prefix}CAPACITY"
            else:
                ex.unit_overrides.append(f"{label}.CurrTot: logged as 'mAh', read as '% of tank used' "
                                         f"({prefix}MONITOR=18)")
                ex.put("fuel_frac", ts, 1.0 - raw_tot / 100.0, f"{label}.CurrTot")


def extract_generators(f: ArduPilotFields, ex: Extraction) -> None:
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
            # Litres (LOEG's unit 'l'; LOWEHEISER_GOV_EFI.efi_fuel_consumed). The SITL unit sends NaN here: then the
            # fuel monitor's CurrTot (the driver's integral of FF) or EFI.CFV supply the consumption.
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
