"""The result every source's extraction fills (:class:`Extraction`: one :class:`Series` per canonical column), and
what more than one source needs to fill it (angle wrapping, counters that reset, MAVLink's vehicle type names).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# MAV_TYPE -> name, for the vehicle line (PX4's MAV_TYPE parameter and a tlog's HEARTBEAT use the same enum).
MAV_TYPE_NAMES = {1: "FIXED_WING", 2: "QUADROTOR", 4: "HELICOPTER", 13: "HEXAROTOR", 14: "OCTOROTOR", 15: "TRICOPTER",
                  19: "VTOL_TAILSITTER_DUOROTOR", 20: "VTOL_TAILSITTER_QUADROTOR", 21: "VTOL_TILTROTOR",
                  22: "VTOL_FIXEDROTOR", 29: "DODECAROTOR"}


@dataclass
class Series:
    """One channel as logged: sample times (s since boot) and values (canonical SI unit).

    ``rule`` tells the resampler how to fill the grid: ``linear`` interpolation, ``hold`` (last value, for counters
    and states) or ``angle`` (linear on the unwrapped angle, wrapped back to (-pi, pi]). ``spans``: for a channel
    merged from more than one source (position and velocity, :mod:`~logtools.channels.position`), which source fed
    which stretch, as ``{"start_s", "end_s", "source"}`` (first and last sample of each run); None for one source.
    """

    time_s: np.ndarray
    values: np.ndarray
    source: str
    rule: str = "linear"
    spans: list[dict] | None = None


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

    def put(self, column: str, time_s, values, source: str, rule: str = "linear",
            spans: list[dict] | None = None) -> None:
        """Record a channel. A channel with no finite value (a message that only ever says "no monitor" in its
        sentinels, a field the firmware leaves NaN) is not recorded: it is no channel of the log, neither for
        ``info`` nor as a source of ``ingest``."""
        t = np.asarray(time_s, np.float64)
        v = np.asarray(values, np.float64)
        ok = np.isfinite(t)
        if not ok.all():  # keep the time array shared between channels of one message where possible
            t, v = t[ok], v[ok]
        if t.size == 0 or not np.isfinite(v).any():
            return
        if np.any(np.diff(t) < 0):
            order = np.argsort(t, kind="stable")
            t, v = t[order], v[order]
        self.series[column] = Series(t, v, source, rule, spans)


def wrap_pi(angle_rad):
    """Wrap angles to (-pi, pi]."""
    a = np.asarray(angle_rad, float)
    return np.pi - np.mod(np.pi - a, 2 * np.pi)


def unreset_counter(values: np.ndarray) -> np.ndarray:
    """A cumulative counter that restarts from zero (e.g. EFI consumed fuel at each engine stop), made monotone."""
    v = np.asarray(values, float)
    if v.size == 0:
        return v
    d = np.diff(v, prepend=v[0])
    d = np.where(d < 0, np.maximum(v, 0.0), d)  # after a reset the new reading is what was burnt since
    return v[0] + np.cumsum(np.where(np.isfinite(d), d, 0.0))
