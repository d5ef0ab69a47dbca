"""What vendor messages mean: from a decoded log to time series of canonical channels, in SI units.

The readers (``logtools.readers``) know bytes; this package knows that ArduPilot's ``XKF1.PN`` is north position of an
EKF3 core in metres, that a ``BAT`` instance whose ``BATTn_MONITOR`` is 11 logs litres per hour in its ``Curr`` field,
and which unit labels in the logs are wrong (LOGS.md §B.1). Every conversion from a logged unit to the canonical one
is here, once. The result is an :class:`Extraction`: one :class:`Series` per canonical column that the log can fill,
plus what a user needs to trust it (the message that fed each column, overrides applied, warnings).

One module per source, each knowing its vendor: :mod:`~logtools.channels.ardupilot` (DataFlash ``.bin``: firmware,
EKF, attitude; with :mod:`~logtools.channels.ardupilot_fields` for the unit metadata and its known errors and
:mod:`~logtools.channels.ardupilot_power` for ``BATTn_MONITOR`` roles, generators and EFIs), :mod:`~logtools.channels.mavlink`
(``.tlog`` telemetry: the boot clock, battery and EFI messages) and :mod:`~logtools.channels.px4` (ULog topics);
:mod:`~logtools.channels.extraction` is the result they all fill. In the flow: readers -> channels ->
:mod:`logtools.dataset` (resampling to the grid, the Parquet file).
"""

from logtools.channels.extraction import Extraction, Series, unreset_counter, wrap_pi

# Each vendor's module is imported when first asked for (PEP 562), so reading a .bin never loads the tlog and ULog
# channels: the command line's start-up is part of what a user waits for on a small log.
_LAZY = {"extract_dataflash": "logtools.channels.ardupilot", "extract_tlog": "logtools.channels.mavlink",
         "extract_ulog": "logtools.channels.px4",
         **dict.fromkeys(("MONITOR_FUEL_FLOW", "MONITOR_FUEL_LEVEL_PWM", "MONITOR_FUEL_LEVEL_ANALOG",
                          "MONITOR_GENERATOR_ELEC", "MONITOR_GENERATOR_FUEL"), "logtools.channels.ardupilot_power")}

__all__ = ["Extraction", "Series", "unreset_counter", "wrap_pi", *_LAZY]


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'logtools.channels' has no attribute {name!r}")
