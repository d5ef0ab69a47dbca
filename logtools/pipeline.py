"""``logtools ingest`` and ``logtools info`` as library functions: any supported log to the canonical dataset."""

from __future__ import annotations

import os

import pandas as pd

from logtools import channels
from logtools.dataset import build_frame, sha256_file, write_parquet
from infra.errors import LogError
from logtools.readers import detect_format

TOOL_VERSION = "0.1.0"


def extract(path: str | os.PathLike) -> channels.Extraction:
    """Open any supported log and return its canonical channels (before resampling)."""
    path = os.fspath(path)
    fmt = detect_format(path)
    if fmt == "dataflash":
        from logtools.readers.dataflash import DataFlashLog

        with DataFlashLog(path) as log:
            ex = channels.extract_dataflash(log)
            ex.notes["skipped_bytes"] = str(log.skipped_bytes)
            ex.notes["truncated_last_record"] = str(log.truncated)
        return ex
    if fmt == "tlog":
        from logtools.readers.tlog import TlogLog

        with TlogLog(path) as log:
            ex = channels.extract_tlog(log)
            ex.notes["bad_frames"] = str(log.bad_frames)
        return ex
    from logtools.readers.ulog import open_ulog

    ulog = open_ulog(path)
    try:
        return channels.extract_ulog(ulog)
    except (ValueError, TypeError, KeyError, IndexError) as e:
        # pyulog parses damaged files leniently; what it hands back can then be inconsistent.
        raise LogError(path, f"corrupt ULog ({type(e).__name__}: {str(e)[:80]})") from None


def ingest_with_metadata(path: str | os.PathLike, rate_hz: float = 10.0, mass_kg: float | None = None,
                         source_sha256: str | None = None) -> tuple[pd.DataFrame, dict]:
    """The canonical dataset of one log and the metadata that goes with it (``source_sha256``: the file's digest,
    when the caller has it already)."""
    path = os.fspath(path)
    ex = extract(path)
    try:
        frame, meta = build_frame(ex, rate_hz, mass_kg)
    except LogError as e:
        raise LogError(path, e.problem) from None
    meta.update({"source_file": os.path.basename(path), "source_sha256": source_sha256 or sha256_file(path),
                 "source_size_bytes": os.path.getsize(path), "tool": "hybrid-uav logtools", "tool_version": TOOL_VERSION,
                 "mass_kg": mass_kg})
    frame.attrs["hybrid_uav"] = meta
    return frame, meta


def ingest(path: str | os.PathLike, rate_hz: float = 10.0, mass_kg: float | None = None) -> pd.DataFrame:
    """Read a flight log (.bin, .tlog, .ulg) into the canonical dataset (DESIGN.md), one row per grid sample.

    Parameters
    ----------
    path : path of the log; its format is recognised from its content.
    rate_hz : grid rate, Hz.
    mass_kg : vehicle mass used to reconstruct the force inputs ``fx_n``/``fy_n`` from attitude; None leaves them NaN.

    Returns
    -------
    pandas.DataFrame with every canonical column; the metadata is in ``frame.attrs["hybrid_uav"]``.
    """
    return ingest_with_metadata(path, rate_hz, mass_kg)[0]


def ingest_to_file(path, out_path, rate_hz: float = 10.0, mass_kg: float | None = None) -> dict:
    """Ingest one log and write it as Parquet (atomically). Returns the metadata."""
    frame, meta = ingest_with_metadata(path, rate_hz, mass_kg)
    write_parquet(frame, meta, os.fspath(out_path))
    return meta


def info(path: str | os.PathLike) -> dict:
    """What a log holds: format, vehicle, firmware, duration, message counts, which canonical channels it fills."""
    path = os.fspath(path)
    ex = extract(path)
    spans = [(float(s.time_s[0]), float(s.time_s[-1])) for s in ex.series.values()]
    t0 = min(a for a, _ in spans) if spans else None
    t1 = max(b for _, b in spans) if spans else None
    return {
        "file": path,
        "size_bytes": os.path.getsize(path),
        "format": ex.format,
        "vendor": ex.vendor,
        "firmware": ex.firmware,
        "vehicle": ex.vehicle,
        "start_s": t0,
        "end_s": t1,
        "duration_s": (t1 - t0) if spans else 0.0,
        "message_counts": ex.message_counts,
        "channels": {k: s.source for k, s in sorted(ex.series.items())},
        "unit_overrides": ex.unit_overrides,
        "warnings": ex.warnings,
        "notes": ex.notes,
    }
