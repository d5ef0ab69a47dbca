"""MAVLink telemetry logs (``.tlog``): what the messages a ground station recorded mean, on the vehicle's boot
clock (a tlog stamps each message with the ground station's wall time).
"""

from __future__ import annotations

import numpy as np

from logtools.channels.ardupilot_fields import battery_param_prefix
from logtools.channels.ardupilot_power import NOT_ELECTRICAL_MONITORS
from logtools.channels.extraction import MAV_TYPE_NAMES, Extraction, unreset_counter
from logtools.channels.position import (Origin, Track, first_fix, project_ned, put_position_and_velocity,
                                        valid_latlon)


_AUTOPILOTS = {3: "ArduPilot", 12: "PX4", 0: "generic"}
_UINT16_MAX = 65535

# MAVLink's FIRMWARE_VERSION_TYPE (common.xml): the low byte of AUTOPILOT_VERSION.flight_sw_version.
_FIRMWARE_TYPES = {0: "dev", 64: "alpha", 128: "beta", 192: "rc", 255: "official"}


def firmware_from_version(flight_sw_version: int, flight_custom_version, vendor: str = "ArduPilot") -> str:
    """The firmware line of an AUTOPILOT_VERSION message, e.g. 'ArduPilot V3.10.0-dev (f2b4e06)'.

    ``flight_sw_version`` packs major, minor and patch into its three high bytes and the release type into the low
    one (ArduPilot's GCS_MAVLINK::send_autopilot_version; the type is MAVLink's FIRMWARE_VERSION_TYPE). ArduPilot
    copies the first 8 characters of its git hash into ``flight_custom_version``, NUL-padded text. PX4 puts binary
    there instead (``src/modules/mavlink/mavlink_main.cpp``): the little-endian image of its binary git hash with the
    low 3 bytes replaced by its vendor version, so bytes 3..7 read backwards are the hash's first 10 hex digits.
    """
    v = int(flight_sw_version)
    major, minor, patch, kind = (v >> 24) & 0xFF, (v >> 16) & 0xFF, (v >> 8) & 0xFF, v & 0xFF
    kind_name = _FIRMWARE_TYPES.get(kind, f"type {kind}")
    text = f"{vendor} V{major}.{minor}.{patch}" + ("" if kind_name == "official" else f"-{kind_name}")
    raw = bytes(int(b) & 0xFF for b in np.asarray(flight_custom_version).reshape(-1))
    if vendor == "PX4":
        githash = raw[3:8][::-1].hex() if any(raw[3:8]) else ""
    else:
        chars = raw.split(b"\0", 1)[0]
        printable = all(0x21 <= c < 0x7F for c in chars)
        githash = chars.decode("ascii") if printable else raw.hex()
    return text + (f" ({githash})" if githash else "")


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
    vehicle = MAV_TYPE_NAMES.get(mav_type, f"MAV_TYPE {mav_type}") if mav_type is not None else None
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

    t, m = table("AUTOPILOT_VERSION")
    if t is not None:
        i = int(np.flatnonzero(m)[-1])  # the last one the vehicle sent
        ex.firmware = firmware_from_version(t.columns["flight_sw_version"][i], t.columns["flight_custom_version"][i],
                                            vendor if vendor != "unknown" else "autopilot")

    params = {}
    t, m = table("PARAM_VALUE")
    if t is not None:
        for pid, val in zip(t.columns["param_id"][m], t.columns["param_value"][m]):
            params[str(pid)] = float(val)
    ex.params = params

    _position(ex, table, boot_time)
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
            if mt is not None and int(mt) in NOT_ELECTRICAL_MONITORS:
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


