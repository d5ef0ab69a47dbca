"""The tlog reader agrees with pymavlink's tlog reader: same messages, same values, same timestamps.

pymavlink is the reference for what a tlog contains. Each fixture log is parsed by it once (cached) and compared with
:class:`TlogLog`; synthetic logs written with pymavlink's own encoder cover what no public log has (MAVLink 2 hybrid
messages, signing, truncated payloads, every message of the dialect); the CRC, the text fields and the message layouts
are pymavlink's. Damaged and hostile input (bad frames, cut and concatenated logs, not a tlog at all) is in
test_tlog_damaged.py; the reference and the writer in tlog_reference.py.
"""

from __future__ import annotations

import collections
import importlib
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from logtools.readers import mavlink_dialect, tlog_walk
from logtools.readers.tlog import decode_chars
from logtools.readers.tlog import TlogLog, TlogTable
from tests.logpaths import LARGE_TLOG, SMALL_TLOG, any_log
from tests.logtools.tlog_reference import (COMPARED, _mav, _mavlink, _TlogWriter, pymavlink_messages,
                                           pymavlink_reference)

ALL_TLOG = SMALL_TLOG + LARGE_TLOG

# Reference counts published with the fixtures (MANIFEST.md, pymavlink 2.4.50 mavlogfile, ardupilotmega), BAD_DATA
# left out: those are not messages.
MANIFEST_COUNTS = {
    "pymavlink_swift_flight.tlog": dict(
        AHRS=6221, AHRS2=6280, ATTITUDE=6292, COMMAND_ACK=9, COMMAND_LONG=10, EKF_STATUS_REPORT=6278,
        FENCE_STATUS=6338, GLOBAL_POSITION_INT=6304, GPS_RAW_INT=6338, HEARTBEAT=4710, HWSTATUS=6224,
        LOCAL_POSITION_NED=1783, MEMINFO=6348, MISSION_ACK=1, MISSION_CLEAR_ALL=1, MISSION_CURRENT=6345,
        MOUNT_STATUS=6284, NAV_CONTROLLER_OUTPUT=6340, PARAM_REQUEST_LIST=1, PARAM_VALUE=491, POWER_STATUS=6361,
        RADIO=2410, RADIO_STATUS=2410, RAW_IMU=6345, RC_CHANNELS=6265, RC_CHANNELS_RAW=6300, REQUEST_DATA_STREAM=163,
        SCALED_IMU2=6348, SCALED_PRESSURE=6354, SENSOR_OFFSETS=574, SERVO_OUTPUT_RAW=6298, SET_MODE=1, STATUSTEXT=66,
        SYSTEM_TIME=6226, SYS_STATUS=6364, TERRAIN_REPORT=6270, VFR_HUD=6225, VIBRATION=6273),
    "dronekit_python_flight.tlog": dict(
        AHRS=2814, AHRS2=2828, ATTITUDE=2829, COMMAND_ACK=2, COMMAND_LONG=4, EKF_STATUS_REPORT=2824,
        FENCE_STATUS=2859, GLOBAL_POSITION_INT=2833, GPS_RAW_INT=2858, HEARTBEAT=2421, HWSTATUS=2813,
        LOCAL_POSITION_NED=1161, MEMINFO=2861, MISSION_CURRENT=2860, MOUNT_STATUS=2825, NAV_CONTROLLER_OUTPUT=2858,
        PARAM_REQUEST_READ=290, PARAM_VALUE=497, POWER_STATUS=2869, RADIO=1370, RADIO_STATUS=1370, RAW_IMU=2856,
        RC_CHANNELS=2832, RC_CHANNELS_RAW=2831, REQUEST_DATA_STREAM=92, SCALED_IMU2=2852, SCALED_PRESSURE=2855,
        SENSOR_OFFSETS=260, SERVO_OUTPUT_RAW=2831, STATUSTEXT=25, SYSTEM_TIME=2812, SYS_STATUS=2868,
        TERRAIN_REPORT=2675, VFR_HUD=2815, VIBRATION=2827),
    "uavlogviewer_vtol.tlog": dict(
        AHRS=810, AHRS2=889, AHRS3=888, AIRSPEED_AUTOCAL=81, ATTITUDE=888, AUTOPILOT_VERSION=1, COMMAND_ACK=6,
        EKF_STATUS_REPORT=812, GLOBAL_POSITION_INT=807, GPS_RAW_INT=799, HEARTBEAT=199, HOME_POSITION=6,
        HWSTATUS=810, LOCAL_POSITION_NED=807, MEMINFO=796, MISSION_ACK=1, MISSION_COUNT=1, MISSION_CURRENT=798,
        MISSION_ITEM=260, MISSION_ITEM_INT=10, MISSION_ITEM_REACHED=2, NAV_CONTROLLER_OUTPUT=797, PARAM_VALUE=1147,
        POSITION_TARGET_GLOBAL_INT=795, POWER_STATUS=797, RAW_IMU=795, RC_CHANNELS=798, RC_CHANNELS_RAW=798,
        SCALED_IMU2=796, SCALED_PRESSURE=794, SENSOR_OFFSETS=72, SERVO_OUTPUT_RAW=797, SIMSTATE=889, STATUSTEXT=10,
        SYSTEM_TIME=811, SYS_STATUS=796, TERRAIN_REPORT=812, TIMESYNC=19, VFR_HUD=878, VIBRATION=812, WIND=810),
    "pymavlink_battery_status.tlog": dict(BATTERY_STATUS=1),
}
# Frames stepped over but dropped. dronekit_python_flight: 1314 frames with id 142 that fail the CRC under this
# dialect (pymavlink reports the same 1314 as BAD_DATA; a 5-byte payload does not fit RESOURCE_REQUEST, presumably an
# older message used that id) and a last frame cut by the end of the file; swift_flight: a cut last frame;
# battery_status: none (its 14 trailing bytes hold no frame marker; pymavlink reports them as one BAD_DATA).
BAD_FRAMES = {"pymavlink_swift_flight.tlog": 1, "dronekit_python_flight.tlog": 1315, "uavlogviewer_vtol.tlog": 0,
              "pymavlink_battery_status.tlog": 0}


