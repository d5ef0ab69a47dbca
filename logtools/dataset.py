"""The canonical dataset: schema, resampling onto a uniform grid, derived columns, Parquet with metadata.

One row per sample of a uniform time grid (default 10 Hz), the columns of DESIGN.md in SI units and NED. A channel
the log cannot fill is a column of NaN, never a missing column. The grid never invents data: a grid point inside a
hole of the log (two samples further apart than a few of the channel's local sampling intervals) is NaN, and power,
current and flow are resampled as means over each grid cell, so that energy and fuel are those of the log (see
:func:`resample`).
"""

from __future__ import annotations

import json
import os
from typing import TYPE_CHECKING

import numpy as np

from logtools.channels import Extraction, Series, wrap_pi
from infra.errors import LogError
from infra.files import replacing

if TYPE_CHECKING:  # pandas costs a fifth of a second to import: only the DataFrame API loads it
    import pandas as pd

#: Canonical columns, in order, with the unit each is in (DESIGN.md, "Canonical dataset").
COLUMNS: dict[str, str] = {
    "time_s": "s since autopilot boot",
    "x_m": "m north of the EKF origin", "y_m": "m east", "z_m": "m down",
    "vx_m_s": "m/s north", "vy_m_s": "m/s east", "vz_m_s": "m/s down",
    "roll_rad": "rad", "pitch_rad": "rad", "yaw_rad": "rad, (-pi, pi]",
    "fx_n": "N north (horizontal force input, reconstructed)", "fy_n": "N east",
    "batt_voltage_v": "V", "batt_current_a": "A, > 0 discharging", "batt_power_w": "W, > 0 discharging",
    "batt_soc": "0..1",
    "gen_voltage_v": "V", "gen_current_a": "A", "gen_power_w": "W", "gen_rpm": "rpm",
    "load_power_w": "W",
    "fuel_l": "l remaining", "fuel_frac": "0..1 of the tank", "fuel_flow_l_h": "l/h", "fuel_used_l": "l since start",
}
DATA_COLUMNS = [c for c in COLUMNS if c != "time_s"]

#: Resampling rule per column (see channels.Series.rule): counters and states hold, angles wrap.
HOLD_COLUMNS = {"fuel_used_l"}

#: Power, current and flow: each grid value is the mean of the logged signal over the grid cell around it (see
#: :func:`resample`), so that their integrals (energy, charge, fuel) over the flight are those of the log.
INTERVAL_MEAN_COLUMNS = ("batt_current_a", "batt_power_w", "gen_current_a", "gen_power_w", "load_power_w",
                         "fuel_flow_l_h")

#: The gap rule (see :func:`resample`): two consecutive logged samples further apart than this many local sampling
#: intervals bound a hole ...
GAP_SOURCE_INTERVALS = 3.0
#: ... the local interval being the median of the logged intervals up to this many either side of the pair ...
GAP_LOCAL_NEIGHBOURS = 2
#: ... and a grid point this many grid steps from a logged sample is never NaN.
GAP_SAMPLE_TOLERANCE_STEPS = 0.5

METADATA_KEY = b"hybrid_uav"
SCHEMA_VERSION = 1


