"""Live (or saved) Rerun dashboard of a flight: trajectory in 3-D, energy, dispatch and timing time series.

The control loop calls :class:`Dashboard` once per step (:meth:`Dashboard.log_step`) or in bulk
(:meth:`Dashboard.log_columns`, one ``send_columns`` per channel); ``logtools view`` replays a dataset through the
same class, so a flight log and a SITL run look the same.

Entity paths
------------
``/<group>/<label>/<run>``: the label is the plant state label of :data:`sitl.model.state.PLANT` where the quantity
is a plant state (``pn_m pe_m pd_m``, ``vn_m_s ve_m_s vd_m_s``, ``roll_rad pitch_rad yaw_rad``, ``soc``) and the
sample key otherwise (it already is a label: name plus unit suffix). The run (``policy``, ``baseline``, ...) is the
last path part, so runs overlay in the same panels (``/power/gen_power_w/policy`` beside
``/power/gen_power_w/baseline``). :data:`CHANNELS` is the whole table; :func:`entity_path` builds a path.

3-D frame
---------
Positions arrive in NED (north, east, down, metres). The 3-D view shows them in ENU, a right-handed z-up frame:
``x = east, y = north, z = up = -down`` (:func:`ned_to_enu`). ``/world`` carries ``ViewCoordinates.RIGHT_HAND_Z_UP``.
``/world/reference`` is the mission reference path (static), ``/world/trajectory/<run>`` one point per step (the view
shows the whole history up to the time cursor, a trail), ``/world/track/<run>`` the flown path as one static line,
written on :meth:`Dashboard.close`.

Modes
-----
``"save"``: ``target`` is an ``.rrd`` path, written as the data comes (like a flight log: a killed process leaves
its recording up to the last fraction of a second), closed with its footer and fsync'ed by :meth:`~Dashboard.close`. ``"connect"``: ``target`` is a
``rerun+http://HOST:PORT/proxy`` URL of a running viewer or ``rerun --serve-web`` server. ``"spawn"``: starts the
native viewer listening on 127.0.0.1 only (a free port) and streams to it, if a display is present (``DISPLAY`` or
``WAYLAND_DISPLAY``); without a display it falls back to ``"save"``: to ``target`` if one is given (an ``.rrd``
path), else to ``<app_id>-<YYYYmmdd-HHMMSS>.rrd`` in the current folder, and says so on stderr
(:attr:`Dashboard.path` is the file). ``None``: every method is a no-op (no rerun import).

Time is the ``flight_time`` timeline (a duration, seconds). Non-finite values are not logged (a missing key, a NaN
sample or a NaN row of a column are all "no data").
"""

from __future__ import annotations

import math
import os
import re
import socket
import subprocess
import sys
import time

import numpy as np

from infra.files import sync_folder_of, sync_path
from sitl.model.state import PLANT

TIMELINE = "flight_time"
RUNS = ("policy", "baseline")
DEFAULT_CONNECT_URL = "rerun+http://127.0.0.1:9876/proxy"

_POS_KEYS = ("pos_n_m", "pos_e_m", "pos_d_m")
_REF_KEYS = ("ref_n_m", "ref_e_m", "ref_d_m")
_VEL_KEYS = ("vn_m_s", "ve_m_s", "vd_m_s")
_ATT_KEYS = ("roll_rad", "pitch_rad", "yaw_rad")

