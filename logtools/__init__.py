"""logtools: flight logs (ArduPilot .bin, MAVLink .tlog, PX4 .ulg) to canonical datasets, identified models and
reports.

The data flows one way through the package, each step in its own place:

* :mod:`logtools.readers` know bytes: records and frames, decoded exactly as pymavlink / pyulog give them;
* :mod:`logtools.channels` know meaning: which vendor message is which canonical channel, in SI units;
* :mod:`logtools.dataset` resamples the channels to one time grid and writes the Parquet dataset
  (:mod:`logtools.pipeline` runs the three for one log);
* :mod:`logtools.identify` fits the flight-and-fuel model of :mod:`sitl.model` to a dataset (params.json), with
  :mod:`logtools.timescale` for its slow/fast split;
* :mod:`logtools.report` (figures and HTML) and :mod:`logtools.view` (the Rerun dashboard) show a dataset;
* :mod:`logtools.fleet` runs ingest and identify over folders of logs, on the Dask cluster of :mod:`infra.cluster`;
  :mod:`logtools.cli` is the ``logtools`` command.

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