def assert_column_equals(name: str, field: str, ours: np.ndarray, ref: list) -> None:
    """Value for value, exactly (NaN equals NaN), and of the kind pymavlink gives (str, integer, float)."""
    assert len(ours) == len(ref), (name, field)
    if ours.dtype == object:  # char[N]
        assert all(isinstance(v, str) for v in ours), (name, field)
        assert ours.tolist() == ref, (name, field)
    elif ours.dtype.kind == "f":
        assert np.array_equal(ours.astype(np.float64), np.array(ref, dtype=np.float64), equal_nan=True), (name, field)
    else:
        assert ours.dtype.kind in "iu", (name, field, ours.dtype)
        assert ours.tolist() == ref, (name, field)


def assert_table_equals_messages(table: TlogTable, msgs: list) -> None:
    """A table equals pymavlink's decoded messages of its type (attributes, header ids), in order."""
    assert len(table) == len(msgs)
    fields = msgs[0].get_fieldnames() if msgs else []
    assert list(table.columns) == list(fields)
    for f in fields:
        assert_column_equals(table.name, f, table.columns[f], [getattr(m, f) for m in msgs])
    assert table.sysid.tolist() == [m.get_srcSystem() for m in msgs]
    assert table.compid.tolist() == [m.get_srcComponent() for m in msgs]


# -- fixture logs ------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ALL_TLOG)
def test_counts_equal_pymavlink_and_manifest(name):
    path = any_log(name)
    ref_counts, _, _ = pymavlink_reference(str(path))
    with TlogLog(path) as log:
        counts = log.counts()
        assert log.bad_frames == BAD_FRAMES[name]
        assert log.size_bytes == path.stat().st_size
    assert counts == ref_counts
    assert counts == dict(sorted(MANIFEST_COUNTS[name].items()))
    assert list(counts) == sorted(counts)
    # mavutil's own default dialect ("all") is a superset with the same definitions: same messages here.
    with TlogLog(path, dialect="all") as log:
        assert log.counts() == counts


