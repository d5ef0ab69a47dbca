"""The tlog reader on damaged and hostile input: frames with a bad CRC or an unknown id dropped in step; a missing
file, a directory, an empty file, random bytes, a DataFlash log and an unknown dialect refused with ``LogError``;
logs cut at seeded points losing only the cut frame (pymavlink's end offsets the reference). The vectorised walk is
also held to the plain sequential statement of the walk rules on damaged copies of a real log, on records whose
times share no prefix, and on two logs concatenated.
"""

from __future__ import annotations

import collections

import numpy as np
import pytest

from infra.errors import LogError
from logtools.readers import mavlink_dialect, tlog_walk
from logtools.readers.tlog import TlogLog
from tests.logpaths import SMALL_BIN, SMALL_TLOG, any_log
from tests.logtools.tlog_reference import _mav, _TlogWriter, pymavlink_messages, pymavlink_reference


# -- damaged frames in a synthetic log ---------------------------------------------------------------------------------
def test_bad_crc_and_unknown_id_frames_are_dropped_in_step(tmp_path):
    path = tmp_path / "damaged.tlog"
    w = _TlogWriter(path)
    mav2, mav = _mav(w)
    frames = []
    for k in range(6):
        msg = mav2.MAVLink_generator_status_message(4, 6000 + k, 1.0, 2.0, 3.0, 50.0, 40, 0.0, 60, k, 100)
        frames.append(bytearray(msg.pack(mav)))
        mav.seq = (mav.seq + 1) % 256
    frames[1][14] ^= 0x40  # a payload bit: the CRC no longer matches
    frames[3][7:10] = (0xABCDEF).to_bytes(3, "little")  # an id no dialect has
    for f in frames:
        w.write(f)
    w.close()
    ref = [m.get_type() for m in pymavlink_messages(path)]
    assert ref.count("BAD_DATA") == 1 and ref.count("UNKNOWN_11259375") == 1
    with TlogLog(path) as log:
        assert log.counts() == {"GENERATOR_STATUS": 4}
        assert log.bad_frames == 2
        assert log.read("GENERATOR_STATUS").columns["generator_speed"].tolist() == [6000, 6002, 6004, 6005]


# -- bad input ---------------------------------------------------------------------------------------------------------
def test_missing_file(tmp_path):
    with pytest.raises(LogError, match="no such file"):
        TlogLog(tmp_path / "nope.tlog").open()


def test_directory(tmp_path):
    with pytest.raises(LogError, match="directory"):
        TlogLog(tmp_path).open()


def test_empty_file(tmp_path):
    p = tmp_path / "empty.tlog"
    p.write_bytes(b"")
    with pytest.raises(LogError, match="empty"):
        TlogLog(p).open()


@pytest.mark.parametrize("seed,size", [(0, 100), (1, 10_000), (2, 1_000_000)])
def test_random_bytes(tmp_path, seed, size):
    p = tmp_path / "random.tlog"
    p.write_bytes(np.random.default_rng(seed).integers(0, 256, size, dtype=np.uint8).tobytes())
    with pytest.raises(LogError, match="not a MAVLink telemetry log"):
        TlogLog(p).open()


@pytest.mark.parametrize("name", SMALL_BIN)
def test_dataflash_log_is_not_a_tlog(name):
    with pytest.raises(LogError, match="not a MAVLink telemetry log"):
        TlogLog(any_log(name)).open()


def test_unknown_dialect():
    with pytest.raises(LogError, match="dialect"):
        TlogLog(any_log("uavlogviewer_vtol.tlog"), dialect="no_such_dialect").open()


def test_constructor_does_no_io(tmp_path):
    log = TlogLog(tmp_path / "does-not-exist.tlog")
    with pytest.raises(RuntimeError):
        log.counts()


