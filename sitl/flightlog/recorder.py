"""What the simulated vehicle logs: its DataFlash log, laid out as ArduCopter 4.6 with a Loweheiser-type hybrid
unit writes it.

What goes in (rates as a default-bitmask ArduCopter logs them, at each control period of the vehicle):

* ATT, XKF1 (two EKF3 cores; core 0 primary), POS, CTUN, RCOU (six motors) at the control rate;
* BAT instance 0: the flight pack (``BATT_MONITOR`` = 4); instance 1: generator electrical (``BATT2_MONITOR`` = 17,
  bus volts and generator amps); instance 2: fuel flow (``BATT3_MONITOR`` = 11: amps are l/h, mAh are ml consumed,
  ``BATT3_CAPACITY`` = the tank in ml), as a hybrid is configured (LOGS.md §B.2);
* LOEG (generator + EFI of the Loweheiser unit, fuel flow in l/h as the firmware stores it) and EFI at the control
  rate; MSG, VER, ORGN and the PARM table at the start (every parameter of :data:`sitl.vehicle_params.PARAMS`
  with its default, and a PARM record again when one is set);
* GPS instance 0 at 5 Hz as ArduPilot 4.7's Write_GPS lays it out (libraries/AP_GPS/LogStructure.h), its week and
  week-ms counted from :data:`UTC_START` plus the simulated time, so tools that date a log by its GPS
  (pymavlink, ``mavflighttime.py``) read 2026 rather than 1970;
* from an attached vehicle (:meth:`FlightLog.attach`): MODE on every mode change and again on arming (Rsn 26
  "initialised" for the first, 2 "GCS command" after), ARM and EV (LogEvent ids of AP_Logger.h: ARMED 10,
  DISARMED 11, AUTO_ARMED 15, LAND_COMPLETE_MAYBE 17, LAND_COMPLETE 18, NOT_LANDED 28), and CMD: the whole mission
  when it is loaded (AP_Logger's Write_EntireMission) and each command as it starts (AP_Mission's
  Write_Mission_Cmd), in the wire form of ``infra.mavlink.mission.wire_items``.

Values are the plant's truth plus, unless ``noise`` is off, seeded sensor noise of the size real logs show (EKF
position 2 cm, velocity 2 cm/s, attitude 0.05 deg, battery 20 mV / 0.1 A, fuel flow 1 %). Records are buffered and
written in time order every few seconds of flight, so a long flight costs little memory.
"""

from __future__ import annotations

import calendar
import math
import os
import time

import numpy as np

from infra.mavlink.frames import (EARTH_RADIUS_M, FRAME_GLOBAL, FRAME_GLOBAL_INT, FRAME_GLOBAL_RELATIVE_ALT,
                                  FRAME_GLOBAL_RELATIVE_ALT_INT, FRAME_GLOBAL_TERRAIN_ALT,
                                  FRAME_GLOBAL_TERRAIN_ALT_INT, HOME, HOME_ALT_M, HOME_LAT_DEG, HOME_LON_DEG)
from infra.mavlink.mission import wire_items
from sitl.flightlog.writer import DataFlashWriter
from sitl.vehicle_params import PARAMS

#: The UTC moment the simulated clock's zero stands for (GPS week and week-ms of the GPS records count from it).
UTC_START = calendar.timegm((2026, 1, 1, 0, 0, 0))
#: GPS time = UTC + leap seconds (18 since 2017); GPS weeks count from 1980-01-06, 315964800 s after 1970.
GPS_LEAP_S, GPS_EPOCH_UNIX_S = 18, 315964800
GPS_PERIOD_US = 200_000  # ArduPilot logs GPS at its 5 Hz update rate (SITL's GPS too)
# ArduPilot keeps a mission item's frame as the non-_INT variant (mission_cmd_to_mavlink_int), so CMD.Frame is 3
_FRAME_AS_STORED = {FRAME_GLOBAL_INT: FRAME_GLOBAL, FRAME_GLOBAL_RELATIVE_ALT_INT: FRAME_GLOBAL_RELATIVE_ALT,
                    FRAME_GLOBAL_TERRAIN_ALT_INT: FRAME_GLOBAL_TERRAIN_ALT}
MODE_REASON_INITIALISED, MODE_REASON_GCS = 26, 2   # ModeReason (AP_Vehicle/ModeReason.h)


