"""The canonical dataset: schema, resampling onto a uniform grid, derived columns, Parquet with metadata.

One row per sample of a uniform time grid (default 10 Hz), the columns of DESIGN.md in SI units and NED. A channel
the log cannot fill is a column of NaN, never a missing column. The grid never invents data: a grid point further
than a few source samples from the nearest logged sample is NaN (see :func:`resample`).
"""

from __future__ import annotations

import hashlib
import json
import os

import numpy as np
import pandas as pd

from logtools.channels import Extraction, Series, wrap_pi
from infra.errors import LogError
from infra.files import replacing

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

#: A grid point is filled only if the logged samples around it are at most this many source intervals apart.
GAP_SOURCE_INTERVALS = 3.0

METADATA_KEY = b"hybrid_uav"
SCHEMA_VERSION = 1


def sha256_file(path: str, chunk: int = 1 << 22) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            b = f.read(chunk)
            if not b:
                break
            h.update(b)
    return h.hexdigest()


def _source_interval(t: np.ndarray) -> float:
    d = np.diff(t)
    d = d[d > 0]
    return float(np.median(d)) if d.size else np.inf


def resample(s: Series, grid: np.ndarray, max_gap_s: float | None = None, _plan_cache: dict | None = None
             ) -> tuple[np.ndarray, list[list[float]]]:
    """Values of ``s`` on ``grid`` by its rule, NaN where the log has no sample close enough.

    A grid point is filled when it lies inside the logged span and the two logged samples around it are at most
    ``max_gap_s`` apart (default: ``GAP_SOURCE_INTERVALS`` × the median logged interval, and never less than one grid
    step, so a 1 Hz channel is not blanked on a 10 Hz grid). Returns the values and the gaps found, as [t0, t1] pairs.
    """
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
    if plan is None or plan[0] is not t:
        gap = max(GAP_SOURCE_INTERVALS * _source_interval(t), 1.5 * step) if max_gap_s is None else max_gap_s
        # 1 µs of slack at the ends: the logs' own time resolution, so float rounding never drops a sample.
        inside = (grid >= t[0] - 1e-6) & (grid <= t[-1] + 1e-6)
        j = np.clip(np.searchsorted(t, grid, side="right"), 1, t.size - 1)
        span = t[j] - t[j - 1]
        on_sample = np.minimum(np.abs(grid - t[j - 1]), np.abs(grid - t[j])) <= 1e-6
        fill = np.flatnonzero(inside & ((span <= gap) | on_sample))
        jf = j[fill]
        w = np.clip((grid[fill] - t[jf - 1]) / (t[jf] - t[jf - 1]), 0.0, 1.0)
        hold = np.where(grid[fill] >= t[jf] - 1e-6, jf, jf - 1)
        plan = (t, gap, fill, jf, w, hold)
        if cacheable:
            _plan_cache[(id(t), max_gap_s)] = plan
    _, max_gap_s, fill, jf, w, hold = plan
    if s.rule == "hold":
        out[fill] = v[hold]
    else:
        u = np.unwrap(v) if s.rule == "angle" else v
        val = u[jf - 1] + w * (u[jf] - u[jf - 1])
        out[fill] = wrap_pi(val) if s.rule == "angle" else val
    big = np.flatnonzero(np.diff(t) > max_gap_s)
    gaps = [[float(t[k]), float(t[k + 1])] for k in big]
    return out, gaps


def build_frame(ex: Extraction, rate_hz: float, mass_kg: float | None = None) -> tuple[pd.DataFrame, dict]:
    """Resample an extraction onto a uniform grid and derive the dependent columns.

    Returns the DataFrame (every canonical column present) and the metadata dict stored with it.
    """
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
    plans: dict = {}
    for name, s in ex.series.items():
        vals, g = resample(s, grid, _plan_cache=plans)
        cols[name] = vals
        sources[name] = s.source
        if g:
            gaps[name] = g
    warnings = list(ex.warnings)
    _derive(cols, sources, ex, grid, mass_kg, warnings)
    frame = pd.DataFrame({c: cols.get(c, np.full(grid.shape, np.nan)) for c in COLUMNS})
    missing = [c for c in DATA_COLUMNS if not np.isfinite(frame[c].to_numpy()).any()]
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
        "unit_overrides": ex.unit_overrides,
        "gaps": gaps,
        "message_counts": ex.message_counts,
        "notes": ex.notes,
        "warnings": warnings,
        "missing_columns": missing,
    }
    return frame, meta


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


def write_parquet(frame: pd.DataFrame, meta: dict, out_path: str) -> None:
    """Write atomically: a temporary file beside ``out_path``, renamed only once complete."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.Table.from_pandas(frame, preserve_index=False)
    md = dict(table.schema.metadata or {})
    md[METADATA_KEY] = json.dumps(meta, sort_keys=True, default=_json_default).encode()
    table = table.replace_schema_metadata(md)
    out_dir = os.path.dirname(os.path.abspath(out_path)) or "."
    if not os.path.isdir(out_dir):
        raise LogError(out_path, "output folder does not exist")
    with replacing(out_path, ".parquet") as tmp:
        pq.write_table(table, tmp, compression="zstd")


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


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    raise TypeError(type(o))