#: sample key -> (group, label): the entity path is ``/<group>/<label>/<run>``.
CHANNELS: dict[str, tuple[str, str]] = {
    **{k: ("position", lab) for k, lab in zip(_POS_KEYS, PLANT.LABELS[PLANT.pos])},
    **{k: ("position", k) for k in _REF_KEYS},
    "track_error_m": ("tracking", "track_error_m"),  # |pos - ref|, computed when both are logged
    **{k: ("velocity", lab) for k, lab in zip(_VEL_KEYS, PLANT.LABELS[PLANT.vel])},
    **{k: ("attitude", lab) for k, lab in zip(_ATT_KEYS, PLANT.LABELS[PLANT.att])},
    "gen_power_w": ("power", "gen_power_w"),
    "batt_power_w": ("power", "batt_power_w"),
    "load_power_w": ("power", "load_power_w"),
    "batt_setpoint_w": ("dispatch", "batt_setpoint_w"),
    "bus_voltage_v": ("voltage", "bus_voltage_v"),
    "batt_voltage_v": ("voltage", "batt_voltage_v"),
    "gen_voltage_v": ("voltage", "gen_voltage_v"),
    "batt_current_a": ("current", "batt_current_a"),
    "gen_current_a": ("current", "gen_current_a"),
    "soc": ("battery", PLANT.LABELS[PLANT.soc]),
    "fuel_l": ("fuel", "fuel_l"),
    "fuel_used_l": ("fuel", "fuel_used_l"),
    "fuel_frac": ("fuel_frac", "fuel_frac"),
    "fuel_flow_l_h": ("fuel_flow", "fuel_flow_l_h"),
    "engine_rpm": ("engine", "engine_rpm"),
    "fx_n": ("force", "fx_n"),
    "fy_n": ("force", "fy_n"),
    "loop_latency_ms": ("timing", "loop_latency_ms"),
}

#: the sample keys of the control loop (DESIGN: companion run); the others of CHANNELS come from datasets.
SAMPLE_KEYS = (*_POS_KEYS, *_REF_KEYS, *_VEL_KEYS, "gen_power_w", "batt_power_w", "load_power_w", "bus_voltage_v",
               "soc", "fuel_l", "engine_rpm", "batt_setpoint_w", "loop_latency_ms")

#: line colour per sample key (sRGB); the baseline run is drawn in a paler shade of the same hue.
_COLORS: dict[str, tuple[int, int, int]] = {
    "pos_n_m": (230, 60, 60), "pos_e_m": (80, 190, 80), "pos_d_m": (70, 140, 230),
    "ref_n_m": (255, 170, 170), "ref_e_m": (170, 235, 170), "ref_d_m": (170, 200, 255),
    "track_error_m": (255, 200, 0),
    "vn_m_s": (230, 60, 60), "ve_m_s": (80, 190, 80), "vd_m_s": (70, 140, 230),
    "roll_rad": (230, 60, 60), "pitch_rad": (80, 190, 80), "yaw_rad": (70, 140, 230),
    "gen_power_w": (255, 127, 0), "batt_power_w": (170, 90, 230), "load_power_w": (20, 160, 160),
    "batt_setpoint_w": (0, 200, 255),
    "bus_voltage_v": (240, 210, 40), "batt_voltage_v": (170, 90, 230), "gen_voltage_v": (255, 127, 0),
    "batt_current_a": (170, 90, 230), "gen_current_a": (255, 127, 0),
    "soc": (60, 210, 110), "fuel_l": (210, 140, 50), "fuel_used_l": (150, 100, 40), "fuel_frac": (210, 140, 50),
    "fuel_flow_l_h": (210, 140, 50), "engine_rpm": (240, 80, 80), "fx_n": (230, 60, 60), "fy_n": (80, 190, 80),
    "loop_latency_ms": (150, 150, 255),
}
_TRAJ_COLORS = {"policy": (255, 150, 0), "baseline": (0, 190, 255)}
_REF_COLOR = (128, 128, 128)  # mid grey: visible on the dark and the light theme
_OTHER_GROUP = "other"

_RUN_RE = re.compile(r"^[A-Za-z0-9_-]+$")


class DashboardError(ValueError):
    """A bad mode, target or run name (the CLI turns it into one line on stderr and exit 2)."""


def entity_path(key: str, run: str = "policy") -> str:
    """``/<group>/<label>/<run>`` of a sample key; an unknown key goes to ``/other/<key>/<run>``."""
    group, label = CHANNELS.get(key, (_OTHER_GROUP, key))
    return f"/{group}/{label}/{run}"


