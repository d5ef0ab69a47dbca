"""Position and velocity from more than one source: geodetic fixes projected into the EKF's local frame, and the
best source chosen per stretch of the flight.

**Sources, best first.** The EKF's local position (DataFlash ``XKF1``/``NKF1``/``EKF1``, tlog
``LOCAL_POSITION_NED``) is what the dataset's ``x_m``/``y_m``/``z_m`` mean (metres north, east and down of the EKF
origin). Where the log has none of it (ArduCopter 3.1 has no EKF; a ground station may record
``LOCAL_POSITION_NED`` only part of the time), a geodetic source fills in: the AHRS position (DataFlash ``POS``,
tlog ``GLOBAL_POSITION_INT``) or the raw fix (DataFlash ``GPS``), projected onto the local frame. Each source is
split into its *runs* (consecutive samples no further apart than :data:`RUN_GAP_INTERVALS` of its median interval,
and never split by less than :data:`RUN_GAP_MIN_S`); a sample of a lower source is kept only outside every run of
the sources above it, and only in a stretch of at least :data:`RUN_GAP_MIN_S` (a stray fix after the EKF's last
sample adds nothing). The result is one series per column, with the runs that fed it (``Series.spans``).

**Projection.** :func:`project_ned` is the flat-earth projection ArduPilot itself uses (``Location::get_distance_NE``
in ``libraries/AP_Common/Location.cpp``): 1e-7 degree of latitude is 0.011131884502145034 m (its
``LOCATION_SCALING_FACTOR``, a sphere of radius 6 378 100 m), a degree of longitude is that times the cosine of the
mean latitude of the two points, and down is the altitude difference. The EKF turns GPS fixes into its local
position with the same arithmetic, and ArduPilot's ``GLOBAL_POSITION_INT`` is that local position turned back into
latitude and longitude, so the projection reproduces the EKF's frame up to the 1e-7 degree (1.1 cm) quantisation of
the message. Against true distances on the WGS-84 ellipsoid the sphere has a scale error of at most 0.7 % north
(meridian radius 6 335 km at the equator to 6 400 km at the poles) and 0.4 % east, i.e. up to 7 m per km of
distance from the origin; the flat-earth approximation itself adds (d / R)^2 relative, under 3 mm at 20 km. That
error is the EKF's own: the projected positions share it, so they agree with the EKF's, not with a survey.

**Reference point and alignment.** The projection is about the EKF origin when the log has it (tlog
``GPS_GLOBAL_ORIGIN``, DataFlash ``ORGN`` of type 0), else about home (tlog ``HOME_POSITION``, DataFlash ``ORGN``
of type 1), else about the first valid fix. About the origin no offset is applied; the offset between the projected
track and the EKF's where both exist is measured and reported (``notes["position_alignment"]``). About home or the
first fix, the projected track is shifted by that measured offset (the median over the samples where both exist),
which puts it in the EKF's frame; with no overlap it stays relative to its reference, and a warning says so.
(A tlog's down about home or a first fix is minus GLOBAL_POSITION_INT.relative_alt, not the altitude difference:
see :mod:`~logtools.channels.mavlink`.)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from infra.mavlink.frames import ne_from_latlon
from logtools.channels.extraction import Extraction

#: A source's run ends where two samples are further apart than this many of its median sampling intervals ...
RUN_GAP_INTERVALS = 3.0
#: ... and never at a hole shorter than this (the resampler bridges it by interpolating the better source).
RUN_GAP_MIN_S = 1.0

_POS_COLUMNS = ("x_m", "y_m", "z_m")
_VEL_COLUMNS = ("vx_m_s", "vy_m_s", "vz_m_s")


@dataclass
class Origin:
    """A reference point of the projection: degrees, metres above mean sea level, and where it came from."""

    lat_deg: float
    lon_deg: float
    alt_m: float
    source: str
    is_ekf_origin: bool


@dataclass
class Track:
    """One source of position or velocity: sample times (s since boot) and the three NED components."""

    time_s: np.ndarray
    ned: tuple[np.ndarray, np.ndarray, np.ndarray]
    labels: tuple[str, str, str]  # the source of each component, for ``sources``
    origin: Origin | None = None  # the projection's reference, None when already in the EKF frame

    @classmethod
    def of(cls, time_s, ned, labels, origin: Origin | None = None) -> "Track | None":
        """A track of the samples with a finite time, in time order; None when none is left."""
        t = np.asarray(time_s, np.float64)
        ned = [np.asarray(c, np.float64) for c in ned]
        ok = np.isfinite(t)
        if not ok.any():
            return None
        order = np.argsort(t[ok], kind="stable")
        return cls(t[ok][order], tuple(c[ok][order] for c in ned), tuple(labels), origin)


def project_ned(lat_deg, lon_deg, alt_m, origin: Origin) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """North, east, down (m) of the fixes from ``origin``, with ArduPilot's flat-earth projection (module doc)."""
    # the one copy of ArduPilot's arithmetic (LOCATION_SCALING_FACTOR, longitude_scale), shared with the vehicle
    n, e = ne_from_latlon(np.asarray(lat_deg, np.float64), np.asarray(lon_deg, np.float64), origin.lat_deg,
                          origin.lon_deg)
    d = origin.alt_m - np.asarray(alt_m, np.float64)
    return n, e, d