def _local_interval(h: np.ndarray) -> np.ndarray:
    """For each logged interval ``h[i]``, the median of the intervals up to ``GAP_LOCAL_NEIGHBOURS`` either side of
    it, itself left out (so that a hole never vouches for itself); ``h[i]`` itself where it has no neighbour."""
    n, k = h.size, GAP_LOCAL_NEIGHBOURS
    out = h.copy()
    if n > 2 * k:  # where all 2k neighbours exist (vectorised: 2 either side is the median of 4, the mean of the
        nb = [h[k + o: n - k + o] for o in range(-k, k + 1) if o != 0]  # middle two: sum minus max and min, halved)
        if len(nb) == 4:
            a, b, c, d = nb
            out[k:n - k] = 0.5 * (a + b + c + d - np.maximum(np.maximum(a, b), np.maximum(c, d))
                                  - np.minimum(np.minimum(a, b), np.minimum(c, d)))
        else:
            out[k:n - k] = np.median(np.stack(nb, axis=1), axis=1)
    for i in [*range(min(k, n)), *range(max(n - k, k), n)]:  # the few at the ends: fewer neighbours
        nb = np.sort(np.concatenate([h[max(i - k, 0):i], h[i + 1:i + 1 + k]]))
        if nb.size:  # the median of a handful, by hand (np.median's first call costs more than the whole rule)
            out[i] = 0.5 * (nb[(nb.size - 1) // 2] + nb[nb.size // 2])
    return out


def _plan(t: np.ndarray, grid: np.ndarray, step: float, max_gap_s: float | None) -> dict:
    """Where each grid point falls among the logged samples ``t`` and which points the gap rule fills."""
    h = np.diff(t)
    if max_gap_s is None:
        limit = np.maximum(GAP_SOURCE_INTERVALS * _local_interval(h), 1.5 * step)
    else:
        limit = np.full(h.shape, float(max_gap_s))
    seg_ok = h <= limit + 1e-6  # 1 µs: the logs' own time resolution
    # 1 µs of slack at the ends too, so float rounding never drops a sample.
    inside = (grid >= t[0] - 1e-6) & (grid <= t[-1] + 1e-6)
    j = np.clip(np.searchsorted(t, grid, side="right"), 1, t.size - 1)
    d0, d1 = np.abs(grid - t[j - 1]), np.abs(grid - t[j])
    ok = seg_ok[j - 1]
    near = np.minimum(d0, d1) <= max(GAP_SAMPLE_TOLERANCE_STEPS * step, 1e-6)
    fill = np.flatnonzero(inside & (ok | near))
    jf = j[fill]
    w = np.clip((grid[fill] - t[jf - 1]) / (t[jf] - t[jf - 1]), 0.0, 1.0)
    hold = np.where(grid[fill] >= t[jf] - 1e-6, jf, jf - 1)
    holes = np.unique(j[inside & ~(ok | near)] - 1)  # the holes that leave at least one grid point NaN
    gaps = [[float(t[k]), float(t[k + 1])] for k in holes]
    return {"t": t, "h": h, "seg_ok": seg_ok, "fill": fill, "jf": jf, "w": w, "hold": hold,
            "gaps": gaps, "step": step}


def _cell_edges(plan: dict, grid: np.ndarray) -> None:
    """For the interval means: each filled point's cell [g - step/2, g + step/2], clipped to the logged span, as
    (segment, offset into it) at both edges, and how much of the cell the log covers (holes left out)."""
    t, h, seg_ok, step = plan["t"], plan["h"], plan["seg_ok"], plan["step"]
    g = grid[plan["fill"]]
    okh = np.where(seg_ok, h, 0.0)
    cum_len = np.concatenate([[0.0], np.cumsum(okh)])
    edges = []
    for x in (g - step / 2, g + step / 2):
        x = np.clip(x, t[0], t[-1])
        k = np.clip(np.searchsorted(t, x, side="right") - 1, 0, t.size - 2)
        d = np.where(seg_ok[k], x - t[k], 0.0)
        edges.append((k, d, cum_len[k] + d))
    (ka, da, la), (kb, db, lb) = edges
    plan["cells"] = (ka, da, kb, db, lb - la)


def _integral_at(v: np.ndarray, plan: dict, k: np.ndarray, d: np.ndarray, cum: np.ndarray) -> np.ndarray:
    """The integral of the piecewise-linear signal from the first sample to t[k] + d (holes count zero)."""
    h = plan["h"][k]
    return cum[k] + d * v[k] + (v[k + 1] - v[k]) * d * d / (2.0 * h)


def resample(s: Series, grid: np.ndarray, max_gap_s: float | None = None, _plan_cache: dict | None = None,
             rule: str | None = None) -> tuple[np.ndarray, list[list[float]]]:
    """Values of ``s`` on ``grid`` by its rule (or ``rule``), NaN where the log has no sample close enough.

    **The gap rule.** A grid point between two consecutive logged samples t_i < t < t_(i+1) is filled when
    t_(i+1) - t_i is at most ``GAP_SOURCE_INTERVALS`` (k = 3) times the *local* sampling interval: the median of
    the logged intervals up to ``GAP_LOCAL_NEIGHBOURS`` (2) either side of that pair, the pair's own interval left
    out (so a hole cannot vouch for itself; a run of holes is outvoted by the steady samples around it). k = 3
    bridges one or two lost samples, which interpolation recovers, and no more. Because the interval is local, a
    stretch where a 4 Hz message comes at 1 Hz stays filled (1 s is that stretch's normal interval), while a 19 s
    hole in a 1 Hz stream or a 5 s hole in a 4 Hz one is NaN. The limit is never below 1.5 grid steps (the grid
    cannot show a shorter hole), and a grid point within ``GAP_SAMPLE_TOLERANCE_STEPS`` (half) a grid step of a
    logged sample is never NaN (its value is the rule's, from the samples either side). ``max_gap_s`` replaces the
    limit by a fixed one. Outside the logged span is NaN. Returns the values and the holes that leave grid points
    NaN, as [t_i, t_(i+1)] (the logged samples either side).

    **Rules.** ``linear``: linear interpolation between the two samples; ``hold``: the last sample; ``angle``: linear
    on the unwrapped angle, wrapped back to (-pi, pi]; ``mean`` (power, current, flow: ``INTERVAL_MEAN_COLUMNS``):
    the mean over the grid cell [t - step/2, t + step/2] of the piecewise-linear signal through the samples (they
    are instantaneous readings, so linear between them is the signal's best reconstruction and its integral is the
    trapezoid rule over the samples), i.e. the exact integral over the cell divided by the part of the cell the log
    covers (holes and the outside of the logged span left out, so a mean never spreads across a hole). The sum of
    the grid values times the step is then the trapezoid integral of the log (energy, charge, fuel) whether the log
    is faster or slower than the grid, except that a cell the log covers only in part (at each end of the data)
    counts whole: at most half a step of the signal per end. Point interpolation of a 50 Hz log with fast content
    onto a 10 Hz grid misses by far more (tests/logtools/test_resample_gaps.py).
    """
    rule = rule or s.rule
    t, v = s.time_s, s.values
    ok = np.isfinite(v)
    out = np.full(grid.shape, np.nan)
    if not ok.all():
        t, v = t[ok], v[ok]
    if t.size == 0:
        return out, []
    # Duplicate timestamps (two records in one microsecond): keep the last, as a reader of the log would.
    keep = np.append(np.diff(t) > 0, True)
    if not keep.all():
        t, v = t[keep], v[keep]
    step = float(grid[1] - grid[0]) if grid.size > 1 else 1.0
    if t.size == 1:
        out[np.abs(grid - t[0]) <= step / 2] = v[0]
        return out, []
    # Channels from one message share their sample times: the grid lookup is done once per time array.
    cacheable = _plan_cache is not None and t is s.time_s
    plan = _plan_cache.get((id(t), max_gap_s)) if cacheable else None
    if plan is None or plan["t"] is not t:
        plan = _plan(t, grid, step, max_gap_s)
        if cacheable:
            _plan_cache[(id(t), max_gap_s)] = plan
    fill, jf, w = plan["fill"], plan["jf"], plan["w"]
    if rule == "hold":
        out[fill] = v[plan["hold"]]
    elif rule == "angle":
        u = np.unwrap(v)
        out[fill] = wrap_pi(u[jf - 1] + w * (u[jf] - u[jf - 1]))
    else:
        val = v[jf - 1] + w * (v[jf] - v[jf - 1])
        if rule == "mean":
            if "cells" not in plan:
                _cell_edges(plan, grid)
            ka, da, kb, db, covered = plan["cells"]
            # Integrated relative to one logged value, so that a constant signal comes out exactly and a long log's
            # running integral keeps its digits.
            ref = v[0]
            r = v - ref
            seg = np.where(plan["seg_ok"], 0.5 * plan["h"] * (r[:-1] + r[1:]), 0.0)
            cum = np.concatenate([[0.0], np.cumsum(seg)])
            area = _integral_at(r, plan, kb, db, cum) - _integral_at(r, plan, ka, da, cum)
            has = covered > 1e-9 * step  # an isolated sample between two holes covers nothing: its value stays
            val = np.where(has, ref + area / np.where(has, covered, 1.0), val)
        out[fill] = val
    return out, [list(g) for g in plan["gaps"]]


def build_frame(ex: Extraction, rate_hz: float, mass_kg: float | None = None) -> tuple[pd.DataFrame, dict]:
    """Resample an extraction onto a uniform grid and derive the dependent columns.

    Returns the DataFrame (every canonical column present) and the metadata dict stored with it.
    """
    import pandas as pd

    cols, meta = build_columns(ex, rate_hz, mass_kg)
    return pd.DataFrame(cols), meta


def build_columns(ex: Extraction, rate_hz: float, mass_kg: float | None = None) -> tuple[dict[str, np.ndarray], dict]:
    """:func:`build_frame` without pandas: every canonical column as a float64 array, in schema order (what the
    command line writes, so that it never pays for importing pandas), and the metadata."""
    if not (rate_hz > 0 and np.isfinite(rate_hz)):
        raise LogError(None, f"--rate must be a positive number of Hz, got {rate_hz}")
    if not ex.series:
        raise LogError(None, "the log has none of the canonical channels")
    t0 = min(float(s.time_s[0]) for s in ex.series.values())
    t1 = max(float(s.time_s[-1]) for s in ex.series.values())
    step = 1.0 / rate_hz
    n = int(np.floor((t1 - t0) / step + 1e-9)) + 1
    if n > 50_000_000:
        raise LogError(None, f"the log spans {t1 - t0:.0f} s, too long for a {rate_hz} Hz grid")
    # Grid points on multiples of the step, so two logs of one flight share their grid.
    start = np.ceil(t0 / step - 1e-9) * step
    grid = start + step * np.arange(n)
    grid = grid[grid <= t1 + 1e-9]
    cols: dict[str, np.ndarray] = {"time_s": grid}
    sources: dict[str, str] = {}
    gaps: dict[str, list] = {}
    source_spans: dict[str, list] = {}
    plans: dict = {}
    for name, s in ex.series.items():
        rule = "mean" if name in INTERVAL_MEAN_COLUMNS and s.rule == "linear" else None
        vals, g = resample(s, grid, _plan_cache=plans, rule=rule)
        cols[name] = vals
        sources[name] = s.source
        if s.spans:  # merged from several sources: which fed which stretch (channels.position)
            source_spans[name] = s.spans
        if g:
            gaps[name] = g
    warnings = list(ex.warnings)
    _derive(cols, sources, ex, grid, mass_kg, warnings)
    out = {c: np.asarray(cols[c], np.float64) if c in cols else np.full(grid.shape, np.nan) for c in COLUMNS}
    missing = [c for c in DATA_COLUMNS if not np.isfinite(out[c]).any()]
    if missing:
        warnings.append("no data for: " + ", ".join(missing))
    meta = {
        "schema_version": SCHEMA_VERSION,
        "format": ex.format,
        "vendor": ex.vendor,
        "firmware": ex.firmware,
        "vehicle": ex.vehicle,
        "rate_hz": rate_hz,
        "columns": COLUMNS,
        "sources": sources,
        "source_spans": source_spans,
        "unit_overrides": ex.unit_overrides,
        "gaps": gaps,
        "message_counts": ex.message_counts,
        "notes": ex.notes,
        "warnings": warnings,
        "missing_columns": missing,
    }
    return out, meta


def _derive(cols, sources, ex: Extraction, grid, mass_kg, warnings) -> None:
    """Columns computed from others: powers, fuel bookkeeping, force input."""
    nan = np.full(grid.shape, np.nan)
    tank_l = float(ex.notes["tank_l"]) if "tank_l" in ex.notes else None
    if "fuel_consumed_l_total" in cols:
        consumed = cols.pop("fuel_consumed_l_total")
        src = sources.pop("fuel_consumed_l_total")
        first = consumed[np.isfinite(consumed)]
        if first.size:
            cols["fuel_used_l"] = consumed - first[0]
            sources["fuel_used_l"] = src + " minus its first value"
            if "fuel_l" not in cols and tank_l is not None:
                cols["fuel_l"] = tank_l - consumed
                sources["fuel_l"] = f"tank ({ex.notes.get('tank_l_source')}) minus {src}"
    if "fuel_l" in cols and "fuel_frac" not in cols and tank_l:
        cols["fuel_frac"] = cols["fuel_l"] / tank_l
        sources["fuel_frac"] = "fuel_l / tank"
    if "fuel_frac" in cols and "fuel_l" not in cols and tank_l:
        cols["fuel_l"] = cols["fuel_frac"] * tank_l
        sources["fuel_l"] = "fuel_frac × tank"
    if "fuel_l" in cols and "fuel_used_l" not in cols:
        f = cols["fuel_l"]
        first = f[np.isfinite(f)]
        if first.size:
            cols["fuel_used_l"] = first[0] - f
            sources["fuel_used_l"] = "first fuel_l minus fuel_l"
    if "load_power_w" not in cols and "gen_power_w" in cols and "batt_power_w" in cols:
        cols["load_power_w"] = cols["gen_power_w"] + cols["batt_power_w"]
        sources["load_power_w"] = "gen_power_w + batt_power_w"
    if "batt_power_w" not in cols and "batt_voltage_v" in cols and "batt_current_a" in cols:
        cols["batt_power_w"] = cols["batt_voltage_v"] * cols["batt_current_a"]
        sources["batt_power_w"] = "batt_voltage_v × batt_current_a"
    if all(c in cols for c in ("roll_rad", "pitch_rad", "yaw_rad")):
        if mass_kg is None:
            warnings.append("fx_n/fy_n not reconstructed: no vehicle mass given (--mass-kg)")
        else:
            from sitl.model.airframe import horizontal_force_from_attitude

            vz = cols.get("vz_m_s", nan)
            dt = float(grid[1] - grid[0]) if grid.size > 1 else 1.0
            az = np.gradient(vz, dt) if grid.size > 2 else np.zeros_like(vz)
            az = np.where(np.isfinite(az), az, 0.0)
            fx, fy = horizontal_force_from_attitude(mass_kg, cols["roll_rad"], cols["pitch_rad"], cols["yaw_rad"], az)
            cols["fx_n"], cols["fy_n"] = fx, fy
            src = f"thrust from attitude, m = {mass_kg} kg (sitl.model.airframe.horizontal_force_from_attitude)"
            sources["fx_n"] = sources["fy_n"] = src


def write_parquet(frame: pd.DataFrame | dict[str, np.ndarray], meta: dict, out_path: str) -> None:
    """Write atomically: a temporary file beside ``out_path``, renamed only once complete. ``frame``: a DataFrame,
    or the columns of :func:`build_columns` (the same file, without pandas)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    if isinstance(frame, dict):
        table = pa.Table.from_arrays([_arrow_float64(pa, frame[c]) for c in frame], names=list(frame))
    else:
        table = pa.Table.from_pandas(frame, preserve_index=False)
    md = dict(table.schema.metadata or {})
    md[METADATA_KEY] = json.dumps(meta, sort_keys=True, default=_json_default).encode()
    table = table.replace_schema_metadata(md)
    out_dir = os.path.dirname(os.path.abspath(out_path)) or "."
    if not os.path.isdir(out_dir):
        raise LogError(out_path, "output folder does not exist")
    with replacing(out_path, ".parquet") as tmp:
        pq.write_table(table, tmp, compression="zstd")


def _arrow_float64(pa, x: np.ndarray):
    """A float64 column as Arrow builds it from pandas (NaN stored as null), without pa.array, which imports pandas
    to look at its argument."""
    x = np.ascontiguousarray(x, np.float64)
    nan = np.isnan(x)
    if not nan.any():
        return pa.Array.from_buffers(pa.float64(), x.size, [None, pa.py_buffer(x)])
    valid = pa.py_buffer(np.packbits(~nan, bitorder="little"))
    return pa.Array.from_buffers(pa.float64(), x.size, [valid, pa.py_buffer(x)], null_count=int(nan.sum()))


def read_parquet(path: str) -> tuple[pd.DataFrame, dict]:
    """A dataset written by :func:`write_parquet` and its metadata."""
    import pyarrow.parquet as pq

    try:
        table = pq.read_table(path)
    except FileNotFoundError:
        raise LogError(path, "no such file") from None
    except Exception as e:  # pyarrow raises several types for a file that is not Parquet
        raise LogError(path, f"not a Parquet dataset ({type(e).__name__})") from None
    md = table.schema.metadata or {}
    meta = json.loads(md[METADATA_KEY]) if METADATA_KEY in md else {}
    return table.to_pandas(), meta


def stored_metadata(path: str) -> dict | None:
    """The hybrid-uav metadata in a Parquet footer (:data:`METADATA_KEY`), or None when the file is missing or not
    ours."""
    import pyarrow.parquet as pq

    try:
        md = pq.read_schema(path).metadata or {}
        return json.loads(md[METADATA_KEY]) if METADATA_KEY in md else None
    except (OSError, ValueError, KeyError):
        return None
    except Exception:               # pyarrow's own errors for a damaged footer
        return None


def is_our_dataset(path: str) -> bool:
    """A Parquet file with the hybrid-uav metadata: ``logtools ingest``'s."""
    return stored_metadata(path) is not None


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    raise TypeError(type(o))
