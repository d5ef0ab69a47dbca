"""``logtools ingest`` and ``logtools info`` as library functions: any supported log to the canonical dataset."""

from __future__ import annotations

import os
from typing import TYPE_CHECKING

from logtools import channels
from infra.errors import LogError
from logtools.readers import detect_format
from logtools.readers.source import LogSource, sha256_regular

if TYPE_CHECKING:  # the library API returns DataFrames; the command line writes columns and never imports pandas
    import pandas as pd

TOOL_VERSION = "0.1.0"


def sha256_of_log(path: str | os.PathLike) -> str:
    """The sha256 of a log file as given (of the compressed bytes, for a compressed log), the digest the dataset
    records: LogError for a FIFO, a device or anything but a regular file, which is never opened or read."""
    return sha256_regular(path)


def extract(path: str | os.PathLike) -> channels.Extraction:
    """Open any supported log (plain or compressed, or ``-`` for standard input) and return its canonical channels
    (before resampling)."""
    with LogSource(path) as src:
        return _extract(src)


def _extract(src: LogSource) -> channels.Extraction:
    """The channels of an open source; errors name the log as given, not the temporary copy the readers read."""
    try:
        ex = _extract_plain(src.path)
    except LogError as e:
        raise src.renamed(e) from None
    if src.compression is not None:
        ex.notes["compression"] = src.compression
        ex.notes["decompressed_bytes"] = str(src.decompressed_bytes)
        if src.member is not None:
            ex.notes["compressed_member"] = src.member
    return ex


def _extract_plain(path: str) -> channels.Extraction:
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
    when the caller has it already). ``path`` may be compressed, or ``-`` for standard input; the source's size and
    sha256 are those of the bytes as given (compressed), ``compression`` says how they were compressed."""
    import pandas as pd

    cols, meta = ingest_columns(path, rate_hz, mass_kg, source_sha256)
    frame = pd.DataFrame(cols)
    frame.attrs["hybrid_uav"] = meta
    return frame, meta


def ingest_columns(path: str | os.PathLike, rate_hz: float = 10.0, mass_kg: float | None = None,
                   source_sha256: str | None = None) -> tuple[dict, dict]:
    """:func:`ingest_with_metadata` without pandas: the canonical columns as arrays (schema order) and the
    metadata."""
    from logtools.dataset import build_columns

    with LogSource(path) as src:
        ex = _extract(src)
        source = {"source_file": os.path.basename(src.name),
                  "source_sha256": source_sha256 or src.sha256 or sha256_regular(src.given),
                  "source_size_bytes": src.size_bytes, "compression": src.compression}
    try:
        cols, meta = build_columns(ex, rate_hz, mass_kg)
    except LogError as e:
        raise LogError(src.name, e.problem) from None
    meta.update({**source, "tool": "hybrid-uav logtools", "tool_version": TOOL_VERSION, "mass_kg": mass_kg})
    return cols, meta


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
    from logtools.dataset import write_parquet

    cols, meta = ingest_columns(path, rate_hz, mass_kg)
    write_parquet(cols, meta, os.fspath(out_path))
    return meta


def info(path: str | os.PathLike) -> dict:
    """What a log holds: format, vehicle, firmware, duration, message counts, which canonical channels it fills
    (``compression``: how the file is compressed, None for a plain log)."""
    with LogSource(path) as src:
        ex = _extract(src)
    spans = [(float(s.time_s[0]), float(s.time_s[-1])) for s in ex.series.values()]
    t0 = min(a for a, _ in spans) if spans else None
    t1 = max(b for _, b in spans) if spans else None
    return {
        "file": src.name,
        "size_bytes": src.size_bytes,
        "format": ex.format,
        "compression": src.compression,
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
