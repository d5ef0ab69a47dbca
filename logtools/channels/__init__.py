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

from logtools.channels.ardupilot import extract_dataflash
from logtools.channels.ardupilot_power import (MONITOR_FUEL_FLOW, MONITOR_FUEL_LEVEL_ANALOG, MONITOR_FUEL_LEVEL_PWM,
                                               MONITOR_GENERATOR_ELEC, MONITOR_GENERATOR_FUEL)
from logtools.channels.extraction import Extraction, Series, unreset_counter, wrap_pi
from logtools.channels.mavlink import extract_tlog
from logtools.channels.px4 import extract_ulog

__all__ = ["Extraction", "Series", "extract_dataflash", "extract_tlog", "extract_ulog", "unreset_counter",
           "wrap_pi", "MONITOR_FUEL_FLOW", "MONITOR_FUEL_LEVEL_PWM", "MONITOR_FUEL_LEVEL_ANALOG",
           "MONITOR_GENERATOR_ELEC", "MONITOR_GENERATOR_FUEL"]

