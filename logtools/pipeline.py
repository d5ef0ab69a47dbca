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


def extract(path: str | os.PathLike, session: int | None = None) -> channels.Extraction:
    """Open any supported log (plain or compressed, or ``-`` for standard input) and return its canonical channels
    (before resampling): of boot session ``session`` (1-based) of a file that holds several, by default the
    longest (see :func:`sessions_of`)."""
    with LogSource(path) as src:
        return _extract(src, session)[0][0]


def _extract(src: LogSource, session: int | str | None = None, full: bool = False):
    """The channels of an open source, as ``([(extraction, session index)], summaries of every session)``;
    ``session``: None (the longest), an index, or ``"all"``. Errors name the log as given, not the temporary copy
    the readers read."""
    try:
        runs, summaries = _extract_plain(src.path, session, full)
    except LogError as e:
        raise src.renamed(e) from None
    for ex, _ in runs:
        if src.compression is not None:
            ex.notes["compression"] = src.compression
            ex.notes["decompressed_bytes"] = str(src.decompressed_bytes)
            if src.member is not None:
                ex.notes["compressed_member"] = src.member
    return runs, summaries


def _pick_sessions(path: str, n: int, session: int | str | None, longest: int) -> list[int]:
    if session is None:
        return [longest]
    if session == "all":
        return list(range(1, n + 1))
    if isinstance(session, bool) or not isinstance(session, int) or not 1 <= session <= n:
        raise LogError(path, f"no boot session {session}: the log holds {n} (1..{n})")
    return [session]


def _session_warning(summary: dict, n: int, default: bool) -> str:
    t0, t1 = summary["start_s"], summary["end_s"]
    span = f"{t0:.1f}..{t1:.1f} s" if t0 is not None else "no timed records"
    return (f"{n} boot sessions in this log; the dataset holds session {summary['index']} ({span})"
            + (", the longest (--session N picks another, --session all writes each)" if default else ""))


def _mark_session(ex: channels.Extraction, summary: dict, n: int, default: bool) -> None:
    """The session kept, in the notes and (when the file holds several) as a warning, as the tlog reader does."""
    ex.notes["session"] = str(summary["index"])
    ex.notes["sessions"] = str(n)
    if n > 1:
        ex.warnings.append(_session_warning(summary, n, default))


def _extract_plain(path: str, session: int | str | None = None, full: bool = False):
    fmt = detect_format(path)
    if fmt == "dataflash":
        from logtools.readers.dataflash import DataFlashLog

        runs = []
        with DataFlashLog(path) as log:
            ss = log.sessions()
            summaries = [{"index": s.index, "start_s": s.start_s, "end_s": s.end_s, "duration_s": s.duration_s,
                          "start_offset": s.start_offset, "end_offset": s.end_offset, "cause": s.cause,
                          "firmware": None, "records": s.records[1] - s.records[0]} for s in ss]
            for k in _pick_sessions(path, len(ss), session, log.longest_session()):
                log.select_session(k if len(ss) > 1 else None)  # never the records of two sessions together
                ex = channels.extract_dataflash(log)
                ex.notes["skipped_bytes"] = str(log.skipped_bytes)
                ex.notes["truncated_last_record"] = str(log.truncated)
                summaries[k - 1]["firmware"] = ex.firmware
                _mark_session(ex, summaries[k - 1], len(ss), session is None)
                runs.append((ex, k))
        return runs, summaries
    if fmt == "tlog":
        from logtools.readers.tlog import TlogLog

        if session not in (None, 1, "all"):
            raise LogError(path, f"no boot session {session}: a tlog is read as one (its longest boot session)")
        with TlogLog(path) as log:
            ex = channels.extract_tlog(log)
            ex.notes["bad_frames"] = str(log.bad_frames)
        return [(ex, 1)], [{"index": 1, "start_s": None, "end_s": None, "duration_s": None, "start_offset": 0,
                            "end_offset": os.path.getsize(path), "cause": "start of file", "firmware": ex.firmware}]
    from logtools.readers.ulog import open_ulog, ulog_sessions

    spans = ulog_sessions(path)
    parsed: dict[int, object] = {}

    def parse(k):
        if k not in parsed:
            parsed[k] = open_ulog(path, full=full, span=None if len(spans) == 1 else spans[k - 1])
        return parsed[k]

    def span_s(u):
        return u.start_timestamp * 1e-6, u.last_timestamp * 1e-6

    longest = 1
    if len(spans) > 1 and session is None:
        longest = max(range(1, len(spans) + 1), key=lambda k: (span_s(parse(k))[1] - span_s(parse(k))[0], -k))
    picks = _pick_sessions(path, len(spans), session, longest)
    summaries = []
    for k, (a, b) in enumerate(spans, 1):
        t0, t1 = span_s(parse(k)) if (k in parsed or k in picks) else (None, None)
        summaries.append({"index": k, "start_s": t0, "end_s": t1, "duration_s": None if t0 is None else t1 - t0,
                          "start_offset": a, "end_offset": b, "cause": "start of file" if k == 1 else "new header",
                          "firmware": None, "records": None})
    runs = []
    for k in picks:
        try:
            ex = channels.extract_ulog(parse(k))
        except (ValueError, TypeError, KeyError, IndexError) as e:
            # pyulog parses damaged files leniently; what it hands back can then be inconsistent.
            raise LogError(path, f"corrupt ULog ({type(e).__name__}: {str(e)[:80]})") from None
        summaries[k - 1]["firmware"] = ex.firmware
        summaries[k - 1]["records"] = sum(ex.message_counts.values())
        _mark_session(ex, summaries[k - 1], len(spans), session is None)
        runs.append((ex, k))
    return runs, summaries


