"""MAVLink 2 signature checks that cannot be poisoned by a forged frame.

pymavlink 2.4.50's ``MAVLink.check_signature`` records a frame's timestamp for its stream
*before* it compares the signature. One forged frame carrying a future timestamp therefore
makes every genuine frame after it look like a replay: an attacker who cannot sign can
still lock a signed link out (found by the sim_bridge signing tests). Here the signature is
verified first and the stream timestamp only advances on a frame that authenticates.

Signature (MAVLink 2): the last 6 bytes of a signed frame are the first 48 bits of
``SHA-256(key || frame[:-6])``; the 13 bytes before them are link id (1) and a 48-bit
timestamp in 10 us since 2015-01-01.
"""

from __future__ import annotations

import hashlib

from pymavlink.dialects.v20 import common as mavlink

SIGNING_EPOCH_UNIX_S = 1420070400.0
"""Seconds between 1970-01-01 and 2015-01-01, the MAVLink 2 signing epoch."""

NEW_STREAM_WINDOW = 6000 * 1000
"""A new stream's first timestamp may lag ours by at most one minute (units of 10 us), as
pymavlink and PX4 accept."""


def signature_ok(key: bytes, frame: bytes | bytearray) -> bool:
    """True when the signed MAVLink 2 ``frame`` carries a correct signature for ``key``."""
    return hashlib.sha256(key + bytes(frame[:-6])).digest()[:6] == bytes(frame[-6:])


def signing_timestamp(unix_time_s: float) -> int:
    """The MAVLink 2 signing timestamp (10 us since 2015-01-01) of a Unix time."""
    return int((unix_time_s - SIGNING_EPOCH_UNIX_S) * 1e5)


class VerifyFirstMAVLink(mavlink.MAVLink):
    """pymavlink's MAVLink with a signature check that verifies before it remembers."""

    def check_signature(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:
        signing = self.signing
        if signing.secret_key is None or not signature_ok(signing.secret_key, msgbuf):
            return False
        tlow, thigh = self.mav_sign_unpacker.unpack(msgbuf[-12:-6])
        timestamp = tlow + (thigh << 32)
        stream = (msgbuf[-13], srcSystem, srcComponent)
        last = signing.stream_timestamps.get(stream)
        if last is not None and timestamp <= last:
            return False  # replayed (or reordered) frame of a known stream
        if last is None and timestamp + NEW_STREAM_WINDOW < signing.timestamp:
            return False  # a "new" stream from the past: a recording played back
        signing.stream_timestamps[stream] = timestamp
        signing.timestamp = max(signing.timestamp, timestamp)
        return True