@pytest.mark.parametrize("name", ALL_TLOG)
def test_values_and_timestamps_equal_pymavlink(name):
    path = any_log(name)
    _, ref, _ = pymavlink_reference(str(path))
    with TlogLog(path) as log:
        seen = 0
        for mtype in COMPARED:
            table = log.read(mtype)
            rows = ref.get(mtype, [])
            if table is None:
                assert not rows, mtype
                continue
            seen += 1
            assert table.name == mtype and len(table) == len(rows)
            assert table.timestamp_us.dtype == np.int64
            assert table.sysid.dtype == np.uint8 and table.compid.dtype == np.uint8
            # pymavlink keeps the tlog time as float seconds; back in µs it must round to ours exactly.
            assert table.timestamp_us.tolist() == [round(r[0] * 1e6) for r in rows], mtype
            assert table.sysid.tolist() == [r[1] for r in rows]
            assert table.compid.tolist() == [r[2] for r in rows]
            assert list(table.columns) == list(rows[0][3])
            for field in rows[0][3]:
                assert_column_equals(mtype, field, table.columns[field], [r[3][field] for r in rows])
        assert seen >= 1


def test_wire_types_and_arrays_on_a_real_log():
    with TlogLog(any_log("uavlogviewer_vtol.tlog")) as log:
        hb = log.read("HEARTBEAT")
        gps = log.read("GPS_RAW_INT")
        servo = log.read("SERVO_OUTPUT_RAW")
        params = log.read("PARAM_VALUE")
        assert log.read("GENERATOR_STATUS") is None
        assert log.read("NOT_A_MESSAGE") is None
        assert log.mavlink_versions == {1}
    assert hb.msgid == 0 and hb.columns["custom_mode"].dtype == np.uint32 and hb.columns["type"].dtype == np.uint8
    assert gps.columns["lat"].dtype == np.int32 and gps.columns["time_usec"].dtype == np.uint64
    assert servo.columns["servo1_raw"].dtype == np.uint16
    assert params.columns["param_id"].dtype == object and isinstance(params.columns["param_id"][0], str)
    assert np.all(np.diff(hb.timestamp_us) >= 0)


# -- synthetic MAVLink 2 logs ------------------------------------------------------------------------------------------
def write_hybrid_log(path) -> dict:
    """GENERATOR_STATUS, EFI_STATUS and BATTERY_STATUS (one signed), values chosen to exercise the decoder:
    NaN and "n/a" sentinels, payload truncation of trailing zeros, extensions, arrays, a second system."""
    w = _TlogWriter(path)
    mav2, mav = _mav(w)
    nan = float("nan")
    expect = collections.defaultdict(list)
    for k in range(5):
        gen = dict(status=4 | 8 | (2097152 if k == 0 else 0), generator_speed=6000 + k if k != 3 else 65535,
                   battery_current=-3.5 + k, load_current=21.25, power_generated=1040.0 + k,
                   bus_voltage=50.4, rectifier_temperature=55 if k != 2 else 32767, bat_current_setpoint=nan,
                   generator_temperature=0 if k % 2 else 80,  # 0 is the last wire field: the payload gets cut
                   runtime=3600 * k, time_until_maintenance=-1 if k == 4 else 180000)
        mav.send(mav2.MAVLink_generator_status_message(**gen))
        expect["GENERATOR_STATUS"].append(gen)
        efi = dict(health=1, ecu_index=0.0, rpm=6000.0 + k, fuel_consumed=12.5 * k, fuel_flow=9.75, engine_load=61.0,
                   throttle_position=44.0, spark_dwell_time=nan, barometric_pressure=101.3,
                   intake_manifold_pressure=88.0, intake_manifold_temperature=31.0, cylinder_head_temperature=140.0,
                   ignition_timing=12.0, injection_time=2.5, exhaust_gas_temperature=903.15, throttle_out=45.0,
                   pt_compensation=0.0,
                   ignition_voltage=0.0 if k < 2 else 13.8,  # extensions: absent from the frame while zero
                   fuel_pressure=0.0 if k < 3 else 300.0)
        mav.send(mav2.MAVLink_efi_status_message(**efi))
        expect["EFI_STATUS"].append(efi)
        for inst in range(2):
            bat = dict(id=inst, battery_function=1, type=1 if inst == 0 else 0, temperature=2500 + k,
                       voltages=[4150 - k, 4149, 4151, 4148, 4150, 4152] + [65535] * 4,  # 65535: no cell
                       current_battery=-1 if inst else 1234, current_consumed=100 * k, energy_consumed=-1,
                       battery_remaining=90 - k, time_remaining=0 if k < 4 else 5400, charge_state=1,
                       voltages_ext=[0, 0, 0, 0] if k else [1, 2, 3, 4], mode=0, fault_bitmask=0)
            signed = k == 2 and inst == 1
            if signed:  # one signed frame: 13 more bytes after the CRC, flagged in incompat_flags
                mav.signing.secret_key = bytes(range(32))
                mav.signing.link_id = 3
                mav.signing.timestamp = 123456789
                mav.signing.sign_outgoing = True
            mav.send(mav2.MAVLink_battery_status_message(**bat))
            if signed:
                mav.signing.sign_outgoing = False
            expect["BATTERY_STATUS"].append(bat)
    # A second vehicle, so that sysid/compid columns mean something.
    mav_b = mav2.MAVLink(w, srcSystem=42, srcComponent=200)
    gen = dict(expect["GENERATOR_STATUS"][0])
    mav_b.send(mav2.MAVLink_generator_status_message(**gen))
    expect["GENERATOR_STATUS"].append(gen)
    w.close()
    return expect


