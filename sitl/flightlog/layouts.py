"""Message layouts the simulated vehicle logs, as ArduCopter 4.6.2 defines them (LOGS.md §B).

A :class:`Layout` is what one FMT record plus its FMTU record state about a message type: name, format characters,
column names, and one unit character and one multiplier character per field (decoded by
:data:`infra.dataflash.UNITS` and :data:`infra.dataflash.MULTS`, LOGS.md §B.5). Nothing here writes bytes;
:mod:`sitl.flightlog.writer` does.

Where each layout comes from is said next to it:

* "from the 4.6.2 log": read with :class:`logtools.readers.dataflash.DataFlashLog` from the real ArduCopter V4.6.2
  log ``tests/data/logs/amc_backend_log_80k.bin`` (its FMT and FMTU records; ``type_id`` is the id that log uses);
* "LOGS.md B.1": the hybrid power / engine messages, which no public log contains. They are written with
  ArduPilot's dynamic ("WriteStreaming") mechanism, so they have no fixed id (``type_id=None``).

The tests hold the standard layouts to the real log, so a typo here fails loudly rather than producing a fixture
that only our own reader accepts.
"""

from __future__ import annotations

from dataclasses import dataclass

from infra.dataflash import FORMAT_SIZES, HEADER_LEN, MULTS, UNITS


@dataclass(frozen=True)
class Layout:
    """The definition of one DataFlash message type.

    Parameters
    ----------
    name : str
        Message name, 1-4 ASCII characters.
    format : str
        One format character per field (at most 16), see :data:`infra.dataflash.FORMAT_CHARS`.
    columns : tuple of str
        Field names, one per format character; joined with commas they must fit in 64 bytes.
    units : str
        One unit id per field (keys of :data:`infra.dataflash.UNITS`).
    mults : str
        One multiplier id per field (keys of :data:`infra.dataflash.MULTS`).
    type_id : int or None
        The message id ArduCopter 4.6.2 uses for this type, or None for dynamically numbered types. The writer uses
        it when free; readers must never rely on it (ids drift between firmware versions).
    """

    name: str
    format: str
    columns: tuple[str, ...]
    units: str
    mults: str
    type_id: int | None = None

    def __post_init__(self) -> None:
        where = f"layout {self.name!r}"
        if not (1 <= len(self.name) <= 4) or not self.name.isascii():
            raise ValueError(f"{where}: the name must be 1-4 ASCII characters")
        if not (1 <= len(self.format) <= 16):
            raise ValueError(f"{where}: the format must have 1-16 characters, not {len(self.format)}")
        bad = sorted(set(self.format) - set(FORMAT_SIZES))
        if bad:
            raise ValueError(f"{where}: unknown format character(s) {''.join(bad)!r}")
        n = len(self.format)
        if not isinstance(self.columns, tuple):
            raise ValueError(f"{where}: columns must be a tuple of names")
        for label, seq in (("columns", self.columns), ("units", self.units), ("mults", self.mults)):
            if len(seq) != n:
                raise ValueError(f"{where}: {len(seq)} {label} for {n} format characters")
        if len(set(self.columns)) != n or not all(c and c.isascii() and "," not in c for c in self.columns):
            raise ValueError(f"{where}: column names must be distinct, non-empty ASCII without commas")
        if len(",".join(self.columns)) > 64:
            raise ValueError(f"{where}: the column list is longer than the 64 bytes FMT has for it")
        bad = sorted(set(self.units) - set(UNITS))
        if bad:
            raise ValueError(f"{where}: unknown unit id(s) {''.join(bad)!r}")
        bad = sorted(set(self.mults) - set(MULTS))
        if bad:
            raise ValueError(f"{where}: unknown multiplier id(s) {''.join(bad)!r}")
        if self.length > 255:
            raise ValueError(f"{where}: a record of {self.length} bytes does not fit FMT's uint8 length")
        if self.type_id is not None and not (0 <= self.type_id <= 255):
            raise ValueError(f"{where}: type_id {self.type_id} is not a byte")

    @property
    def length(self) -> int:
        """Record length in bytes, including the 3-byte header (the FMT ``Length`` field)."""
        return HEADER_LEN + sum(FORMAT_SIZES[ch] for ch in self.format)

    @property
    def columns_text(self) -> str:
        """The FMT ``Columns`` string."""
        return ",".join(self.columns)