def test_truncated_logs_drop_only_the_cut_frame(tmp_path):
    """Cut at seeded points: every message that ends before the cut is read, nothing else, and the only error is
    LogError (when no complete frame is left). pymavlink's own end offsets are the reference."""
    src = any_log("uavlogviewer_vtol.tlog")
    data = src.read_bytes()
    _, _, ends = pymavlink_reference(str(src))
    rng = np.random.default_rng(11)
    cuts = sorted(set(rng.integers(1, 40_000, 12).tolist() + rng.integers(1, len(data), 6).tolist() + [9, 50]))
    boundary = [e for _, e in ends]
    for cut in cuts:
        p = tmp_path / f"cut_{cut}.tlog"
        p.write_bytes(data[:cut])
        expected = collections.Counter(t for t, e in ends if e <= cut)
        last_end = max([e for e in boundary if e <= cut], default=0)
        try:
            with TlogLog(p) as log:
                counts = log.counts()
                bad = log.bad_frames
        except LogError:
            assert not expected, cut
            continue
        assert counts == dict(sorted(expected.items())), cut
        # the cut frame is counted as dropped when its marker made it into the file
        assert bad == (1 if cut - last_end > tlog_walk.TIME_BYTES else 0), cut


# -- the vectorised walk against the rules stated sequentially ---------------------------------------------------------
def _same_walk(data: bytes) -> None:
    buf = np.frombuffer(data, np.uint8)
    dia = mavlink_dialect.dialect()
    fr, valid, _, walk = tlog_walk.walk_vectorised(buf, dia)
    records, ref_valid, ref_truncated = tlog_walk.walk_sequential(buf, dia)
    assert fr.pos.tolist() == records
    assert valid.tolist() == ref_valid
    assert walk.truncated == ref_truncated


@pytest.mark.parametrize("name", SMALL_TLOG + ["dronekit_python_flight.tlog"])
def test_vectorised_walk_equals_sequential_walk(name):
    _same_walk(any_log(name).read_bytes())


def _mutations(data: bytes, rng: np.random.Generator):
    """Damaged copies of a log: flipped bytes, inserted junk, deleted spans, runs of markers, cut heads and tails."""
    for kind in range(36):
        a = bytearray(data)
        k = int(rng.integers(len(a)))
        if kind % 6 == 0:
            for _ in range(20):
                a[int(rng.integers(len(a)))] = int(rng.integers(256))
        elif kind % 6 == 1:
            a[k:k] = rng.integers(0, 256, int(rng.integers(1, 600)), dtype=np.uint8).tobytes()
        elif kind % 6 == 2:
            del a[k:k + int(rng.integers(1, 300))]
        elif kind % 6 == 3:
            a = a[:k + 1]
        elif kind % 6 == 4:
            a[k:k] = bytes([int(rng.choice([0xFE, 0xFD]))]) * int(rng.integers(1, 60))
        else:
            a = a[int(rng.integers(0, 3000)):]
        yield bytes(a)


def test_vectorised_walk_equals_sequential_walk_on_damaged_logs():
    data = any_log("uavlogviewer_vtol.tlog").read_bytes()[:120_000]
    for mutated in _mutations(data, np.random.default_rng(3)):
        _same_walk(mutated)


def test_walk_does_not_depend_on_timestamps():
    """Records whose times share no prefix (the fast path's filter misses them all) are still all found."""
    data = bytearray(any_log("uavlogviewer_vtol.tlog").read_bytes()[:60_000])
    buf = np.frombuffer(bytes(data), np.uint8)
    fr, valid, _, _ = tlog_walk.walk_vectorised(buf, mavlink_dialect.dialect())
    rng = np.random.default_rng(5)
    for p in fr.pos.tolist():
        data[p:p + 8] = rng.integers(0, 256, 8, dtype=np.uint8).tobytes()
    _same_walk(bytes(data))
    fr2, valid2, _, _ = tlog_walk.walk_vectorised(np.frombuffer(bytes(data), np.uint8), mavlink_dialect.dialect())
    assert fr2.pos.tolist() == fr.pos.tolist() and valid2.tolist() == valid.tolist()


def test_concatenated_logs_resynchronise(tmp_path):
    """A log whose last frame is cut, with a whole log appended: the cut frame swallows the start of the second copy,
    the walk resynchronises on the next good frame, and only frames overlapping the seam are lost."""
    whole = any_log("uavlogviewer_vtol.tlog").read_bytes()
    joined = whole[:-7] + whole
    p = tmp_path / "joined.tlog"
    p.write_bytes(joined)
    with TlogLog(any_log("uavlogviewer_vtol.tlog")) as one, TlogLog(p) as two:
        c1, c2 = one.counts(), two.counts()
        assert two.bad_frames >= 1
    lost = sum(2 * c1[k] - c2.get(k, 0) for k in c1)
    assert 1 <= lost <= 3
    _same_walk(joined)
