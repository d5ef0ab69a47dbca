"""The ground station the conformance checks speak through: a pymavlink client on ``udpin:127.0.0.1:PORT`` that
heartbeats as a GCS (ArduCopter sends STATUSTEXT only to links that heartbeat), keeps the vehicle's simulated time
from the ``time_boot_ms`` of what it receives, and bounds every wait twice: in simulated seconds (what the check
means) and in wall seconds (so a stalled vehicle fails the check instead of hanging the suite).
"""

from __future__ import annotations

import math
import os
import time

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

MAV = mavutil.mavlink
GCS_SYSID, GCS_COMPID = 255, 190
HEARTBEAT_WALL_S = 0.5      # how often the client heartbeats (wall seconds)

# ArduCopter's custom_mode numbers (ArduCopter/mode.h); a client that speaks to "an ArduCopter" uses these.
MODES = {"STABILIZE": 0, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "LOITER": 5, "RTL": 6, "LAND": 9,
         "POSHOLD": 16, "BRAKE": 17}


class Timeout(AssertionError):
    """A bounded wait ran out; the message says what was waited for."""


class Client:
    """One pymavlink ground-station link to system 1. ``speedup`` sets the wall bound of the simulated waits."""

    def __init__(self, port: int, speedup: float):
        self.port = port
        self.speedup = speedup
        # mavutil's default dialect ("all", which holds ardupilotmega): a dialect= here would be set_dialect for
        # the whole process, and later tests reading logs with mavutil would decode with it
        self.m = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=GCS_SYSID,
                                            source_component=GCS_COMPID)
        self.sim_s = 0.0                  # the vehicle's latest time_boot_ms, s
        self.last: dict[str, object] = {}  # latest message of each type from the autopilot
        self.texts: list[str] = []        # every STATUSTEXT, in order
        self.counts: dict[str, int] = {}  # messages received per type from the autopilot (reset by the checks)
        self.battery_ids: set[int] = set()
        self.battery_volts: dict[int, list[float]] = {}   # BATTERY_STATUS id: total voltages seen, V
        self._last_hb = 0.0
        self.on_message = None            # a callable seeing every message of the autopilot (a check's recorder)

    def close(self) -> None:
        self.m.close()

    # ---------------------------------------------------------------------------------------- receiving
    def heartbeat(self) -> None:
        now = time.monotonic()
        if now - self._last_hb >= HEARTBEAT_WALL_S:
            self.m.mav.heartbeat_send(MAV.MAV_TYPE_GCS, MAV.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            self._last_hb = now

    def recv(self, wall_s: float = 0.05):
        """One message from system 1 (or None after ``wall_s``), heartbeating on the way; updates the state."""
        self.heartbeat()
        m = self.m.recv_match(blocking=True, timeout=wall_s)
        if m is None or m.get_srcSystem() != 1:
            return None
        t = m.get_type()
        if t == "BAD_DATA":
            return None
        if t == "HEARTBEAT" and m.get_srcComponent() != 1:
            return m          # another component of the vehicle (e.g. a generator), not the autopilot
        tb = getattr(m, "time_boot_ms", None)
        if tb is not None:
            self.sim_s = max(self.sim_s, tb / 1000.0)
        self.last[t] = m
        self.counts[t] = self.counts.get(t, 0) + 1
        if self.on_message is not None:
            self.on_message(m)
        if t == "STATUSTEXT":
            self.texts.append(m.text)
        elif t == "BATTERY_STATUS":
            self.battery_ids.add(m.id)
            cells = [v for v in m.voltages if v != 65535]   # 65535: a cell not reported
            self.battery_volts.setdefault(m.id, []).append(sum(cells) / 1000.0)
        return m

    def drain(self, wall_s: float = 0.3) -> None:
        """Read what is queued (old acks, old positions) so a check sees replies to what it sends next."""
        end = time.monotonic() + wall_s
        while time.monotonic() < end:
            if self.recv(0.01) is None and time.monotonic() > end - wall_s / 2:
                break

    def wall_bound(self, sim_s: float) -> float:
        """Wall seconds allowed for ``sim_s`` simulated seconds: 3x the nominal pace plus 10 s for a loaded
        2-core machine (the firmware falls behind its --speedup when the other engineers' jobs run)."""
        return 3.0 * sim_s / self.speedup + 10.0

    def wait(self, cond, sim_s: float, what: str, wall_s: float | None = None):
        """Receive until ``cond(msg)`` holds for a message (returned); Timeout after ``sim_s`` simulated seconds
        or the wall bound, whichever comes first."""
        t0 = self.sim_s or None      # None: the vehicle's clock not seen yet (it may read 50 s when it is)
        end = time.monotonic() + (wall_s if wall_s is not None else self.wall_bound(sim_s))
        while True:
            m = self.recv(0.05)
            if m is not None and cond(m):
                return m
            if t0 is None:
                t0 = self.sim_s or None
            if (t0 is not None and self.sim_s - t0 > sim_s) or time.monotonic() > end:
                t0 = t0 or self.sim_s
                raise Timeout(f"timed out after {self.sim_s - t0:.1f} simulated s waiting for {what}")

    def wait_msg(self, mtype: str, sim_s: float = 5.0, cond=lambda m: True, what: str | None = None):
        return self.wait(lambda m: m.get_type() == mtype and cond(m), sim_s, what or mtype)

    def sleep(self, sim_s: float) -> None:
        """Let ``sim_s`` simulated seconds pass (receiving and heartbeating meanwhile)."""
        t0 = self.sim_s or None
        end = time.monotonic() + self.wall_bound(sim_s)
        while t0 is None or self.sim_s - t0 < sim_s:
            self.recv(0.05)
            if t0 is None:
                t0 = self.sim_s or None
            if time.monotonic() > end:
                raise Timeout(f"the vehicle's clock stalled ({self.sim_s - (t0 or self.sim_s):.1f} of {sim_s} "
                              "simulated s)")

    def listen(self, sim_s: float) -> dict[str, int]:
        """Count what arrives during ``sim_s`` simulated seconds, by type."""
        self.counts = {}
        self.sleep(sim_s)
        return dict(self.counts)

    # ---------------------------------------------------------------------------------------- sending
    def command(self, cmd: int, *params: float, sim_s: float = 3.0):
        """COMMAND_LONG to 1/1; returns its COMMAND_ACK (Timeout if none)."""
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        self.drain(0.05)
        self.m.mav.command_long_send(1, 1, cmd, 0, *p)
        return self.wait_msg("COMMAND_ACK", sim_s, lambda a: a.command == cmd, f"COMMAND_ACK of command {cmd}")

    def command_int(self, cmd: int, frame: int, params4, x: int, y: int, z: float, sim_s: float = 3.0):
        p = [float(v) for v in params4] + [0.0] * (4 - len(params4))
        self.drain(0.05)
        self.m.mav.command_int_send(1, 1, frame, cmd, 0, 0, *p, x, y, z)
        return self.wait_msg("COMMAND_ACK", sim_s, lambda a: a.command == cmd, f"COMMAND_ACK of command {cmd}")

    def interval(self, msg_id: int, hz: float):
        us = -1 if hz < 0 else (0 if hz == 0 else 1e6 / hz)
        return self.command(MAV.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, us)

    def set_mode(self, name: str, sim_s: float = 3.0) -> int:
        """MAV_CMD_DO_SET_MODE with ArduCopter's custom mode number; the ack's result."""
        return self.command(MAV.MAV_CMD_DO_SET_MODE, MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MODES[name],
                            sim_s=sim_s).result

    def mode(self) -> int | None:
        hb = self.last.get("HEARTBEAT")
        return None if hb is None else hb.custom_mode

    def armed(self) -> bool:
        hb = self.last.get("HEARTBEAT")
        return bool(hb is not None and hb.base_mode & MAV.MAV_MODE_FLAG_SAFETY_ARMED)

    def wait_mode(self, name: str, sim_s: float = 3.0):
        return self.wait_msg("HEARTBEAT", sim_s, lambda h: h.custom_mode == MODES[name], f"mode {name}")

    # ---------------------------------------------------------------------------------------- position
    def position(self):
        """(north m, east m, up m above home, ground speed m/s) from the latest GLOBAL_POSITION_INT, flat-earth
        about the vehicle's HOME_POSITION (or the first fix)."""
        gp = self.last["GLOBAL_POSITION_INT"]
        lat0, lon0 = self.home()
        n = math.radians(gp.lat / 1e7 - lat0) * 6378137.0
        e = math.radians(gp.lon / 1e7 - lon0) * 6378137.0 * math.cos(math.radians(lat0))
        return n, e, gp.relative_alt / 1000.0, math.hypot(gp.vx, gp.vy) / 100.0

    def home(self) -> tuple[float, float]:
        h = self.last.get("HOME_POSITION")
        if h is None:
            self.command(MAV.MAV_CMD_REQUEST_MESSAGE, MAV.MAVLINK_MSG_ID_HOME_POSITION)
            h = self.wait_msg("HOME_POSITION", 3.0)
        return h.latitude / 1e7, h.longitude / 1e7

    def distance_to(self, lat_deg: float, lon_deg: float) -> float:
        """Horizontal distance, m, from the latest GLOBAL_POSITION_INT to a point (flat earth: checks are < 1 km)."""
        gp = self.last["GLOBAL_POSITION_INT"]
        lat = gp.lat / 1e7
        dn = math.radians(lat_deg - lat) * 6378137.0
        de = math.radians(lon_deg - gp.lon / 1e7) * 6378137.0 * math.cos(math.radians(lat))
        return math.hypot(dn, de)

    def params(self, sim_s: float = 30.0) -> dict[str, tuple]:
        """The whole parameter list (PARAM_REQUEST_LIST), re-asking missing indexes by PARAM_REQUEST_READ as a GCS
        does (up to 3 rounds, after 1 wall s of quiet each): {name: (value, type, index, count)}."""
        got: dict[int, object] = {}
        count = None
        self.drain(0.05)
        self.m.mav.param_request_list_send(1, 1)
        quiet = time.monotonic()
        end = time.monotonic() + self.wall_bound(sim_s)
        rounds = 0
        while time.monotonic() < end:
            m = self.recv(0.05)
            if m is not None and m.get_type() == "PARAM_VALUE":
                count = m.param_count
                if 0 <= m.param_index < 65535:
                    got[m.param_index] = m
                quiet = time.monotonic()
            if count is not None and len(got) >= count:
                break
            if time.monotonic() - quiet > 1.0:
                if rounds == 3:
                    break
                for i in range(count or 0):
                    if i not in got:
                        self.m.mav.param_request_read_send(1, 1, b"", i)
                rounds, quiet = rounds + 1, time.monotonic()
        return {m.param_id: (m.param_value, m.param_type, m.param_index, m.param_count) for m in got.values()}

    def param(self, name: str, sim_s: float = 3.0):
        """PARAM_REQUEST_READ by name: the PARAM_VALUE (Timeout if none)."""
        self.drain(0.05)
        self.m.mav.param_request_read_send(1, 1, name.encode(), -1)
        return self.wait_msg("PARAM_VALUE", sim_s, lambda p: p.param_id == name, f"PARAM_VALUE {name}")
