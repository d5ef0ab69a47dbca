"""logtools: flight logs (.bin, .tlog, .ulg) to the canonical dataset, identification and reports.

The public API mirrors the commands: ``logtools.ingest(path, rate_hz=10.0) -> DataFrame``, ``logtools.info(path)``.
Nothing is imported until used, so ``import logtools`` stays cheap.
"""

from __future__ import annotations

__all__ = ["ingest", "info", "LogError"]

from infra.errors import LogError


def ingest(path, rate_hz: float = 10.0, mass_kg: float | None = None):
    from logtools.pipeline import ingest as _ingest

    return _ingest(path, rate_hz=rate_hz, mass_kg=mass_kg)


def info(path):
    from logtools.pipeline import info as _info

    return _info(path)


ingest.__doc__ = "Read a flight log into the canonical dataset; see :func:`logtools.pipeline.ingest`."
info.__doc__ = "What a log holds; see :func:`logtools.pipeline.info`."
