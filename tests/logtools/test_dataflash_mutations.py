"""Mutated real logs (truncated, bytes flipped, chunks spliced): no crash but the clean error, and every record that
survives decodes exactly as pymavlink's sequential reader decodes it.

pymavlink is run with its Python indexer (PYMAVLINK_FAST_INDEX=0): its Cython indexer ends the whole process on an
unknown message id, which a flipped byte easily produces, so it cannot be the reference for corrupt input.
"""

from __future__ import annotations

import contextlib
import io
import math
import os

import numpy as np
from hypothesis import HealthCheck, assume, given, settings, strategies as st

from infra.errors import LogError
from logtools.readers.dataflash import DataFlashLog
from logtools.readers.dataflash_walk import walk_vectorised
from tests.logpaths import small_log

SOURCES = {name: small_log(name).read_bytes() for name in ("amc_backend_log_80k.bin", "pymavlink_test.BIN")}
# The first 120 kB of a 3.6-era log: every FMT up front, then data.
SOURCES["beast_head"] = small_log("beast_sample.bin").read_bytes()[:120_000]


LAST_PYMAVLINK_FORMATS: dict = {}


def pymavlink_sequence(path):
    """(offset, name, dict or None) for every message pymavlink's sequential reader yields; None if pymavlink can't open."""
    from pymavlink import DFReader

    old = os.environ.get("PYMAVLINK_FAST_INDEX")
    os.environ["PYMAVLINK_FAST_INDEX"] = "0"
    sink = io.StringIO()
    try:
        with contextlib.redirect_stdout(sink), contextlib.redirect_stderr(sink):
            try:
                r = DFReader.DFReader_binary(str(path), zero_time_base=True)
            except Exception:
                return None
            out = []
            while True:
                try:
                    m = r.recv_msg()
                except Exception:
                    return None  # pymavlink itself fails part-way: nothing to compare against
                if m is None:
                    break
                try:
                    d = m.to_dict()
                except Exception:
                    d = None  # a corrupt FMT whose columns disagree with its format
                out.append((r.offset - m.fmt.len, m.get_type(), d))
            LAST_PYMAVLINK_FORMATS.clear()
            LAST_PYMAVLINK_FORMATS.update(r.formats)
            return out
    finally:
        if old is None:
            os.environ.pop("PYMAVLINK_FAST_INDEX", None)
        else:
            os.environ["PYMAVLINK_FAST_INDEX"] = old


def causal_prefix(ref):
    """pymavlink's records up to the first one whose FMT it had not yet yielded.

    pymavlink learns formats while opening the file, so it will decode a message id at a place before that id's FMT
    record (for instance three stray bytes ``A3 95 <id>`` at the start of a file become a record that swallows the
    following real FMT). We decode a record only after its FMT, as firmware writes them; from such a place on the two
    walks legitimately part, so only the prefix before it is compared. The same holds after an FMT that gives an id
    a new format string: pymavlink keeps unpacking that id with the first layout it saw (it caches one unpacker per
    id), we use the new one.
    """
    seen = {"FMT"}
    layout = {}
    for k, (_, name, d) in enumerate(ref):
        if name not in seen:
            return ref[:k]
        if name == "FMT" and d is not None:
            if set(d) != {"mavpackettype", "Type", "Length", "Name", "Format", "Columns"} or (
                    d["Type"] == 128 and (d["Name"], d["Length"], d["Format"]) != ("FMT", 89, "BBnNZ")):
                return ref[:k]  # a corrupt FMT redefined FMT itself, which we refuse (see dataflash._is_fmt_self)
            seen.add(d["Name"])
            if layout.setdefault(d["Type"], d["Format"]) != d["Format"]:
                return ref[:k + 1]
    return ref


def first_difference(ref, ours):
    for k, ((o1, n1, _), (o2, n2, _)) in enumerate(zip(ref, ours)):
        if (o1, n1) != (o2, n2):
            return k
    return None


def looks_ahead_at(record) -> bool:
    """True where pymavlink rejects an FMT because of what a later FMT/FMTU of the same id said.

    pymavlink copies the instance field of the id's format as learned while opening the file into each new FMT of
    that id, and drops the FMT if that column is missing from it. A corrupt FMT early in the file then vanishes
    because of the good one further on; we judge an FMT by its own bytes.
    """
    off, name, d = record
    if name != "FMT":
        return False
    later = LAST_PYMAVLINK_FORMATS.get(int(d["Type"]))
    cols = str(d["Columns"]).split(",")
    return later is not None and later.instance_field is not None and later.instance_field not in cols


