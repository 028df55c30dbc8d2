"""Link cryptography of the inter-agent messages: per-direction keys from a pre-shared key,
the anti-replay window (reliability.md, "Inter-agent authentication").

Split from :mod:`onboard.link.messages` (which imports what it needs from here) so the wire
format and the key handling can each be read in one sitting. Pure: no clock, no socket, no file,
no RNG. Generating, writing and loading pre-shared key files is in :mod:`onboard.config.keys`
(:func:`onboard.config.keys.generate_psk` reads the OS CSPRNG).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.kdf.hkdf import HKDF

KEY_BYTES = 32
REPLAY_WINDOW = 64
MAX_ID = 0xFFFF
MAX_COUNTER = 0xFFFFFFFFFFFFFFFF
_HKDF_SALT = b"giveway inter-agent link v1"




def check_int(name: str, value: Any, lo: int, hi: int) -> int:
    """``value`` as an int in ``[lo, hi]`` (bools refused), else ValueError naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or not lo <= value <= hi:
        raise ValueError(f"{name} must be an integer in [{lo}, {hi}], got {value!r}")
    return int(value)


# ---------------------------------------------------------------- anti-replay window


@dataclass(frozen=True, slots=True)
class ReplayWindow:
    """Sliding anti-replay window over 64-bit counters (RFC 4303 section 3.4.3 / RFC 6479).

    ``top`` is the highest counter accepted so far (-1 before the first); bit ``i`` of
    ``bitmap`` is set when counter ``top - i`` was accepted. A counter above ``top`` slides
    the window; one within ``size`` below it is accepted once; older ones are refused, so
    reordering by fewer than ``size`` datagrams is tolerated.
    """

    top: int = -1
    bitmap: int = 0
    size: int = REPLAY_WINDOW

    def accepts(self, counter: int) -> bool:
        """True when ``counter`` is new (neither seen nor older than the window)."""
        if counter > self.top:
            return True
        age = self.top - counter
        return age < self.size and not (self.bitmap >> age) & 1

    def update(self, counter: int) -> ReplayWindow:
        """The window after accepting ``counter`` (call only when :meth:`accepts`)."""
        mask = (1 << self.size) - 1
        if counter > self.top:
            shift = counter - self.top
            bitmap = ((self.bitmap << shift) | 1) & mask if shift < self.size else 1
            return ReplayWindow(counter, bitmap, self.size)
        return ReplayWindow(self.top, self.bitmap | (1 << (self.top - counter)), self.size)


# ------------------------------------------------------------------------------ keys


def derive_direction_key(psk: bytes, src_id: int, dst_id: int) -> bytes:
    """HKDF-SHA256 key for datagrams from ``src_id`` to ``dst_id`` (32 bytes)."""
    info = b"direction" + struct.pack(">HH", src_id, dst_id)
    return HKDF(algorithm=hashes.SHA256(), length=KEY_BYTES, salt=_HKDF_SALT, info=info).derive(psk)


@dataclass(frozen=True, slots=True)
class LinkKeys:
    """The two direction keys of one agent; ``None`` keys mean the link is closed.

    Build with :meth:`from_psk` (or :meth:`closed`); ``repr`` never shows key bytes.
    """

    local_id: int
    peer_id: int
    tx_key: bytes | None = field(default=None, repr=False)
    rx_key: bytes | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        check_int("local_id", self.local_id, 0, MAX_ID)
        check_int("peer_id", self.peer_id, 0, MAX_ID)
        if self.local_id == self.peer_id:
            # Equal ids would give both directions the same key and reopen reflection.
            raise ValueError(f"local_id and peer_id must differ, both are {self.local_id}")
        for name in ("tx_key", "rx_key"):
            key = getattr(self, name)
            if key is not None and (len(key) != KEY_BYTES or not any(key)):
                raise ValueError(f"{name} must be {KEY_BYTES} bytes and not all zero")

    @classmethod
    def from_psk(cls, psk: bytes, local_id: int, peer_id: int) -> LinkKeys:
        """Direction keys from the pre-shared key; an all-zero key is refused (ValueError)."""
        if not isinstance(psk, bytes | bytearray) or len(psk) != KEY_BYTES:
            raise ValueError(f"pre-shared key must be {KEY_BYTES} bytes")
        if not any(psk):
            raise ValueError("pre-shared key is all zero: refused (fail closed)")
        psk = bytes(psk)
        return cls(local_id, peer_id, derive_direction_key(psk, local_id, peer_id),
                   derive_direction_key(psk, peer_id, local_id))

    @classmethod
    def closed(cls, local_id: int, peer_id: int) -> LinkKeys:
        """Keys of an agent that has none: its codec accepts nothing and sends nothing."""
        return cls(local_id, peer_id)

    @property
    def is_open(self) -> bool:
        return self.tx_key is not None and self.rx_key is not None










def counter_start_from_unix_ns(unix_time_ns: int) -> int:
    """Initial AEAD counter for a boot at ``unix_time_ns`` (e.g. ``time.time_ns()``).

    Counting on from the boot time in nanoseconds never reuses a nonce across reboots as
    long as the wall clock does not step back and fewer than 1e9 datagrams are sent per
    second; the receiver's window sees the jump as a forward slide.
    """
    return check_int("unix_time_ns", unix_time_ns, 0, MAX_COUNTER // 2)
