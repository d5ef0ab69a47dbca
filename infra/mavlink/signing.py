"""MAVLink 2 message signing, one implementation for every end of a link (the simulated vehicle and the companion).

What ArduPilot does with a key set, and so what we do (ArduPilot's ``GCS_Signing.cpp`` and the C library's
``mavlink_signature_check``): every frame sent carries a 13-byte signature (link id, a 48-bit timestamp in 10 µs
units since 2015-01-01, the first 6 bytes of SHA-256(key + frame)); a received frame is accepted only if its
signature is right for the key **and then** its timestamp is newer than the last one accepted from the same
(link id, system, component) stream. A stream not seen before may be at most 60 s behind our own timestamp, and at
most 16 streams are tracked. The order matters: pymavlink's own ``MAVLink.check_signature`` stores a stream's
timestamp before comparing the signature, so one forged frame with a far-future timestamp would make every later
genuine frame of that stream look like a replay (a lock-out by a single packet). :func:`enable_signing` installs the
C library's order on a pymavlink parser.

Key files (:func:`load_signing_key`): exactly 32 raw bytes, or 64 hex digits (surrounding whitespace allowed).
"""

from __future__ import annotations

import hashlib
import hmac
import time

SIGNING_KEY_LEN = 32
SIGNING_EPOCH_UNIX_S = 1420070400          # 2015-01-01T00:00:00Z; signing timestamps count 10 us from here
MSG_ID_RADIO_STATUS = 109
#: What ArduPilot accepts unsigned on a signed link (GCS_MAVLINK::accept_unsigned_callback): radios cannot sign.
UNSIGNED_ACCEPTED_IDS = frozenset({MSG_ID_RADIO_STATUS})
MAX_SIGNING_STREAMS = 16                   # MAVLINK_MAX_SIGNING_STREAMS in the C library
NEW_STREAM_MAX_LAG = 6000 * 1000           # a new stream may be at most 60 s (in 10 us) behind our timestamp


def check_signing_key(key) -> bytes:
    """``key`` as the 32 bytes of a MAVLink 2 secret key; ValueError if it is not 32 bytes or is all zero."""
    if not isinstance(key, (bytes, bytearray, memoryview)):
        raise ValueError(f"signing key must be bytes, got {type(key).__name__}")
    key = bytes(key)
    if len(key) != SIGNING_KEY_LEN:
        raise ValueError(f"signing key must be {SIGNING_KEY_LEN} bytes, got {len(key)}")
    if not any(key):
        raise ValueError("signing key is all zero (ArduPilot takes that as signing disabled)")
    return key


def load_signing_key(path) -> bytes:
    """Read a secret key file: exactly 32 raw bytes, or 64 hex digits (either case; surrounding whitespace and
    newlines allowed, nothing else). ValueError with a one-line message naming the file otherwise."""
    try:
        with open(path, "rb") as f:
            data = f.read(4097)
    except OSError as exc:
        raise ValueError(f"{path}: cannot read ({exc.strerror or exc})") from None
    if len(data) == SIGNING_KEY_LEN:
        key = data
    else:
        text = data.strip()
        if len(text) != 2 * SIGNING_KEY_LEN or not all(c in b"0123456789abcdefABCDEF" for c in text):
            raise ValueError(f"{path}: expected {SIGNING_KEY_LEN} raw bytes or {2 * SIGNING_KEY_LEN} hex digits, "
                             f"got {len(data) if len(data) <= 4096 else 'more than 4096'} bytes"
                             + ("" if len(text) != 2 * SIGNING_KEY_LEN else " with non-hex characters"))
        key = bytes.fromhex(text.decode("ascii"))
    try:
        return check_signing_key(key)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None


def signing_timestamp_now() -> int:
    """Wall-clock time as a MAVLink signing timestamp (10 us units since 2015-01-01)."""
    return int(max(time.time() - SIGNING_EPOCH_UNIX_S, 0.0) * 100_000)


def signature_matches(key: bytes, msgbuf) -> bool:
    """Whether the 6-byte signature at the end of the signed MAVLink 2 frame ``msgbuf`` is right for ``key``."""
    h = hashlib.sha256()
    h.update(key)
    h.update(msgbuf[:-6])
    return hmac.compare_digest(h.digest()[:6], bytes(msgbuf[-6:]))


def has_signature(mod, frame: bytes) -> bool:
    """Whether ``frame`` is a MAVLink 2 frame with the signed flag set (``mod``: a generated dialect module)."""
    return len(frame) > 2 and frame[0] == mod.PROTOCOL_MARKER_V2 and bool(frame[2] & mod.MAVLINK_IFLAG_SIGNED)


def check_signature(signing, msgbuf, src_system: int, src_component: int) -> bool:
    """Accept or refuse one signed frame against ``signing`` (a pymavlink ``MAVLinkSigning``), in the C library's
    order: the signature first, then the stream's timestamp. Updates the stream table only for accepted frames."""
    if not signature_matches(signing.secret_key, msgbuf):
        return False
    link_id = msgbuf[-13]
    stamp = int.from_bytes(bytes(msgbuf[-12:-6]), "little")
    key = (link_id, src_system, src_component)
    last = signing.stream_timestamps.get(key)
    if last is None:
        if stamp + NEW_STREAM_MAX_LAG < signing.timestamp or len(signing.stream_timestamps) >= MAX_SIGNING_STREAMS:
            return False
    elif stamp <= last:
        return False
    signing.stream_timestamps[key] = stamp
    signing.timestamp = max(signing.timestamp, stamp)
    return True


def enable_signing(mav, key: bytes, *, link_id: int = 0, accept_unsigned_ids=frozenset(), signing=None):
    """Sign everything ``mav`` (a pymavlink ``MAVLink`` parser/encoder) sends and refuse every frame it receives
    that is not validly signed with ``key``, with :func:`check_signature`'s order.

    ``accept_unsigned_ids``: message ids taken unsigned (the vehicle takes :data:`UNSIGNED_ACCEPTED_IDS`; the
    companion nothing). ``signing``: an existing signing state to share (one timestamp and one stream table for
    every parser of an endpoint, as ArduPilot keeps them); by default ``mav``'s own, set up here.
    Returns the signing state in use.
    """
    if signing is None:
        signing = mav.signing
        signing.secret_key = check_signing_key(key)
        signing.link_id = int(link_id)
        signing.timestamp = signing_timestamp_now()
        signing.sign_outgoing = True
        ids = frozenset(accept_unsigned_ids)
        signing.allow_unsigned_callback = lambda _mav, msg_id: msg_id in ids
    mav.signing = signing
    mav.check_signature = lambda buf, ss, sc: check_signature(mav.signing, buf, ss, sc)
    return signing
