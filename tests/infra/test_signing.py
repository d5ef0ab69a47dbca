"""infra.mavlink.signing on real pymavlink frames of our dialect: the accept order that keeps one forged frame from
locking a stream out, which both the vehicle and the companion now use (pymavlink's own check is the contrast)."""

import os

os.environ.setdefault("MAVLINK20", "1")

import pytest  # noqa: E402

from infra.mavlink import dialect  # noqa: E402
from infra.mavlink.signing import (NEW_STREAM_MAX_LAG, UNSIGNED_ACCEPTED_IDS, enable_signing,  # noqa: E402
                                   signing_timestamp_now)

KEY = bytes(range(1, 33))
WRONG = bytes(range(2, 34))
HOUR = 3600 * 100_000          # one hour in signing units (10 us)


def _encoder(mod, key, sysid=1, compid=1, timestamp=None):
    enc = mod.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    enable_signing(enc, key)
    if timestamp is not None:
        enc.signing.timestamp = timestamp
    return enc


def _heartbeat(enc) -> bytes:
    return enc.heartbeat_encode(6, 8, 0, 0, 0).pack(enc)


def _receive(rx, frame: bytes):
    """What the parser makes of one frame: the message type, or BAD_DATA's reason."""
    msgs = rx.parse_buffer(frame) or []
    assert len(msgs) == 1
    m = msgs[0]
    return m.get_type() if m.get_type() != "BAD_DATA" else f"BAD_DATA: {m.reason}"


@pytest.fixture(scope="module")
def mod():
    return dialect.load()


def _receiver(mod, accept=frozenset()):
    rx = mod.MAVLink(None, srcSystem=255, srcComponent=190)
    rx.robust_parsing = True
    enable_signing(rx, KEY, accept_unsigned_ids=accept)
    return rx


def test_a_forged_future_frame_does_not_lock_out_the_real_sender(mod):
    rx = _receiver(mod)
    forged = _heartbeat(_encoder(mod, WRONG, timestamp=signing_timestamp_now() + HOUR))
    assert _receive(rx, forged) == "BAD_DATA: Invalid signature"
    assert rx.signing.stream_timestamps == {}                 # the refused frame moved nothing
    assert _receive(rx, _heartbeat(_encoder(mod, KEY))) == "HEARTBEAT"


def test_pymavlinks_own_check_is_locked_out_by_that_frame(mod):
    # the contrast that makes the test above mean something: pymavlink's check stores the new stream's timestamp
    # before it compares the signature
    rx = mod.MAVLink(None, srcSystem=255, srcComponent=190)
    rx.robust_parsing = True
    rx.signing.secret_key, rx.signing.sign_outgoing = KEY, True
    rx.signing.timestamp = signing_timestamp_now()
    forged = _heartbeat(_encoder(mod, WRONG, timestamp=signing_timestamp_now() + HOUR))
    assert _receive(rx, forged) == "BAD_DATA: Invalid signature"
    assert _receive(rx, _heartbeat(_encoder(mod, KEY))) == "BAD_DATA: Invalid signature"


def test_replays_old_streams_and_unsigned_frames_are_refused(mod):
    rx = _receiver(mod)
    enc = _encoder(mod, KEY)
    frame = _heartbeat(enc)
    assert _receive(rx, frame) == "HEARTBEAT"
    assert _receive(rx, frame) == "BAD_DATA: Invalid signature"          # the same timestamp again: a replay
    assert _receive(rx, _heartbeat(enc)) == "HEARTBEAT"                  # the next one is newer
    # a stream never seen, more than 60 s behind the receiver's clock
    stale = _encoder(mod, KEY, sysid=2, timestamp=rx.signing.timestamp - NEW_STREAM_MAX_LAG - 100)
    assert _receive(rx, _heartbeat(stale)) == "BAD_DATA: Invalid signature"
    plain = mod.MAVLink(None, srcSystem=1, srcComponent=1)
    assert _receive(rx, _heartbeat(plain)) == "BAD_DATA: Invalid signature"


def test_radio_status_is_taken_unsigned_only_where_asked(mod):
    plain = mod.MAVLink(None, srcSystem=51, srcComponent=68)
    radio = plain.radio_status_encode(200, 190, 90, 80, 70, 0, 0).pack(plain)
    assert _receive(_receiver(mod, UNSIGNED_ACCEPTED_IDS), radio) == "RADIO_STATUS"     # the vehicle's rule
    assert _receive(_receiver(mod), radio) == "BAD_DATA: Invalid signature"             # the companion's


def test_one_shared_state_signs_after_what_it_accepted(mod):
    rx = _receiver(mod)
    ahead = signing_timestamp_now() + 1000
    assert _receive(rx, _heartbeat(_encoder(mod, KEY, timestamp=ahead))) == "HEARTBEAT"
    assert rx.signing.timestamp >= ahead            # what we send next is not timestamped behind what we took
    second = mod.MAVLink(None, srcSystem=255, srcComponent=190)
    assert enable_signing(second, KEY, signing=rx.signing) is rx.signing
    assert second.signing is rx.signing
