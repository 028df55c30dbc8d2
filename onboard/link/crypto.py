"""Link cryptography of the inter-agent messages: pre-shared keys, per-session keys, the
anti-replay window (reliability.md, "Inter-agent authentication").

Split from :mod:`onboard.link.messages` so the wire format and the key handling can each be
read in one sitting. Pure: no clock, no socket, no randomness (session ids and challenges
are drawn by the shell and passed in).
"""

from __future__ import annotations

import hashlib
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
_HKDF_SALT = b"giveway inter-agent link v2"
MAX_SESSION = 0xFFFFFFFFFFFFFFFF
"""Session ids are 64-bit, never 0 (0 stands for \"none\" in a Hello)."""
MAX_MISSION_ID = 255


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


def derive_session_key(psk: bytes, mission_id: str, src_id: int, dst_id: int,
                       session_id: int) -> bytes:
    """HKDF-SHA256 key of the datagrams ``src_id`` sends to ``dst_id`` in its boot session
    ``session_id`` of mission ``mission_id`` (32 bytes).

    Binding the key to the session makes every boot's nonces fresh whatever its clock
    says; binding it to the mission makes a recording of another mission fail the tag.
    """
    info = (b"session" + struct.pack(">HHQ", src_id, dst_id, session_id)
            + hashlib.sha256(mission_id.encode("utf-8")).digest())
    return HKDF(algorithm=hashes.SHA256(), length=KEY_BYTES, salt=_HKDF_SALT, info=info).derive(psk)


@dataclass(frozen=True, slots=True)
class LinkKeys:
    """The pre-shared key of one agent towards its peer, bound to a mission.

    ``psk = None`` means the link is closed. Build with :meth:`from_psk` (or
    :meth:`closed`); ``repr`` never shows key bytes. Session keys come from
    :meth:`tx_key` / :meth:`rx_key`.
    """

    local_id: int
    peer_id: int
    psk: bytes | None = field(default=None, repr=False)
    mission_id: str = ""

    def __post_init__(self) -> None:
        check_int("local_id", self.local_id, 0, MAX_ID)
        check_int("peer_id", self.peer_id, 0, MAX_ID)
        if self.local_id == self.peer_id:
            # Equal ids would give both directions the same key and reopen reflection.
            raise ValueError(f"local_id and peer_id must differ, both are {self.local_id}")
        if self.psk is not None:
            if not isinstance(self.psk, bytes | bytearray) or len(self.psk) != KEY_BYTES:
                raise ValueError(f"pre-shared key must be {KEY_BYTES} bytes")
            if not any(self.psk):
                raise ValueError("pre-shared key is all zero: refused (fail closed)")
            object.__setattr__(self, "psk", bytes(self.psk))
        if not isinstance(self.mission_id, str) or len(self.mission_id) > MAX_MISSION_ID:
            raise ValueError(f"mission_id must be a string of at most {MAX_MISSION_ID} "
                             f"characters, got {self.mission_id!r}")

    @classmethod
    def from_psk(cls, psk: bytes, local_id: int, peer_id: int,
                 mission_id: str = "") -> LinkKeys:
        """Keys from the pre-shared key; an all-zero key is refused (ValueError)."""
        return cls(local_id, peer_id, psk, mission_id)

    @classmethod
    def closed(cls, local_id: int, peer_id: int) -> LinkKeys:
        """Keys of an agent that has none: its codec accepts nothing and sends nothing."""
        return cls(local_id, peer_id)

    @property
    def is_open(self) -> bool:
        return self.psk is not None

    def tx_key(self, session_id: int) -> bytes:
        """Key of this agent's datagrams in its own session ``session_id``."""
        return self._key(self.local_id, self.peer_id, session_id)

    def rx_key(self, session_id: int) -> bytes:
        """Key of the peer's datagrams in the peer's session ``session_id``."""
        return self._key(self.peer_id, self.local_id, session_id)

    def _key(self, src: int, dst: int, session_id: int) -> bytes:
        if self.psk is None:
            raise ValueError("closed link keys have no session keys")
        check_int("session_id", session_id, 1, MAX_SESSION)
        return derive_session_key(self.psk, self.mission_id, src, dst, session_id)