def velocity_from_course(speed_m_s, course_deg, down_m_s) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """NED velocity from ground speed, course over ground (degrees from north, clockwise) and down speed."""
    c = np.deg2rad(np.asarray(course_deg, np.float64))
    s = np.asarray(speed_m_s, np.float64)
    return s * np.cos(c), s * np.sin(c), np.asarray(down_m_s, np.float64)


def run_limit(t: np.ndarray) -> float:
    """The longest interval inside one run of a source sampled at times ``t`` (module doc)."""
    h = np.diff(np.asarray(t, np.float64))
    return max(RUN_GAP_INTERVALS * float(np.median(h)), RUN_GAP_MIN_S) if h.size else RUN_GAP_MIN_S


def runs(t: np.ndarray, limit: float | None = None) -> list[tuple[float, float]]:
    """The runs of a source's sample times: [first, last] of each stretch with no interval over ``limit``
    (default :func:`run_limit` of ``t``)."""
    t = np.asarray(t, np.float64)
    if t.size == 0:
        return []
    if limit is None:
        limit = run_limit(t)
    cuts = np.flatnonzero(np.diff(t) > limit)
    starts = np.concatenate([[0], cuts + 1])
    ends = np.concatenate([cuts, [t.size - 1]])
    return [(float(t[a]), float(t[b])) for a, b in zip(starts, ends)]


def _inside(t: np.ndarray, spans: list[tuple[float, float]]) -> np.ndarray:
    """Which of the times ``t`` fall in one of the closed intervals ``spans`` (in any order, overlapping or not)."""
    if not spans:
        return np.zeros(np.shape(t), bool)
    iv = np.array(sorted(spans), np.float64)
    ends = np.maximum.accumulate(iv[:, 1])  # with overlaps: the furthest end reached by any interval so far
    k = np.searchsorted(iv[:, 0], t, side="right") - 1
    return (k >= 0) & (t <= ends[np.clip(k, 0, None)])