def _position(ex: Extraction, table, boot_time) -> None:
    """x/y/z and vx/vy/vz: LOCAL_POSITION_NED where the tlog has it, else GLOBAL_POSITION_INT projected into the
    EKF's frame (:mod:`~logtools.channels.position`) about GPS_GLOBAL_ORIGIN, else HOME_POSITION, else the first
    valid fix."""
    ekf_pos = ekf_vel = None
    t, m = table("LOCAL_POSITION_NED")
    if t is not None:
        ts = boot_time(t, m)
        c = {f: t.columns[f][m].astype(np.float64) for f in ("x", "y", "z", "vx", "vy", "vz")}
        ekf_pos = Track.of(ts, (c["x"], c["y"], c["z"]), ("LOCAL_POSITION_NED.x", "LOCAL_POSITION_NED.y",
                                                       "LOCAL_POSITION_NED.z"))
        ekf_vel = Track.of(ts, (c["vx"], c["vy"], c["vz"]), ("LOCAL_POSITION_NED.vx", "LOCAL_POSITION_NED.vy",
                                                          "LOCAL_POSITION_NED.vz"))
    geo_pos = geo_vel = None
    t, m = table("GLOBAL_POSITION_INT")
    if t is not None:
        ts = boot_time(t, m)
        lat = t.columns["lat"][m] * 1e-7  # degE7 (common.xml)
        lon = t.columns["lon"][m] * 1e-7
        alt = t.columns["alt"][m] * 1e-3  # mm above mean sea level
        ok = valid_latlon(lat, lon) & np.isfinite(ts)
        origin = _tlog_origin(table) or first_fix(lat, lon, alt, ok, "GLOBAL_POSITION_INT")
        if origin is not None and ok.any():
            n, e, d = project_ned(lat[ok], lon[ok], alt[ok], origin)
            about = "the EKF origin" if origin.is_ekf_origin else origin.source
            down_label = f"GLOBAL_POSITION_INT.alt below {about}"
            if not origin.is_ekf_origin:
                # About home or a first fix, down is minus the height above home: ArduPilot's alt is home's altitude
                # plus relative_alt, and home's altitude is zero until home is set (the swift tlog's alt jumps by
                # 587 m mid-session), while relative_alt runs on.
                d = -t.columns["relative_alt"][m][ok] * 1e-3
                down_label = "minus GLOBAL_POSITION_INT.relative_alt"
            geo_pos = Track.of(ts[ok], (n, e, d), (f"GLOBAL_POSITION_INT.lat projected north of {about}",
                                                f"GLOBAL_POSITION_INT.lon projected east of {about}",
                                                down_label), origin)
        # cm/s, NED (common.xml); only with a position, as a message without one carries no estimate.
        vel = [t.columns[f][m][ok].astype(np.float64) * 0.01 for f in ("vx", "vy", "vz")]
        vel[2] = _vz_down(ex, ts[ok], alt[ok], vel[2])
        geo_vel = Track.of(ts[ok], vel, ("GLOBAL_POSITION_INT.vx", "GLOBAL_POSITION_INT.vy",
                                         "GLOBAL_POSITION_INT.vz"))
    if ekf_pos is None and geo_pos is None:
        ex.warnings.append("no LOCAL_POSITION_NED and no valid GLOBAL_POSITION_INT: no position")
        return
    put_position_and_velocity(ex, ekf_pos, [geo_pos], ekf_vel, [geo_vel])


#: The sign test of GLOBAL_POSITION_INT.vz (:func:`_vz_down`): climbs and descents faster than this (m/s, from the
#: change of ``alt``) are compared, and the sign is decided only from at least this many of them.
VZ_SIGN_MIN_RATE_M_S = 0.3
VZ_SIGN_MIN_SAMPLES = 20


def _vz_down(ex: Extraction, t_s, alt_m, vz) -> np.ndarray:
    """GLOBAL_POSITION_INT.vz as down speed. common.xml says positive down, but ArduPilot sent it positive up for
    years (``velocity_down() * -100`` and ``vel.z``, commented "+ve up", in the vehicles' GCS_Mavlink.cpp of the 3.x
    era), and an old tlog rarely says which firmware wrote it. So the sign is read from the data: where the altitude
    changes faster than :data:`VZ_SIGN_MIN_RATE_M_S`, vz must have the sign of minus its rate. When four in five such
    samples disagree, vz is flipped and the correction recorded; when the data cannot tell, common.xml's sign stays."""
    t_s, alt_m, vz = (np.asarray(a, np.float64) for a in (t_s, alt_m, vz))
    if vz.size < 3:
        return vz
    h = t_s[2:] - t_s[:-2]
    with np.errstate(divide="ignore", invalid="ignore"):
        down = -(alt_m[2:] - alt_m[:-2]) / h
    use = (h > 0.1) & (h < 3.0) & (np.abs(down) > VZ_SIGN_MIN_RATE_M_S) & (vz[1:-1] != 0)
    if use.sum() < VZ_SIGN_MIN_SAMPLES:
        return vz
    agree = float(np.mean(np.sign(vz[1:-1][use]) == np.sign(down[use])))
    if agree < 0.2:
        ex.unit_overrides.append(f"GLOBAL_POSITION_INT.vz: sent positive up by this firmware (its sign disagrees "
                                 f"with the change of alt in {100 * (1 - agree):.0f} % of {int(use.sum())} climbs and "
                                 f"descents), read as positive down")
        return -vz
    return vz


def _tlog_origin(table) -> Origin | None:
    """The EKF origin (GPS_GLOBAL_ORIGIN), else home (HOME_POSITION): the last the vehicle sent, in degrees and m."""
    for name, is_origin in (("GPS_GLOBAL_ORIGIN", True), ("HOME_POSITION", False)):
        t, m = table(name)
        if t is None:
            continue
        rows = np.flatnonzero(m)
        lat = t.columns["latitude"][rows] * 1e-7
        lon = t.columns["longitude"][rows] * 1e-7
        ok = valid_latlon(lat, lon)
        if ok.any():
            i = int(rows[np.flatnonzero(ok)[-1]])
            return Origin(float(t.columns["latitude"][i]) * 1e-7, float(t.columns["longitude"][i]) * 1e-7,
                          float(t.columns["altitude"][i]) * 1e-3, name, is_origin)
    return None