def gps_week_ms(time_s):
    """GPS week and milliseconds of week of simulated time ``time_s`` (scalar or array) since :data:`UTC_START`."""
    gps_ms = np.round((UTC_START - GPS_EPOCH_UNIX_S + GPS_LEAP_S + np.asarray(time_s, float)) * 1000.0)
    week_ms = 7 * 86400 * 1000
    return (gps_ms // week_ms).astype(np.int64), (gps_ms % week_ms).astype(np.int64)

#: A live log is handed to the system at least this often, in seconds of flight and of wall time (issue 14: after
#: SIGKILL the log on disk reaches to within a second of the kill).
LIVE_FLUSH_S = 0.5

NOISE = {"pos_m": 0.02, "vel_m_s": 0.02, "att_deg": 0.05, "volt_v": 0.02, "curr_a": 0.1, "flow_frac": 0.01}


def default_params(tank_l: float, batt_capacity_ah: float) -> dict[str, float]:
    """The parameters a user of this vehicle would find in its log (the PARM table), for a tank of ``tank_l``
    litres and a flight pack of ``batt_capacity_ah``."""
    return {"BATT_MONITOR": 4, "BATT_CAPACITY": batt_capacity_ah * 1000.0, "BATT2_MONITOR": 17,
            "BATT3_MONITOR": 11, "BATT3_CAPACITY": tank_l * 1000.0, "AHRS_EKF_TYPE": 3, "EK3_ENABLE": 1,
            "EK3_PRIMARY": 0, "FRAME_CLASS": 2, "FRAME_TYPE": 1, "GEN_TYPE": 6, "EFI_TYPE": 0, "LOG_BITMASK": 176126}


class FlightLog:
    """Streams :class:`sitl.plant.PlantState` snapshots into a DataFlash log at ``path`` (atomic on close).

    Parameters
    ----------
    path : output ``.bin``.
    params : extra or overriding parameters for the PARM table.
    seed : noise seed; ``noise`` False writes the truth exactly (to the formats' resolution).
    flush_s : seconds of flight buffered between writes.
    live : write the log at ``path`` while flying (:class:`~sitl.flightlog.writer.DataFlashWriter` ``live``), handed
        to the system at least every :data:`LIVE_FLUSH_S` of flight and of wall time, so a killed vehicle leaves
        its log up to then; the default is one complete file renamed into place on close.
    """

    def __init__(self, path: str | os.PathLike, params: dict | None = None, seed: int = 0, noise: bool = True,
                 flush_s: float = 5.0, live: bool = False):
        self.path = os.fspath(path)
        self.live = bool(live)
        self._last_flush_wall = time.monotonic()
        self.params = dict(params or {})
        self.rng = np.random.default_rng(seed)
        self.noise = noise
        self.flush_s = flush_s
        self._w: DataFlashWriter | None = None
        self._rows: list[tuple] = []
        self._last_flush_s = 0.0
        self._mode = None
        self._fuel_used0 = None
        self._gps_slot = -1
        self._vehicle = None

    def open(self, tank_l: float, batt_capacity_ah: float, time_us: int = 1000) -> "FlightLog":
        self._w = DataFlashWriter(self.path, live=self.live).open()
        w = self._w
        w.message("ArduCopter V4.6.2 (hybrid-uav sitl)", time_us)
        w.message("Frame: HEXA/X", time_us + 1)
        w.write("VER", time_us + 2, 3, 0, 4, 6, 2, 255, 0, "hybrid-uav sitl", 0, 0, 0)
        w.write("ORGN", time_us + 3, 0, HOME_LAT_DEG, HOME_LON_DEG, HOME_ALT_M)
        p = default_params(tank_l, batt_capacity_ah)
        defaults = dict(p)
        for k, spec in PARAMS.items():
            defaults[k] = float(spec.default)
            p.setdefault(k, float(spec.default))
        p.update(self.params)
        self.params = p
        self._defaults = defaults
        for k, v in sorted(p.items()):
            w.param(k, float(v), defaults.get(k), time_us=time_us + 4)
        return self

    def param(self, time_s: float, name: str, value: float) -> None:
        """A PARM record for a parameter set in flight (ArduPilot logs each change)."""
        self.params[name] = float(value)
        self._w.param(name, float(value), self._defaults.get(name), time_us=int(time_s * 1e6))

    def mode(self, time_s: float, mode_num: int, reason: int | None = None, again: bool = False) -> None:
        """A MODE record when the flight mode changes (``again``: also when it does not, as on arming); ``reason``
        defaults to ModeReason "initialised" for the log's first and "GCS command" after."""
        if mode_num != self._mode or again:
            if reason is None:
                reason = MODE_REASON_INITIALISED if self._mode is None else MODE_REASON_GCS
            self._mode = mode_num
            self._w.write("MODE", int(time_s * 1e6), mode_num, mode_num, reason)

    def event(self, time_s: float, event_id: int) -> None:
        """An EV record (``event_id`` a LogEvent of AP_Logger.h)."""
        self._w.write("EV", int(time_s * 1e6), int(event_id))

    def arm(self, time_s: float, armed: bool, forced: bool = False, method: int = 1) -> None:
        """An ARM record: ArmChecks is ARMING_CHECK (1, all) on arming and 0 on disarming, as 4.7 logs it;
        ``method`` is AP_Arming::Method (1 MAVLink, 13 landed)."""
        checks = int(self.params.get("ARMING_CHECK", 1)) if armed else 0
        self._w.write("ARM", int(time_s * 1e6), int(armed), checks, int(forced), int(method))

    def mission_cmds(self, time_s: float, items, seqs=None, home_down_m: float = 0.0) -> None:
        """CMD records for the mission ``items`` (:class:`~infra.mavlink.mission.MissionItem`, seq 0 home): all
        of them, or the ``seqs`` given."""
        wire = wire_items(items, HOME, home_down_m)
        us = int(time_s * 1e6)
        for k in (range(len(wire)) if seqs is None else seqs):
            if not 0 <= k < len(wire):
                continue
            it = wire[k]
            self._w.write("CMD", us, len(items), k, it.command, it.param1, it.param2, it.param3, it.param4, it.x,
                          it.y, it.z, _FRAME_AS_STORED.get(it.frame, it.frame))

    def message(self, time_s: float, text: str) -> None:
        self._w.message(text[:64], int(time_s * 1e6))

    def record(self, s, des_roll_rad: float = math.nan, des_pitch_rad: float = math.nan,
               des_alt_m: float = math.nan, des_yaw_rad: float = math.nan) -> None:
        """Buffer one control period's records from plant state ``s``."""
        self._rows.append((s.time_s, *s.pos_ned_m, *s.vel_ned_m_s, s.roll_rad, s.pitch_rad, s.yaw_rad, s.thrust_n,
                           s.mass_kg, s.batt_voltage_v, s.batt_current_a, s.batt_consumed_ah, s.soc, s.bus_voltage_v,
                           s.gen_current_a, s.gen_power_w, s.engine_rpm, s.throttle_pct, s.fuel_flow_l_h,
                           s.fuel_used_l, s.batt_power_w, des_roll_rad, des_pitch_rad, des_alt_m, des_yaw_rad))
        if s.time_s - self._last_flush_s >= (min(self.flush_s, LIVE_FLUSH_S) if self.live else self.flush_s):
            self._flush()
            self._last_flush_s = s.time_s
        elif self.live and time.monotonic() - self._last_flush_wall >= LIVE_FLUSH_S:
            self._flush()  # a slow run (lockstep waiting on its companion) is on disk once a wall second too

    def attach(self, vehicle) -> "FlightLog":
        """Log every control period of ``vehicle`` (a :class:`sitl.vehicle.Vehicle`): its mode and plant state, and
        what its ``journal`` says (arming, events, mission commands, parameters set)."""
        self._vehicle = vehicle
        self.mode(vehicle.time_s, vehicle.mode_number)  # the mode the vehicle starts in, ModeReason "initialised"
        for k, v in vehicle.params.items():  # a parameter the table at open() did not have
            if k not in self.params:
                self.param(vehicle.time_s, k, v)
        if len(vehicle.ms.mission) > 1:
            self.mission_cmds(vehicle.time_s, vehicle.ms.mission, home_down_m=float(vehicle.ms.home_ned_m[2]))

        def on_step(v):
            self.drain(v)
            self.mode(v.time_s, v.mode_number)
            cmd = v.last_command
            self.record(v.state, des_yaw_rad=float(cmd.yaw_rad) if cmd is not None else math.nan)

        vehicle.on_step.append(on_step)
        return self

    def drain(self, vehicle) -> None:
        """Write what ``vehicle.journal`` holds (entries ``(time_s, kind, ...)``) and empty it."""
        if not vehicle.journal:
            return
        self._flush()  # the states before these records first, so the file stays in time order
        home_down = float(vehicle.ms.home_ned_m[2])
        for t, kind, *a in vehicle.journal:
            if kind == "arm":
                self.arm(t, a[0], a[1], a[2])
                if a[0]:
                    self.mode(t, a[3], again=True)  # AP_Arming_Copter::arm logs the mode again
            elif kind == "event":
                self.event(t, a[0])
            elif kind == "mode":
                self.mode(t, a[0])
            elif kind == "cmd":
                self.mission_cmds(t, vehicle.ms.mission, [a[0]], home_down)
            elif kind == "mission" and len(vehicle.ms.mission) > 1:
                self.mission_cmds(t, vehicle.ms.mission, home_down_m=home_down)
            elif kind == "param":
                self.param(t, a[0], a[1])
        vehicle.journal.clear()

    def _n(self, scale: float, n: int) -> np.ndarray:
        return self.rng.normal(0.0, scale, n) if self.noise and scale > 0 else np.zeros(n)

    def _flush(self) -> None:
        if not self._rows:
            return
        a = np.array(self._rows, dtype=np.float64)
        self._rows = []
        (t, pn, pe, pd, vn, ve, vd, roll, pitch, yaw, thrust, mass, bv, bi, bah, soc, busv, gi, gp, rpm, thr, flow,
         used, bp, droll, dpitch, dalt, dyaw) = a.T
        n = t.size
        us = np.round(t * 1e6).astype(np.int64)
        nz = NOISE
        deg = 180.0 / math.pi
        r_deg = roll * deg + self._n(nz["att_deg"], n)
        p_deg = pitch * deg + self._n(nz["att_deg"], n)
        y_deg = np.mod(yaw * deg + self._n(nz["att_deg"], n), 360.0)
        dr = np.where(np.isfinite(droll), droll * deg, r_deg)
        dy = np.where(np.isfinite(dyaw), np.mod(dyaw * deg, 360.0), y_deg)
        dp = np.where(np.isfinite(dpitch), dpitch * deg, p_deg)
        batches = [("ATT", {"TimeUS": us, "DesRoll": dr, "Roll": r_deg, "DesPitch": dp, "Pitch": p_deg,
                            "DesYaw": dy, "Yaw": y_deg, "AEKF": 3})]
        for core, bias in ((0, 0.0), (1, 0.05)):
            batches.append(("XKF1", {
                "TimeUS": us + 1 + core, "C": core, "Roll": r_deg, "Pitch": p_deg, "Yaw": y_deg,
                "VN": vn + self._n(nz["vel_m_s"], n), "VE": ve + self._n(nz["vel_m_s"], n),
                "VD": vd + self._n(nz["vel_m_s"], n), "dPD": vd, "PN": pn + bias + self._n(nz["pos_m"], n),
                "PE": pe + bias + self._n(nz["pos_m"], n), "PD": pd + self._n(nz["pos_m"], n),
                "GX": 0.0, "GY": 0.0, "GZ": 0.0, "OH": 0.0}))
        lat = HOME_LAT_DEG + np.degrees(pn / EARTH_RADIUS_M)
        lon = HOME_LON_DEG + np.degrees(pe / (EARTH_RADIUS_M * math.cos(math.radians(HOME_LAT_DEG))))
        batches.append(("POS", {"TimeUS": us + 3, "Lat": lat, "Lng": lon, "Alt": HOME_ALT_M - pd,
                                "RelHomeAlt": -pd, "RelOriginAlt": -pd}))
        slot = us // GPS_PERIOD_US
        first = np.flatnonzero(np.diff(np.concatenate([[self._gps_slot], slot])) > 0)  # first row of each 0.2 s
        if first.size:
            self._gps_slot = int(slot[-1])
            g = first
            gwk, gms = gps_week_ms(t[g])
            # Status 6 and 10 satellites at HDop 1.21 are what ArduCopter's SITL GPS reports (tests/data/ardupilot)
            batches.append(("GPS", {"TimeUS": us[g] + 11, "I": 0, "Status": 6, "GMS": gms, "GWk": gwk, "NSats": 10,
                                    "HDop": 1.21, "Lat": lat[g], "Lng": lon[g], "Alt": HOME_ALT_M - pd[g],
                                    "Spd": np.hypot(vn[g], ve[g]),
                                    "GCrs": np.mod(np.degrees(np.arctan2(ve[g], vn[g])), 360.0), "VZ": vd[g],
                                    "Yaw": 0.0, "U": 1}))
        thr_out = np.clip(thr / 100.0, 0.0, 1.0)
        batches.append(("CTUN", {"TimeUS": us + 4, "ThI": thr_out, "ABst": 0.0, "ThO": thr_out, "ThH": 0.5,
                                 "DAlt": np.where(np.isfinite(dalt), dalt, -pd), "Alt": -pd, "BAlt": -pd,
                                 "DSAlt": 0.0, "SAlt": 0.0, "TAlt": -pd, "DCRt": np.round(-vd * 100),
                                 "CRt": np.round(-vd * 100)}))
        pwm = np.round(1100 + 800 * np.clip(thrust / (mass * 9.80665 * 2.0), 0.0, 1.0))
        rc = {"TimeUS": us + 5}
        for k in range(1, 15):
            rc[f"C{k}"] = pwm if k <= 6 else 0
        batches.append(("RCOU", rc))
        volt = bv + self._n(nz["volt_v"], n)
        curr = bi + self._n(nz["curr_a"], n)
        batches.append(("BAT", {"TimeUS": us + 6, "Inst": 0, "Volt": volt, "VoltR": volt, "Curr": curr,
                                "CurrTot": bah * 1000.0, "EnrgTot": 0.0, "Temp": 35.0, "Res": 0.05,
                                "RemPct": np.clip(np.round(soc * 100), 0, 100), "H": 1, "SH": 100}))
        gv = busv + self._n(nz["volt_v"], n)
        gc = gi + self._n(nz["curr_a"], n)
        batches.append(("BAT", {"TimeUS": us + 7, "Inst": 1, "Volt": gv, "VoltR": gv, "Curr": gc,
                                "CurrTot": 0.0, "EnrgTot": 0.0, "Temp": 60.0, "Res": 0.06, "RemPct": 0, "H": 1,
                                "SH": 100}))
        fl = flow * (1.0 + self._n(nz["flow_frac"], n))
        batches.append(("BAT", {"TimeUS": us + 8, "Inst": 2, "Volt": 1.0, "VoltR": 1.0, "Curr": fl,
                                "CurrTot": used * 1000.0, "EnrgTot": used * 1000.0, "Temp": 25.0, "Res": 0.0,
                                "RemPct": 0, "H": 1, "SH": 100}))
        batches.append(("LOEG", {"TimeUS": us + 9, "I": 0, "VB": gv, "CB": curr, "CG": gc, "Th": thr, "EB": 12.0,
                                 "RPM": rpm, "PW": 2.0, "FF": fl, "FC": used, "EP": 101.3, "EMT": 30.0,
                                 "CHT": 150.0, "TPS": thr}))
        batches.append(("EFI", {"TimeUS": us + 10, "LP": np.clip(np.round(thr), 0, 100), "Rpm": np.round(rpm),
                                "SDT": 1.0, "ATM": 101.3, "IMP": 80.0, "IMT": 303.15, "ECT": 363.15, "OilP": 0.0,
                                "OilT": 0.0, "FP": 300.0, "FCR": fl / 0.06, "CFV": used * 1000.0,
                                "TPS": np.clip(np.round(thr), 0, 100), "IDX": 0}))
        self._w.write_records_interleaved(batches)
        if self.live:
            self._w.flush()
            self._last_flush_wall = time.monotonic()

    def close(self) -> None:
        if self._w is not None:
            self._flush()
            self._w.close()
            self._w = None

    def abort(self) -> None:
        if self._w is not None:
            self._w.abort()
            self._w = None


def write_log(path, states, modes=None, params=None, seed: int = 0, noise: bool = True) -> None:
    """Write a whole flight at once: ``states`` a sequence of PlantState, ``modes`` an optional parallel sequence
    of ArduCopter mode numbers."""
    states = list(states)
    if not states:
        raise ValueError("no states to log")
    s0 = states[0]
    cap_ah = (params or {}).get("BATT_CAPACITY", 5000.0) / 1000.0
    log = FlightLog(path, params=params, seed=seed, noise=noise).open(s0.fuel_capacity_l, cap_ah)
    try:
        for k, s in enumerate(states):
            if modes is not None:
                log.mode(s.time_s, int(modes[k]))
            log.record(s)
        log.close()
    except BaseException:
        log.abort()
        raise