def ingest_with_metadata(path: str | os.PathLike, rate_hz: float = 10.0, mass_kg: float | None = None,
                         source_sha256: str | None = None, session: int | None = None) -> tuple[pd.DataFrame, dict]:
    """The canonical dataset of one log and the metadata that goes with it (``source_sha256``: the file's digest,
    when the caller has it already). ``path`` may be compressed, or ``-`` for standard input; the source's size and
    sha256 are those of the bytes as given (compressed), ``compression`` says how they were compressed. ``session``:
    which boot session of a file holding several (1-based; default the longest, with a warning)."""
    import pandas as pd

    cols, meta = ingest_columns(path, rate_hz, mass_kg, source_sha256, session)
    frame = pd.DataFrame(cols)
    frame.attrs["hybrid_uav"] = meta
    return frame, meta


def ingest_columns(path: str | os.PathLike, rate_hz: float = 10.0, mass_kg: float | None = None,
                   source_sha256: str | None = None, session: int | None = None) -> tuple[dict, dict]:
    """:func:`ingest_with_metadata` without pandas: the canonical columns as arrays (schema order) and the
    metadata."""
    return _ingest_runs(path, rate_hz, mass_kg, source_sha256, session)[0][1:]


def ingest_sessions(path: str | os.PathLike, rate_hz: float = 10.0, mass_kg: float | None = None,
                    source_sha256: str | None = None) -> list[tuple[int, dict, dict]]:
    """Every boot session of a log as its own dataset: ``[(session index, columns, metadata)]``, one walk of the
    file (one entry for a log of one session)."""
    return _ingest_runs(path, rate_hz, mass_kg, source_sha256, "all")


def _ingest_runs(path, rate_hz, mass_kg, source_sha256, session):
    from logtools.dataset import build_columns

    with LogSource(path) as src:
        runs, _ = _extract(src, session)
        source = {"source_file": os.path.basename(src.name),
                  "source_sha256": source_sha256 or src.sha256 or sha256_regular(src.given),
                  "source_size_bytes": src.size_bytes, "compression": src.compression}
    out = []
    for ex, k in runs:
        try:
            cols, meta = build_columns(ex, rate_hz, mass_kg)
        except LogError as e:
            raise LogError(src.name, e.problem if len(runs) == 1 else f"session {k}: {e.problem}") from None
        meta.update({**source, "tool": "hybrid-uav logtools", "tool_version": TOOL_VERSION, "mass_kg": mass_kg})
        out.append((k, cols, meta))
    return out


def ingest(path: str | os.PathLike, rate_hz: float = 10.0, mass_kg: float | None = None,
           session: int | None = None) -> pd.DataFrame:
    """Read a flight log (.bin, .tlog, .ulg) into the canonical dataset (DESIGN.md), one row per grid sample.

    Parameters
    ----------
    path : path of the log; its format is recognised from its content.
    rate_hz : grid rate, Hz.
    mass_kg : vehicle mass used to reconstruct the force inputs ``fx_n``/``fy_n`` from attitude; None leaves them NaN.
    session : the boot session of a file that holds several (1-based); None: the longest, with a warning.

    Returns
    -------
    pandas.DataFrame with every canonical column; the metadata is in ``frame.attrs["hybrid_uav"]``.
    """
    return ingest_with_metadata(path, rate_hz, mass_kg, session=session)[0]


def ingest_to_file(path, out_path, rate_hz: float = 10.0, mass_kg: float | None = None) -> dict:
    """Ingest one log and write it as Parquet (atomically). Returns the metadata."""
    from logtools.dataset import write_parquet

    cols, meta = ingest_columns(path, rate_hz, mass_kg)
    write_parquet(cols, meta, os.fspath(out_path))
    return meta


def info(path: str | os.PathLike) -> dict:
    """What a log holds: format, vehicle, firmware, duration, message counts, which canonical channels it fills
    (``compression``: how the file is compressed, None for a plain log). Of a file holding several boot sessions,
    the session that ``ingest`` writes by default (the longest); ``sessions`` lists every one (start, end, duration,
    firmware, byte range), a single entry for a plain log. Of a ULog, every topic is counted, as pyulog counts."""
    with LogSource(path) as src:
        runs, summaries = _extract(src, "all", full=True)
    if len(runs) > 1:
        longest = max(summaries, key=lambda d: (d["duration_s"] or 0.0, -d["index"]))["index"]
        ex = runs[longest - 1][0]
        said = _session_warning(summaries[longest - 1], len(runs), False)
        ex.warnings = [_session_warning(summaries[longest - 1], len(runs), True) if w == said else w
                       for w in ex.warnings]
    else:
        ex = runs[0][0]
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
        "sessions": summaries,
    }