def ned_to_enu(points_ned) -> np.ndarray:
    """(N, 3) north-east-down to east-north-up (right-handed, z up): ``(e, n, -d)``."""
    p = np.asarray(points_ned, dtype=float).reshape(-1, 3)
    return np.column_stack([p[:, 1], p[:, 0], -p[:, 2]])


def _shade(rgb: tuple[int, int, int], run: str) -> tuple[int, int, int]:
    if run == "baseline":  # paler: 45 % of the way to white
        return tuple(int(round(c + 0.45 * (255 - c))) for c in rgb)
    return rgb


def _num(value) -> float | None:
    """A finite float, or None for a missing, non-numeric or non-finite value."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def _has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def build_blueprint(compare: bool = False):
    """The flight-test layout.

    Left third: the 3-D trajectory with the mission reference (ENU, z up; trail up to the time cursor) above a tab
    group (position vs reference, tracking error, attitude, currents, fuel flow, fuel fraction, force, other).
    Right: a 2-column grid of time series: velocity; generator/battery/load power; dispatch (battery setpoint vs
    battery power); bus voltage; SOC; fuel; engine rpm; loop latency. With ``compare`` the titles say so; the runs
    overlay in every panel either way (each panel shows ``$origin/**``, i.e. all runs).
    """
    import rerun.blueprint as rrb

    vs = " — policy vs baseline" if compare else ""
    trail = rrb.VisibleTimeRange(TIMELINE, start=rrb.TimeRangeBoundary.infinite(),
                                 end=rrb.TimeRangeBoundary.cursor_relative())

    def ts(name: str, origin: str, *extra: str):
        contents = ["$origin/**", *extra] if extra else "$origin/**"
        return rrb.TimeSeriesView(name=name + vs, origin=origin, contents=contents)

    traj = rrb.Spatial3DView(name="Trajectory & reference (ENU: x east, y north, z up)" + vs, origin="/world",
                             time_ranges=trail)
    details = rrb.Tabs(
        ts("Position vs reference, NED (m)", "/position"),
        ts("Tracking error |p − p_ref| (m)", "/tracking"),
        ts("Attitude (rad)", "/attitude"),
        ts("Currents (A)", "/current"),
        ts("Fuel flow (l/h)", "/fuel_flow"),
        ts("Fuel fraction (0..1)", "/fuel_frac"),
        ts("Horizontal force, NE (N)", "/force"),
        ts("Other channels", "/" + _OTHER_GROUP),
        name="Details",
    )
    grid = rrb.Grid(
        ts("Velocity, NED (m/s)", "/velocity"),
        ts("Power: generator, battery, load (W)", "/power"),
        ts("Dispatch: battery setpoint vs battery power (W)", "/dispatch", "/power/batt_power_w/**"),
        ts("Bus voltage (V)", "/voltage"),
        ts("Battery SOC (0..1)", "/battery"),
        ts("Fuel remaining / used (l)", "/fuel"),
        ts("Engine speed (rpm)", "/engine"),
        ts("Control loop latency (ms)", "/timing"),
        grid_columns=2, name="Energy & control",
    )
    return rrb.Blueprint(
        rrb.Horizontal(rrb.Vertical(traj, details, row_shares=[3, 2]), grid, column_shares=[2, 3]),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed"),
    )


class Dashboard:
    """Rerun dashboard of one recording (one or more runs). See the module docstring for modes and paths."""

    def __init__(self, mode: str | None, target: str | None = None, app_id: str = "hybrid-uav",
                 compare: bool = False, recording_id: str | None = None):
        if mode not in (None, "save", "connect", "spawn"):
            raise DashboardError(f"dashboard mode must be save, connect, spawn or None, got {mode!r}")
        self.mode = mode
        self.compare = compare
        self.path: str | None = None  # the .rrd written (save, or spawn without a display)
        self.url: str | None = None  # the gRPC URL streamed to (connect, spawn)
        self.viewer_pid: int | None = None  # the native viewer spawned (left running on close)
        self._closed = False
        self._styled: set[str] = set()
        self._tracks: dict[str, list[np.ndarray]] = {}
        self.rec = None
        if mode is None:
            return
        if mode == "spawn" and not _has_display():
            fallback = target or os.path.abspath(f"{app_id}-{time.strftime('%Y%m%d-%H%M%S')}.rrd")
            sys.stderr.write(f"dashboard: no display for a viewer; saving to {fallback} (open it with `rerun "
                             f"{fallback}`)\n")
            mode, target = "save", fallback
            self.mode = "save"
        if mode == "save":
            if not target:
                raise DashboardError("dashboard mode save needs an .rrd path")
            out_dir = os.path.dirname(os.path.abspath(target))
            if not os.path.isdir(out_dir):
                raise DashboardError(f"{target}: output folder does not exist")
        if mode == "connect":
            target = target or DEFAULT_CONNECT_URL
            if not target.startswith(("rerun+http://", "rerun+https://", "rerun://")):
                raise DashboardError(f"{target}: not a rerun+http://HOST:PORT/proxy URL")

        import rerun as rr

        self._rr = rr
        self.rec = rr.RecordingStream(app_id, recording_id=recording_id)
        bp = build_blueprint(compare)
        if mode == "save":
            self.path = os.path.abspath(target)
            # at its own name from the start, as a flight log: Rerun's file sink writes each batch (every
            # RERUN_FLUSH_TICK_SECS, 0.2 s by default) as it comes, so a killed process leaves its recording up to
            # then (it reads back with RrdReader.stream, without the footer close() writes)
            self.rec.save(self.path, default_blueprint=bp)
        elif mode == "connect":
            self.url = target
            self.rec.connect_grpc(target, default_blueprint=bp)
        else:  # spawn, with a display
            self.url = self._spawn_viewer()
            self.rec.connect_grpc(self.url, default_blueprint=bp)
        self.rec.log("/world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)

    # -- set-up ----------------------------------------------------------------------------------------------------
    def _spawn_viewer(self, timeout_s: float = 20.0) -> str:
        """The native viewer, its gRPC server on 127.0.0.1 only (``rr.spawn`` would listen on 0.0.0.0)."""
        port = _free_port()
        proc = subprocess.Popen([sys.executable, "-m", "rerun_cli", "--bind", "127.0.0.1", "--port", str(port)],
                                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                start_new_session=True)
        self.viewer_pid = proc.pid
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if proc.poll() is not None:
                raise DashboardError(f"the Rerun viewer exited at start (code {proc.returncode})")
            try:
                with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                    return f"rerun+http://127.0.0.1:{port}/proxy"
            except OSError:
                time.sleep(0.2)
        raise DashboardError(f"the Rerun viewer did not listen on 127.0.0.1:{port} within {timeout_s:.0f} s")

    def _check_run(self, run: str) -> None:
        if not _RUN_RE.match(run):
            raise DashboardError(f"run name must be letters, digits, _ or -, got {run!r}")

    def _style(self, key: str, run: str, path: str) -> None:
        if path in self._styled:
            return
        self._styled.add(path)
        label = path.split("/")[2]
        name = f"{label} [{run}]" if self.compare else label
        color = _shade(_COLORS.get(key, (200, 200, 200)), run)
        self.rec.log(path, self._rr.SeriesLines(colors=[color], names=[name], widths=[1.5]), static=True)

    # -- logging ---------------------------------------------------------------------------------------------------
    def log_reference(self, points_ned) -> None:
        """The mission reference path, (N, 3) NED metres, static (shown for the whole flight)."""
        if self.rec is None:
            return
        rr = self._rr
        p = ned_to_enu(points_ned)
        p = p[np.isfinite(p).all(axis=1)]
        self.rec.log("/world/reference", rr.LineStrips3D([p], colors=[_REF_COLOR], radii=[rr.Radius.ui_points(2.0)],
                                                         labels=["mission reference"]), static=True)

    def log_step(self, t_s: float, sample: dict[str, float], run: str = "policy") -> None:
        """One control step at ``t_s`` s: every key of ``sample`` with a finite value (see :data:`SAMPLE_KEYS`)."""
        if self.rec is None:
            return
        rr = self._rr
        self._check_run(run)
        self.rec.set_time(TIMELINE, duration=float(t_s))
        values = {k: v for k, v in ((k, _num(v)) for k, v in sample.items()) if v is not None}
        for key, v in values.items():
            path = entity_path(key, run)
            self._style(key, run, path)
            self.rec.log(path, rr.Scalars(v))
        if all(k in values for k in _POS_KEYS):
            pos = [values[k] for k in _POS_KEYS]
            enu = ned_to_enu([pos])
            self.rec.log(f"/world/trajectory/{run}", rr.Points3D(enu, colors=[self._traj_color(run)],
                                                                 radii=[rr.Radius.ui_points(2.5)]))
            self._tracks.setdefault(run, []).append(enu)
            if all(k in values for k in _REF_KEYS):
                err = math.dist(pos, [values[k] for k in _REF_KEYS])
                path = entity_path("track_error_m", run)
                self._style("track_error_m", run, path)
                self.rec.log(path, rr.Scalars(err))

    def log_columns(self, t_s, data: dict[str, np.ndarray], run: str = "policy") -> None:
        """Many steps at once: ``data[key]`` holds one value per time in ``t_s`` (one ``send_columns`` per key)."""
        if self.rec is None:
            return
        rr = self._rr
        self._check_run(run)
        t = np.asarray(t_s, dtype=float).ravel()
        cols = {k: np.asarray(v, dtype=float).ravel() for k, v in data.items()}
        for k, v in cols.items():
            if v.shape != t.shape:
                raise DashboardError(f"column {k} has {v.size} values for {t.size} times")
        ok_t = np.isfinite(t)
        for key, v in cols.items():
            ok = ok_t & np.isfinite(v)
            if not ok.any():
                continue
            path = entity_path(key, run)
            self._style(key, run, path)
            self._send(path, t[ok], rr.Scalars.columns(scalars=v[ok]))
        if all(k in cols for k in _POS_KEYS):
            ned = np.column_stack([cols[k] for k in _POS_KEYS])
            ok = ok_t & np.isfinite(ned).all(axis=1)
            if ok.any():
                enu = ned_to_enu(ned[ok])
                color = np.tile(np.array(self._traj_color(run), dtype=np.uint8), (enu.shape[0], 1))
                self._send(f"/world/trajectory/{run}", t[ok], rr.Points3D.columns(positions=enu, colors=color))
                self._tracks.setdefault(run, []).append(enu)
            if all(k in cols for k in _REF_KEYS):
                ref = np.column_stack([cols[k] for k in _REF_KEYS])
                err = np.linalg.norm(ned - ref, axis=1)
                ok = ok_t & np.isfinite(err)
                if ok.any():
                    path = entity_path("track_error_m", run)
                    self._style("track_error_m", run, path)
                    self._send(path, t[ok], rr.Scalars.columns(scalars=err[ok]))

    def _send(self, path: str, t: np.ndarray, columns) -> None:
        rr = self._rr
        self.rec.send_columns(path, indexes=[rr.TimeColumn(TIMELINE, duration=t)], columns=columns)

    def _traj_color(self, run: str) -> tuple[int, int, int]:
        return _TRAJ_COLORS.get(run, (255, 150, 0))

    # -- end -------------------------------------------------------------------------------------------------------
    def close(self) -> None:
        """Write the flown tracks, flush, and (save) close the recording durably (footer, fsync). Idempotent."""
        if self.rec is None or self._closed:
            self._closed = True
            return
        self._closed = True
        rr = self._rr
        for run, parts in self._tracks.items():
            track = np.concatenate(parts)
            if track.shape[0] >= 2:
                self.rec.log(f"/world/track/{run}", rr.LineStrips3D([track], colors=[self._traj_color(run)],
                                                                     radii=[rr.Radius.ui_points(1.0)]), static=True)
        self.rec.flush()
        self.rec.disconnect()  # drops the file sink: the footer is written and the file closed
        if self.path is not None and os.path.exists(self.path):
            sync_path(self.path)
            sync_folder_of(self.path)

    def __enter__(self) -> Dashboard:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