def equal(a, b) -> bool:
    if isinstance(b, np.ndarray):
        return list(a) == b.tolist()
    b = b.item() if isinstance(b, np.generic) else b
    if isinstance(a, float) and math.isnan(a):
        return isinstance(b, float) and math.isnan(b)
    return a == b


def check(data: bytes, tmp_path):
    path = tmp_path / "m.bin"
    path.write_bytes(data)
    try:
        with DataFlashLog(path) as log:
            ours = log.records()
            fast = log._walk.offsets.copy()
        with DataFlashLog(path, vectorised=False) as log:
            assert np.array_equal(fast, log._walk.offsets), "vectorised and sequential walks disagree"
            small = walk_vectorised(log._buf, block=997)  # many block boundaries, records across them
            assert small is not None and np.array_equal(small.offsets, fast)
    except LogError as e:
        assert str(path) in e.line() and "\n" not in e.line()
        ours = []
    ref = pymavlink_sequence(path)
    if ref is None:
        return
    ref = causal_prefix(ref)
    k = first_difference(ref, ours)
    if k is not None and looks_ahead_at(ours[k]):
        ref, ours = ref[:k], ours[:k]
    if len(ref) < len(ours):
        ours = ours[:len(ref)]
    assert [(o, n) for o, n, _ in ref] == [(o, n) for o, n, _ in ours], "record sequence differs from pymavlink"
    for (_, name, d), (off, _, mine) in zip(ref, ours):
        if d is None:
            continue
        for k, v in d.items():
            if k == "mavpackettype":
                continue
            if k not in mine:
                # A corrupt FMT with an empty or repeated column name: we name such fields _fN.
                assert k == "" or any(m.startswith("_f") for m in mine), (name, k, list(mine))
                continue
            if True:
                assert equal(v, mine[k]), f"{name}.{k} at {off}: {mine[k]!r} vs pymavlink {v!r}"


source = st.sampled_from(sorted(SOURCES))
# Derandomized (the same examples every run, so CI is repeatable); HYBRID_UAV_EXPLORE=1 HYBRID_UAV_EXAMPLES=1000
# explores new ones.
SETTINGS = dict(max_examples=int(os.environ.get("HYBRID_UAV_EXAMPLES", "40")), deadline=None,
                derandomize="HYBRID_UAV_EXPLORE" not in os.environ,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


@settings(**SETTINGS)
@given(name=source, frac=st.floats(0.0, 1.0))
def test_truncated_anywhere(name, frac, tmp_path):
    data = SOURCES[name]
    check(data[: int(frac * len(data))], tmp_path)


@settings(**SETTINGS)
@given(name=source, flips=st.lists(st.tuples(st.floats(0.0, 1.0), st.integers(1, 255)), min_size=1, max_size=12))
def test_flipped_bytes(name, flips, tmp_path):
    data = bytearray(SOURCES[name])
    for where, mask in flips:
        data[min(int(where * len(data)), len(data) - 1)] ^= mask
    check(bytes(data), tmp_path)


@settings(**SETTINGS)
@given(name=source, a=st.floats(0, 1), b=st.floats(0, 1), n=st.integers(1, 4000), cut=st.booleans())
def test_spliced(name, a, b, n, cut, tmp_path):
    data = SOURCES[name]
    i, j = int(a * len(data)), int(b * len(data))
    if cut:  # a chunk lost
        mutated = data[:i] + data[i + n:]
    else:  # a chunk of the log repeated elsewhere (as in a badly joined download)
        mutated = data[:j] + data[i:i + n] + data[j:]
    check(mutated, tmp_path)


@settings(**SETTINGS)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 20000))
def test_random_bytes_never_crash(seed, n, tmp_path):
    rng = np.random.default_rng(seed)
    data = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
    path = tmp_path / "r.bin"
    path.write_bytes(data)
    try:
        with DataFlashLog(path) as log:
            log.records()
    except LogError:
        pass


def test_stray_bytes_between_records_are_skipped(tmp_path):
    data = SOURCES["amc_backend_log_80k.bin"]
    with DataFlashLog(small_log("amc_backend_log_80k.bin")) as log:
        offs = log._walk.offsets
        cut = int(offs[len(offs) // 2])
        n_before = log.counts()
    mutated = data[:cut] + b"\x00\xa3\x17junk" + data[cut:]
    path = tmp_path / "s.bin"
    path.write_bytes(mutated)
    with DataFlashLog(path) as log:
        assert log.counts() == n_before
        assert log.skipped_bytes >= 7
    check(mutated, tmp_path)