def test_synthetic_hybrid_log_decodes_exactly(tmp_path):
    path = tmp_path / "hybrid.tlog"
    expect = write_hybrid_log(path)
    ref = pymavlink_messages(path)
    with TlogLog(path) as log:
        assert log.counts() == {"BATTERY_STATUS": 10, "EFI_STATUS": 5, "GENERATOR_STATUS": 6}
        assert log.bad_frames == 0
        assert log.mavlink_versions == {2}
        tables = {n: log.read(n) for n in expect}
    for name, rows in expect.items():
        table = tables[name]
        assert_table_equals_messages(table, [m for m in ref if m.get_type() == name])
        for field in rows[0]:
            want = [r[field] for r in rows]
            got = table.columns[field]
            if got.dtype.kind == "f":  # written as float32 on the wire
                assert np.array_equal(got, np.array(want, dtype=np.float32), equal_nan=True), (name, field)
            else:
                assert got.tolist() == want, (name, field)
    gen = tables["GENERATOR_STATUS"]
    assert gen.columns["status"].dtype == np.uint64 and gen.columns["rectifier_temperature"].dtype == np.int16
    assert gen.sysid.tolist() == [1] * 5 + [42] and gen.compid.tolist() == [1] * 5 + [200]
    assert tables["BATTERY_STATUS"].columns["voltages"].shape == (10, 10)
    assert tables["BATTERY_STATUS"].columns["voltages_ext"].shape == (10, 4)
    # tlog times: one record every 20 ms from t0, in write order
    t = np.concatenate([tables[n].timestamp_us for n in tables])
    assert sorted(t.tolist()) == [1_700_000_000_000_000 + 20_000 * i for i in range(21)]


def test_signed_frame_is_read(tmp_path):
    path = tmp_path / "hybrid.tlog"
    write_hybrid_log(path)
    data = path.read_bytes()
    signed = [m for m in pymavlink_messages(path) if m.get_header().incompat_flags & 1]
    assert len(signed) == 1 and len(signed[0].get_msgbuf()) == 10 + signed[0].get_header().mlen + 2 + 13
    assert bytes(signed[0].get_msgbuf()) in data
    with TlogLog(path) as log:
        bat = log.read("BATTERY_STATUS")
    assert bat.columns["id"].tolist() == [0, 1] * 5


def _example_value(ftype: str, rng: np.random.Generator, n: int):
    """A value of one MAVLink field type (``n`` > 0 for arrays), covering the type's range."""
    if ftype == "char":
        n = max(n, 1)  # a lone char is packed as one byte
        raw = bytes(rng.integers(32, 127, n, dtype=np.uint8))
        if n > 3:  # a non-ASCII byte and an early NUL with junk after it, both as pymavlink must handle them
            raw = raw[:1] + b"\xe9" + raw[2:n - 2] + b"\x00" + raw[-1:]
        return raw
    if ftype in ("float", "double"):
        v = rng.normal(0, 1e3, max(n, 1))
        out = [float(np.float32(x)) for x in v] if ftype == "float" else [float(x) for x in v]
    else:
        dt = np.dtype(ftype.replace("_t", ""))
        lo, hi = np.iinfo(dt).min, np.iinfo(dt).max
        out = [int(x) for x in rng.integers(lo, hi, max(n, 1), dtype=dt, endpoint=True)]
    return out if n else out[0]