def _layout(name: str, fmt: str, columns: str, units: str, mults: str, type_id: int | None = None) -> Layout:
    return Layout(name, fmt, tuple(columns.split(",")), units, mults, type_id)


_TABLE = [
    # --- the log's own metadata (from the 4.6.2 log) ---------------------------------------------------------------
    _layout("FMT", "BBnNZ", "Type,Length,Name,Format,Columns", "-b---", "-----", 128),
    _layout("FMTU", "QBNN", "TimeUS,FmtType,UnitIds,MultIds", "s---", "F---", 118),
    _layout("UNIT", "QbZ", "TimeUS,Id,Label", "s--", "F--", 119),
    _layout("MULT", "Qbd", "TimeUS,Id,Mult", "s--", "F--", 120),
    # --- system messages (from the 4.6.2 log) ----------------------------------------------------------------------
    _layout("PARM", "QNff", "TimeUS,Name,Value,Default", "s---", "F---", 32),
    _layout("MSG", "QZ", "TimeUS,Message", "s-", "F-", 59),
    _layout("MODE", "QMBB", "TimeUS,Mode,ModeNum,Rsn", "s---", "F---", 122),
    _layout("ARM", "QBIBB", "TimeUS,ArmState,ArmChecks,Forced,Method", "s----", "F----", 186),
    _layout("EV", "QB", "TimeUS,Id", "s-", "F-", 181),
    _layout("CMD", "QHHHffffLLfB", "TimeUS,CTot,CNum,CId,Prm1,Prm2,Prm3,Prm4,Lat,Lng,Alt,Frame", "s-------DUm-",
            "F-------GG0-", 93),
    _layout("VER", "QBHBBBBIZHBB", "TimeUS,BT,BST,Maj,Min,Pat,FWT,GH,FWS,APJ,BU,FV", "s-----------",
            "F-----------", 206),
    _layout("ORGN", "QBLLe", "TimeUS,Type,Lat,Lng,Alt", "s#DUm", "F-GGB", 73),
    # --- navigation and control (from the 4.6.2 log) ---------------------------------------------------------------
    _layout("ATT", "QffffffB", "TimeUS,DesRoll,Roll,DesPitch,Pitch,DesYaw,Yaw,AEKF", "sddddhh-", "F000000-", 72),
    _layout("POS", "QLLfff", "TimeUS,Lat,Lng,Alt,RelHomeAlt,RelOriginAlt", "sDUmmm", "FGG000", 74),
    _layout("XKF1", "QBccCfffffffccce", "TimeUS,C,Roll,Pitch,Yaw,VN,VE,VD,dPD,PN,PE,PD,GX,GY,GZ,OH",
            "s#ddhnnnnmmmkkkm", "F-BBB0000000BBBB", 44),
    _layout("CTUN", "Qffffffefffhh", "TimeUS,ThI,ABst,ThO,ThH,DAlt,Alt,BAlt,DSAlt,SAlt,TAlt,DCRt,CRt",
            "s----mmmmmmnn", "F----00B000BB", 0),
    _layout("RCOU", "QHHHHHHHHHHHHHH", "TimeUS,C1,C2,C3,C4,C5,C6,C7,C8,C9,C10,C11,C12,C13,C14",
            "sYYYYYYYYYYYYYY", "F--------------", 62),
    _layout("PSCN", "Qfffffffff", "TimeUS,DPN,TPN,PN,DVN,TVN,VN,DAN,TAN,AN", "smmmnnnooo", "F000000000", 188),
    _layout("PSCE", "Qfffffffff", "TimeUS,DPE,TPE,PE,DVE,TVE,VE,DAE,TAE,AE", "smmmnnnooo", "F000000000", 189),
    _layout("PSCD", "Qfffffffff", "TimeUS,DPD,TPD,PD,DVD,TVD,VD,DAD,TAD,AD", "smmmnnnooo", "F000000000", 190),
    # --- sensors (from the 4.6.2 log) ------------------------------------------------------------------------------
    _layout("GPS", "QBBIHBcLLeffffB", "TimeUS,I,Status,GMS,GWk,NSats,HDop,Lat,Lng,Alt,Spd,GCrs,VZ,Yaw,U",
            "s#-s-S-DUmnhnh-", "F--C-0BGGB000--", 94),
    _layout("IMU", "QBffffffIIfBBHH", "TimeUS,I,GyrX,GyrY,GyrZ,AccX,AccY,AccZ,EG,EA,T,GH,AH,GHz,AHz",
            "s#EEEooo--O--zz", "F-000000-----00", 163),
    # --- battery / fuel monitors (from the 4.6.2 log); BAT is reused for fuel instances (LOGS.md B.2) ---------------
    _layout("BAT", "QBfffffcfBBB", "TimeUS,Inst,Volt,VoltR,Curr,CurrTot,EnrgTot,Temp,Res,RemPct,H,SH",
            "s#vvAaXOw%-%", "F-000C0?0000", 88),
    _layout("BCL", "QBfHHHHHHHHHHHH", "TimeUS,Instance,Volt,V1,V2,V3,V4,V5,V6,V7,V8,V9,V10,V11,V12",
            "s#vvvvvvvvvvvvv", "F-0CCCCCCCCCCCC", 89),
    # --- hybrid power and engine (LOGS.md B.1; dynamic ids) --------------------------------------------------------
    # RichenPower generator, as 4.6.x names it (LOGS.md B.1).
    _layout("GEN", "QIIHHffB", "TimeUS,runTime,maintTime,errors,rpm,ovolt,ocurr,mode", "s-------", "F-------"),
    # The same message after ArduPilot's rename (LOGS.md B.1: fields presumed unchanged, not seen in a stored file).
    _layout("RICH", "QIIHHffB", "TimeUS,runTime,maintTime,errors,rpm,ovolt,ocurr,mode", "s-------", "F-------"),
    # Loweheiser generator + EFI (LOGS.md B.1). The FF/PW/EP unit metadata is known to be wrong; it is reproduced
    # as the firmware writes it, because the fixtures must carry the same traps as real logs.
    _layout("LOEG", "QBfffffffffffff", "TimeUS,I,VB,CB,CG,Th,EB,RPM,PW,FF,FC,EP,EMT,CHT,TPS",
            "s#vAA%vqsylPOO%", "F----000F000000"),
    # Engine control unit status (LOGS.md B.1; pressures are kPa and temperatures kelvin despite the labels).
    _layout("EFI", "QBIffffffffffBB", "TimeUS,LP,Rpm,SDT,ATM,IMP,IMT,ECT,OilP,OilT,FP,FCR,CFV,TPS,IDX",
            "s%qsPPOOPOP--%-", "F00C--00-0-0000"),
    # Engine status enums (LOGS.md B.1 says 'all "-"'; TimeUS keeps its s/F like every other TimeUS, which is also
    # what ArduPilot's source writes).
    _layout("EFI2", "QBBBBBBBBBBBB", "TimeUS,Healthy,ES,GE,CSE,TS,FPS,OPS,DS,MS,DebS,SPU,IDX",
            "s------------", "F------------"),
    # Per-cylinder engine data (LOGS.md B.1; CHT/EGT in kelvin despite the degC label).
    _layout("ECYL", "QBfffffB", "TimeUS,Inst,IgnT,InjT,CHT,EGT,Lambda,IDX", "s#dsOO--", "F-0C0000"),
    # Intelligent Energy 2.4 kW fuel cell, legacy protocol (LOGS.md B.1; FUEL is a 0-1 fraction).
    _layout("IE24", "Qfiii", "TimeUS,FUEL,SPMPWR,POUT,ERR", "s%WW-", "F2---"),
    # Intelligent Energy fuel cell, V2 protocol (LOGS.md B.1; Tank is a fraction despite the % label).
    _layout("IEFC", "QfffhHBhBII", "TimeUS,Tank,Inlet,BattV,OutPwr,SPMPwr,FNo,BPwr,State,F1,F2", "s%-vWW-W---",
            "F----------"),
]

#: Every layout by name.
LAYOUTS: dict[str, Layout] = {lay.name: lay for lay in _TABLE}

#: Layouts whose ``type_id`` and strings were read from the real ArduCopter 4.6.2 log.
FROM_462_LOG: frozenset[str] = frozenset(n for n, lay in LAYOUTS.items() if lay.type_id is not None)

#: Layouts taken from LOGS.md §B.1 (no public log has them).
FROM_LOGS_MD: frozenset[str] = frozenset(n for n, lay in LAYOUTS.items() if lay.type_id is None)
