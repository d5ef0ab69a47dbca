"""ArduPilot DataFlash field access: the log's own FMTU/UNIT/MULT metadata, with the fields whose labels are known to
be wrong (:data:`UNIT_OVERRIDES`) and the scalings of logs older than FMTU, applied once for every message this
package reads (:class:`ArduPilotFields`).
"""

from __future__ import annotations

import math

import numpy as np

from infra.dataflash import FORMAT_CHARS
from logtools.channels.extraction import Extraction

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
    ("GPS", "Lng"): ("deglongitude", 1.0),  # the same 3.6-era label, on GPS and ORGN too
    ("ORGN", "Lng"): ("deglongitude", 1.0),
}
# Format characters that carry their own scaling (c C e E L): the reader has applied it, and FMTU never adds one.
_SCALED_FORMATS = frozenset(c for c, spec in FORMAT_CHARS.items() if spec.scale != 1.0)


# The fields this module reads of each message (the reader then decodes just these, in one pass).
_TIME = ("TimeUS", "TimeMS")
FIELDS_USED = {
    "XKF1": _TIME + ("C", "PN", "PE", "PD", "VN", "VE", "VD", "Roll", "Pitch", "Yaw"),
    "NKF1": _TIME + ("PN", "PE", "PD", "VN", "VE", "VD", "Roll", "Pitch", "Yaw"),
    "EKF1": _TIME + ("PN", "PE", "PD", "VN", "VE", "VD", "Roll", "Pitch", "Yaw"),
    "ATT": _TIME + ("Roll", "Pitch", "Yaw"),
    "BAT": _TIME + ("Inst", "Instance", "Volt", "Curr", "CurrTot", "RemPct", "H"),  # H: the monitor healthy
    "CURR": _TIME + ("Volt", "Curr", "CurrTot"),
}


def battery_param_prefix(instance: int) -> str:
    """ArduPilot's parameter prefix of battery monitor ``instance`` (0-based): BATT_, BATT2_ .. BATT9_, BATTA_ .."""
    if instance == 0:
        return "BATT_"
    if instance < 9:
        return f"BATT{instance + 1}_"
    return f"BATT{chr(ord('A') + instance - 9)}_"


class ArduPilotFields:
    """Field access with the log's own unit metadata, the override table and legacy scalings applied."""

    def __init__(self, log, ex: Extraction):
        self.log = log
        self.ex = ex
        self.units = log.units()
        self._tables: dict = {}
        self._overrides_seen: set = set()

    def table(self, name):
        if name not in self._tables:
            self._tables[name] = self.log.read(name, fields=FIELDS_USED.get(name))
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