def _message_args(cls, rng: np.random.Generator, zero: bool) -> list:
    """Constructor arguments (definition order) for a message class; ``zero`` leaves all but the first field 0."""
    alen = dict(zip(cls.ordered_fieldnames, cls.array_lengths))
    args = []
    for i, (fname, ftype) in enumerate(zip(cls.fieldnames, cls.fieldtypes)):
        v = _example_value(ftype, rng, alen[fname])
        if zero and i:
            v = b"\x00" * max(alen[fname], 1) if ftype == "char" else ([0] * alen[fname] if alen[fname] else 0)
        args.append(v)
    return args


@pytest.mark.parametrize("dialect_name", ["ardupilotmega", "all"])
def test_every_message_of_the_dialect_round_trips(tmp_path, dialect_name):
    """One message of every type in the dialect (plus an all-zero one, cut to a 1-byte MAVLink 2 payload, and a
    MAVLink 1 copy where the id fits), encoded by pymavlink, decodes to exactly what pymavlink decodes.

    ("all" is the dialect mavutil uses unless MAVLINK_DIALECT says otherwise: ardupilotmega plus 52 messages.)"""
    mav2 = importlib.import_module(f"pymavlink.dialects.v20.{dialect_name}")
    rng = np.random.default_rng(7)
    path = tmp_path / "all.tlog"
    w = _TlogWriter(path)
    mav = mav2.MAVLink(w, srcSystem=7, srcComponent=190)
    ids = sorted(mav2.mavlink_map)
    # MAVLink 1 frames first: pymavlink's stream parser loses sync on a MAVLink 1 frame shorter than 12 bytes that
    # follows a MAVLink 2 frame (see test_short_v1_frame_after_v2_frame), and this test compares against it.
    for mid in ids:
        if mid < 256:
            cls = mav2.mavlink_map[mid]
            mav.send(cls(*_message_args(cls, rng, zero=False)), force_mavlink1=True)
    for mid in ids:
        cls = mav2.mavlink_map[mid]
        mav.send(cls(*_message_args(cls, rng, zero=False)))
        mav.send(cls(*_message_args(cls, rng, zero=True)))
    w.close()
    ref = pymavlink_messages(path)
    by_type = collections.defaultdict(list)
    for m in ref:
        by_type[m.get_type()].append(m)
    assert "BAD_DATA" not in by_type
    with TlogLog(path, dialect=dialect_name) as log:
        assert log.bad_frames == 0
        assert log.mavlink_versions == {1, 2}
        assert log.counts() == {k: len(v) for k, v in sorted(by_type.items())}
        for name, msgs in by_type.items():
            assert_table_equals_messages(log.read(name), msgs)


def test_short_v1_frame_after_v2_frame(tmp_path):
    """A MAVLink 1 frame of under 12 bytes right after a MAVLink 2 frame is read like any other.

    (pymavlink 2.4.50 reads at least 12 bytes for the frame after a MAVLink 2 one, so it takes the first byte of the
    next record's timestamp into this frame, then misreads what follows as BAD_DATA.)"""
    mav2 = _mavlink()

    path = tmp_path / "mixed.tlog"
    w = _TlogWriter(path)
    mav = mav2.MAVLink(w, srcSystem=1, srcComponent=1)
    for k in range(3):
        mav.send(mav2.MAVLink_heartbeat_message(2, 3, 81, k, 4, 3))
        mav.send(mav2.MAVLink_param_request_list_message(1, 1), force_mavlink1=True)  # 2-byte payload
        mav.send(mav2.MAVLink_system_time_message(1_700_000_000_000_000 + k, 1000 * k))
    w.close()
    with TlogLog(path) as log:
        assert log.counts() == {"HEARTBEAT": 3, "PARAM_REQUEST_LIST": 3, "SYSTEM_TIME": 3}
        assert log.mavlink_versions == {1, 2} and log.bad_frames == 0
        assert log.read("SYSTEM_TIME").columns["time_boot_ms"].tolist() == [0, 1000, 2000]
        assert log.read("PARAM_REQUEST_LIST").columns["target_system"].tolist() == [1, 1, 1]



