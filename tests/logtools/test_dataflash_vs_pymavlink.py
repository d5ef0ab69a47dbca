"""The DataFlash reader agrees with pymavlink's DFReader on every record of every fixture log, value for value."""

from __future__ import annotations

import math

import numpy as np
import pytest

from logtools.readers.dataflash import DataFlashLog
from logtools.readers.dataflash_walk import walk_vectorised
from tests.logpaths import LARGE_BIN, SMALL_BIN, any_log
from tests.pymavlink_ref import pymavlink_records


def same_value(ref, ours) -> bool:
    if isinstance(ours, np.ndarray) and ours.ndim == 1:
        return list(ref) == ours.tolist()
    ours = ours.item() if isinstance(ours, np.generic) else ours
    if isinstance(ref, float) and math.isnan(ref):
        return isinstance(ours, float) and math.isnan(ours)
    # Same kind (an int stays an int, a float a float) and the same value, bit for bit.
    return isinstance(ours, type(ref)) and ref == ours


def assert_same_records(path, ref, ours):
    assert len(ours) == len(ref), f"{path}: {len(ours)} records, pymavlink {len(ref)}"
    for k, ((rname, rd), (off, name, d)) in enumerate(zip(ref, ours)):
        assert name == rname, f"{path} record {k} at {off}: {name} vs pymavlink {rname}"
        for field, rv in rd.items():
            if field == "mavpackettype":
                continue
            assert same_value(rv, d[field]), f"{path} {name}.{field} at offset {off}: {d[field]!r} vs pymavlink {rv!r}"


@pytest.mark.parametrize("name", SMALL_BIN + LARGE_BIN)
def test_every_record_equals_pymavlink(name):
    path = any_log(name)
    ref = pymavlink_records(path, fast_index=True)
    with DataFlashLog(path) as log:
        ours = log.records()
        counts = log.counts()
    assert_same_records(path, ref, ours)
    ref_counts = {}
    for n, _ in ref:
        ref_counts[n] = ref_counts.get(n, 0) + 1
    assert counts == dict(sorted(ref_counts.items()))


@pytest.mark.parametrize("name", SMALL_BIN + LARGE_BIN)
def test_vectorised_walk_equals_sequential_walk(name):
    path = any_log(name)
    with DataFlashLog(path) as fast, DataFlashLog(path, vectorised=False) as slow:
        assert np.array_equal(fast._walk.offsets, slow._walk.offsets)
        assert fast.counts() == slow.counts()
        assert fast.truncated == slow.truncated
        # Block boundaries inside records, FMT tables and the truncated tail.
        for block in ((89, 1000, 65536) if slow.size_bytes < 200_000 else (65536,)):
            w = walk_vectorised(slow._buf, block=block)
            assert np.array_equal(w.offsets, slow._walk.offsets) and np.array_equal(w.fmt_index, fast._walk.fmt_index)


# Reference counts published with the fixtures (MANIFEST.md), as pymavlink counts them.
MANIFEST_COUNTS = {
    "beast_sample.bin": {"ATT": 728, "NKF1": 728, "PARM": 843, "FMT": 141, "FMTU": 141, "MULT": 14, "UNIT": 30},
    "spark404_log.bin": {"ATT": 504, "CURR": 503, "NKF1": 504, "PARM": 797, "FMT": 129},
    "pymavlink_test.BIN": {"ATT": 24, "BAT": 8, "NKF1": 24, "PARM": 809, "FMT": 132},
    "amc_backend_log_80k.bin": {"ATT": 5, "BAT": 4, "XKF1": 10, "FMT": 184, "FMTU": 214, "PARM": 1077, "UNIT": 37},
    "dronekit_log171.bin": {"ATT": 2383, "CURR": 2384, "EKF1": 2383, "IMU": 11916, "RCOU": 11916, "FMT": 72},
}


@pytest.mark.parametrize("name", sorted(MANIFEST_COUNTS))
def test_counts_match_manifest(name):
    with DataFlashLog(any_log(name)) as log:
        counts = log.counts()
    for msg, n in MANIFEST_COUNTS[name].items():
        assert counts.get(msg) == n, (msg, counts.get(msg), n)


def test_truncated_tail_is_dropped():
    # pymavlink_test.BIN is cut at 64 KiB in the middle of a record.
    with DataFlashLog(any_log("pymavlink_test.BIN")) as log:
        assert log.truncated
        last = int(log._walk.offsets[-1])
        f = log._walk.formats[int(log._walk.fmt_index[-1])]
        assert last + f.length <= log.size_bytes < last + f.length + FMT_MAX


FMT_MAX = 256