def measure_offset(reference: Track, other: Track) -> tuple[np.ndarray, np.ndarray, int]:
    """How far ``other`` sits from ``reference`` where both have data: the median of reference - other per axis
    (m), the 95th percentile of the horizontal distance after removing it (m), and the number of samples compared
    (``other`` interpolated at the reference's samples inside its own runs)."""
    t = reference.time_s
    sel = _inside(t, runs(other.time_s))
    if not sel.any():
        return np.full(3, np.nan), np.full(1, np.nan), 0
    diffs = []
    for k in range(3):
        ok = np.isfinite(other.ned[k])
        if not ok.any():
            return np.full(3, np.nan), np.full(1, np.nan), 0
        diffs.append(reference.ned[k][sel] - np.interp(t[sel], other.time_s[ok], other.ned[k][ok]))
    diffs = np.stack(diffs)
    good = np.isfinite(diffs).all(axis=0)
    if not good.any():
        return np.full(3, np.nan), np.full(1, np.nan), 0
    off = np.median(diffs[:, good], axis=1)
    resid = np.hypot(diffs[0, good] - off[0], diffs[1, good] - off[1])
    return off, np.percentile(resid, 95, keepdims=True), int(good.sum())


def merge(tracks: list[Track]) -> tuple[np.ndarray, list[np.ndarray], list[dict], list[str]]:
    """Samples of the tracks (best first), each lower one kept only outside the runs of those above it.

    Returns the merged times, the three components, the runs as ``{"start_s", "end_s", "source"}`` in time order
    (the source named by the track's first label), and the labels of the tracks that contributed.
    """
    taken: list[tuple[float, float]] = []
    parts = []
    for tr in tracks:
        if tr is None or tr.time_s.size == 0:
            continue
        keep = ~_inside(tr.time_s, taken)
        if taken and keep.any():  # a lower source fills stretches of RUN_GAP_MIN_S or more, not a stray sample
            short = [(a, b) for a, b in runs(tr.time_s[keep], run_limit(tr.time_s)) if b - a < RUN_GAP_MIN_S]
            keep &= ~_inside(tr.time_s, short)
        if keep.any():
            parts.append((tr, keep))
        taken = taken + runs(tr.time_s)
    if not parts:
        return np.empty(0), [np.empty(0)] * 3, [], []
    t = np.concatenate([tr.time_s[k] for tr, k in parts])
    comps = [np.concatenate([tr.ned[i][k] for tr, k in parts]) for i in range(3)]
    which = np.concatenate([np.full(int(k.sum()), j) for j, (_, k) in enumerate(parts)])
    order = np.argsort(t, kind="stable")
    t, which = t[order], which[order]
    comps = [c[order] for c in comps]
    spans = []
    change = np.flatnonzero(np.diff(which) != 0) + 1
    limits = [run_limit(tr.time_s) for tr, _ in parts]
    for a, b in zip(np.concatenate([[0], change]), np.concatenate([change, [t.size]])):
        for lo, hi in runs(t[a:b], limits[int(which[a])]):
            spans.append({"start_s": lo, "end_s": hi, "source": parts[int(which[a])][0].labels[0]})
    return t, comps, spans, [tr.labels[0] for tr, _ in parts]


def put_merged(ex: Extraction, columns: tuple[str, str, str], tracks: list[Track | None]) -> None:
    """Merge the tracks (best first) into ``columns`` of ``ex``. One contributing source keeps its plain label;
    several give a label naming each with the time it fed, and the runs in ``Series.spans``."""
    tracks = [tr for tr in tracks if tr is not None and tr.time_s.size]
    if not tracks:
        return
    t, comps, spans, used = merge(tracks)
    if t.size == 0:
        return
    contributing = [tr for tr in tracks if tr.labels[0] in used]
    for i, col in enumerate(columns):
        if len(contributing) == 1:
            ex.put(col, t, comps[i], contributing[0].labels[i])
            continue
        parts = []
        for tr in contributing:
            mine = [s for s in spans if s["source"] == tr.labels[0]]
            fed = sum(s["end_s"] - s["start_s"] for s in mine)
            parts.append(f"{tr.labels[i]} ({fed:.0f} s in {len(mine)} runs)")
        ex.put(col, t, comps[i], ", else ".join(parts),
               spans=[{**s, "source": _span_label(s["source"], contributing, i)} for s in spans])


