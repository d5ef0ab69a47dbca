"""A long synthetic hybrid-hexacopter DataFlash log for benchmarks (no public hybrid log exists).

What an ArduCopter 4.6 hybrid logs with a default bitmask, at its usual rates: ATT, XKF1 (two cores), POS, CTUN and
RCOU at 10 Hz, IMU at 25 Hz, GPS at 5 Hz, three BAT instances (flight pack, Generator-Elec, Generator-Fuel) at 10 Hz
and GEN at 1 Hz, about 9 kB per second of flight. Written in 10-minute slices so memory stays small for any length.
"""

from __future__ import annotations

import numpy as np

from sitl.flightlog.writer import DataFlashWriter

RATES_HZ = {"ATT": 10, "XKF1": 10, "POS": 10, "CTUN": 10, "RCOU": 10, "IMU": 25, "GPS": 5, "BAT": 10, "GEN": 1}


def _cols(layout, n, t_us, rng):
    cols = {}
    for name, ch in zip(layout.columns, layout.format):
        if name == "TimeUS":
            cols[name] = t_us
        elif ch in "fdg":
            cols[name] = rng.normal(0.0, 1.0, n).astype(np.float32)
        elif ch in "cC":
            cols[name] = np.round(rng.uniform(0, 100, n), 2)
        elif ch in "eEL":
            cols[name] = np.round(rng.uniform(0, 100, n), 2)
        elif ch in "nNZ":
            cols[name] = "x"
        else:
            cols[name] = rng.integers(0, 100, n)
    return cols


def write_long_log(path, hours: float, seed: int = 0) -> int:
    """Write ``hours`` of flight to ``path``; returns the number of records."""
    from sitl.flightlog.layouts import LAYOUTS

    rng = np.random.default_rng(seed)
    slice_s = 600
    total = int(hours * 3600)
    with DataFlashWriter(path) as w:
        w.message("ArduCopter V4.6.2 (1ebd4d99)", 1000)
        for k, v in (("BATT_MONITOR", 4), ("BATT2_MONITOR", 17), ("BATT3_MONITOR", 18), ("BATT_CAPACITY", 16000),
                     ("BATT3_CAPACITY", 100), ("AHRS_EKF_TYPE", 3), ("EK3_PRIMARY", 0), ("FRAME_CLASS", 2)):
            w.param(k, v)
        for s0 in range(0, total, slice_s):
            batches = []
            for name, hz in RATES_HZ.items():
                n = int(min(slice_s, total - s0) * hz)
                t_us = ((s0 + 10 + np.arange(n) / hz) * 1e6).astype(np.int64)
                if name in ("XKF1", "BAT"):
                    for inst in range(2 if name == "XKF1" else 3):
                        c = _cols(LAYOUTS[name], n, t_us + inst, rng)
                        c["C" if name == "XKF1" else "Inst"] = inst
                        batches.append((name, c))
                else:
                    batches.append((name, _cols(LAYOUTS[name], n, t_us, rng)))
            w.write_records_interleaved(batches)
        return w.records_written