# -- CRC and text decoding ---------------------------------------------------------------------------------------------
@settings(max_examples=200, deadline=None)
@given(st.binary(min_size=0, max_size=300))
def test_crc_matches_pymavlink(data):
    from pymavlink.generator.mavcrc import x25crc

    assert tlog_walk.crc16_mcrf4xx(data) == x25crc(data).crc


@settings(max_examples=150, deadline=None)
@given(plen=st.integers(0, 255), v2=st.booleans(), seed=st.integers(0, 2**32 - 1), corrupt=st.booleans())
def test_vectorised_crc_on_any_length(plen, v2, seed, corrupt):
    """Odd and even CRC input lengths, both versions: good frames pass, any flipped byte fails."""
    mav2 = _mavlink()
    from pymavlink.generator.mavcrc import x25crc

    rng = np.random.default_rng(seed)
    payload = rng.integers(0, 256, plen, dtype=np.uint8).tobytes()
    msgid = 0 if not v2 else 373
    extra = mav2.mavlink_map[msgid].crc_extra
    if v2:
        head = bytes([0xFD, plen, 0, 0, 5, 1, 1]) + msgid.to_bytes(3, "little")
    else:
        head = bytes([0xFE, plen, 5, 1, 1, msgid])
    crc = x25crc(head[1:] + payload + bytes([extra])).crc
    frame = bytearray(head + payload + struct.pack("<H", crc))
    if corrupt:
        i = int(rng.integers(1, len(frame)))
        frame[i] ^= 1 << int(rng.integers(8))
    # The frame three times at different alignments, so that both word parities are exercised.
    data = b"".join(struct.pack(">Q", 1000 + i) + bytes(frame) for i in range(3))
    buf = np.frombuffer(b"\x00" + data, np.uint8)
    pos = np.array([1 + i * (8 + len(frame)) for i in range(3)], np.int64)
    valid, ids = tlog_walk.validate_frames(buf, mavlink_dialect.dialect(), tlog_walk.frame_shapes(buf, pos))
    length_changed = corrupt and frame[1] != plen
    if not corrupt:
        assert valid.all() and (ids == msgid).all()
    elif not length_changed and not (v2 and frame[2] != 0):
        assert not valid.any()


@pytest.mark.parametrize("dialect_name", ["ardupilotmega", "all"])
def test_char_fields_decode_as_pymavlink_does(dialect_name):
    """For every char field of the dialect, the same bytes give the same str as pymavlink's message class."""
    dia = mavlink_dialect.dialect(dialect_name)
    samples = [b"ATT_RATE\x00junk", b"\xe9t\xe9", b"plain", b"", b"\x00lead", b"tab\tnl\n"]
    checked = 0
    for cls in dia.classes.values():
        lay = dia.layout(cls.id)
        for field in lay.char_fields:
            n = lay.dtype[field].itemsize
            raws = [s[:n] for s in samples]
            ours = decode_chars(np.array(raws, dtype=f"S{n}"))
            for raw, got in zip(raws, ours):
                args = _message_args(cls, np.random.default_rng(0), zero=True)
                args[cls.fieldnames.index(field)] = raw.ljust(n, b"\x00")
                assert got == getattr(cls(*args), field), (cls.msgname, field, raw)
                checked += 1
    assert checked > 100


def test_layouts_come_from_pymavlink():
    dia = mavlink_dialect.dialect()
    for mid, cls in dia.classes.items():
        lay = dia.layout(mid)
        assert lay.dtype.itemsize == cls.unpacker.size
        assert lay.dtype.names == tuple(cls.ordered_fieldnames)
        assert lay.fieldnames == tuple(cls.fieldnames)
        assert lay.crc_extra == cls.crc_extra
    gen = dia.layout(dia.id_of["GENERATOR_STATUS"])
    assert gen.msgid == 373 and gen.crc_extra == 117 and gen.payload_length == 42
    assert len(dia.classes) == len(dia.id_of)