def _span_label(first_label: str, tracks: list[Track], axis: int) -> str:
    for tr in tracks:
        if tr.labels[0] == first_label:
            return tr.labels[axis]
    return first_label


def align(ex: Extraction, ekf: Track | None, geo: Track | None, what: str) -> Track | None:
    """Put a projected track into the EKF's frame (module doc) and say in ``ex.notes`` what was measured."""
    if geo is None or geo.origin is None:
        return geo
    o = geo.origin
    ref = f"{o.source} ({o.lat_deg:.7f}, {o.lon_deg:.7f}, {o.alt_m:.2f} m)"
    if ekf is None:
        ex.notes[f"{what}_alignment"] = f"projected about {ref}; no EKF position in the log to compare with"
        return geo
    off, p95, n = measure_offset(ekf, geo)
    p95 = float(p95[0])
    if n == 0:
        if not o.is_ekf_origin:
            ex.warnings.append(f"{what}: the projected fixes (about {o.source}) never overlap the EKF's position, "
                               f"so they could not be aligned to the EKF origin")
        ex.notes[f"{what}_alignment"] = f"projected about {ref}; no overlap with the EKF's position to measure"
        return geo
    shown = ", ".join(f"{v:+.2f}" for v in off)
    if o.is_ekf_origin:
        ex.notes[f"{what}_alignment"] = (f"projected about the EKF origin {ref}; measured against the EKF where both "
                                         f"exist ({n} samples): median offset (N, E, D) = ({shown}) m, not applied; "
                                         f"95 % of horizontal residuals within {p95:.2f} m")
        return geo
    ex.notes[f"{what}_alignment"] = (f"projected about {ref}, then shifted into the EKF's frame by the median offset "
                                     f"(N, E, D) = ({shown}) m measured over {n} samples where both exist; 95 % of "
                                     f"horizontal residuals within {p95:.2f} m")
    return Track(geo.time_s, tuple(c + d for c, d in zip(geo.ned, off)), geo.labels, geo.origin)


def first_fix(lat_deg, lon_deg, alt_m, valid, source: str) -> Origin | None:
    """The first valid fix as a reference point, or None."""
    idx = np.flatnonzero(np.asarray(valid, bool))
    if idx.size == 0:
        return None
    i = int(idx[0])
    return Origin(float(lat_deg[i]), float(lon_deg[i]), float(alt_m[i]), f"first valid {source} fix", False)


def valid_latlon(lat_deg, lon_deg) -> np.ndarray:
    """Fixes that are a place: finite, in range, and not the (0, 0) a receiver without a fix reports."""
    lat = np.asarray(lat_deg, np.float64)
    lon = np.asarray(lon_deg, np.float64)
    with np.errstate(invalid="ignore"):
        return (np.isfinite(lat) & np.isfinite(lon) & (np.abs(lat) <= 90.0) & (np.abs(lon) <= 180.0)
                & ~((lat == 0.0) & (lon == 0.0)))


def put_position_and_velocity(ex: Extraction, ekf_pos: Track | None, geo_pos: list[Track | None],
                              ekf_vel: Track | None, geo_vel: list[Track | None]) -> None:
    """The whole job for one log: align the projected tracks, merge best-first, record sources and spans."""
    notes = []
    aligned = []
    for g in geo_pos:
        if g is not None:
            g = align(ex, ekf_pos, g, "position")
            notes.append(f"{g.labels[0].split('.')[0]} {ex.notes.pop('position_alignment')}")
        aligned.append(g)
    geo_pos = aligned
    if notes:
        ex.notes["position_alignment"] = "; ".join(notes)
    put_merged(ex, _POS_COLUMNS, [ekf_pos, *geo_pos])
    put_merged(ex, _VEL_COLUMNS, [ekf_vel, *geo_vel])
    if ekf_pos is None and not any(g is not None for g in geo_pos):
        ex.warnings.append("no position: neither the EKF's local position nor a geodetic fix in the log")
