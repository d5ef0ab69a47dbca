"""The simulated vehicle's DataFlash flight log, in the rooms of its jobs:

- :mod:`~sitl.flightlog.recorder`: what the vehicle logs (:class:`FlightLog`: ATT, XKF1, POS, BAT, LOEG ... at each
  control period, as ArduCopter 4.6 with a hybrid unit logs them; :func:`write_log` for a whole flight at once);
- :mod:`~sitl.flightlog.layouts`: the message layouts (FMT + FMTU of each type), held to a real 4.6.2 log;
- :mod:`~sitl.flightlog.writer`: the ``.bin`` file (preamble, ids, FMT before first use, time-ordered merging,
  atomic on close), :class:`~sitl.flightlog.writer.DataFlashWriter` and its ``RecordBuffer``;
- :mod:`~sitl.flightlog.codec`: values to record bytes, one record or a vectorised block.

The byte-level facts (format characters with the ``M`` rule, units, multipliers, framing) are
:mod:`infra.dataflash`, which the reader in ``logtools.readers`` shares, so what we write is what we read. Importing
any of this loads numpy and the standard library only.
"""

from sitl.flightlog.recorder import FlightLog, write_log

__all__ = ["FlightLog", "write_log"]
