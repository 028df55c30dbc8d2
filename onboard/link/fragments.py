"""Fragmentation and reassembly of datagrams larger than the radio's MTU (issue 15).

A layer *under* the codec: the codec's datagram (header, ciphertext, tag) is cut into
fragments that each fit the radio's ``mtu_bytes``, and the receiver glues them back
before :meth:`onboard.link.messages.Codec.decode` sees anything. So the message is
**authenticated once, as reassembled**: the AEAD tag covers every byte of every fragment,
a forged, corrupted or mixed-up fragment makes the whole fail the tag (``auth_failed``)
and nothing unauthenticated reaches the application. A tag per fragment would cost the
codec's 35-B header and 16-B tag again in every fragment (51 of SiK's 252 B, a fifth of
its 57.6 kbit/s) and would buy only an earlier rejection of a forged fragment, which an
attacker able to inject can replace by jamming anyway. Replays and duplicates of whole
messages stay the codec's business (its counter window); retries are re-encrypted, so a
retry is a new group of fragments.

Fragment (little-endian)::

    magic u8 = 0xF7 | src u16 | group u32 | index u8 | count u8 | piece

``magic`` is no wire version, so a fragment cannot be taken for a whole datagram;
``group`` numbers the sender's fragmented datagrams; ``index`` < ``count`` <= 255. A lost
fragment loses the message: its group is dropped after ``timeout_s`` (counted), the
sender sees no ACK and its estimator counts the attempt lost.

Both halves are pure and time-explicit: :func:`split` is a function, :class:`Reassembler`
holds the partial groups and takes the receive time as an argument. Nothing here raises on
received bytes: every rejection is a :class:`FragmentError` reason, counted.
"""

from __future__ import annotations

import enum
import math
import struct
from collections import Counter
from dataclasses import dataclass, field

__all__ = [
    "FRAGMENT_HEADER_BYTES",
    "FRAGMENT_MAGIC",
    "MAX_FRAGMENTS",
    "FragmentError",
    "Reassembled",
    "Reassembler",
    "is_fragment",
    "fragments_needed",
    "split",
]

FRAGMENT_MAGIC = 0xF7
MAX_FRAGMENTS = 255
_HEAD = struct.Struct("<BHIBB")  # magic, src, group, index, count
FRAGMENT_HEADER_BYTES = _HEAD.size


class FragmentError(enum.Enum):
    """Why a received fragment was not used (the ``reason`` of a ``rejected`` record)."""

    MALFORMED = "fragment_malformed"  # too short, index >= count, count < 2, empty piece
    DUPLICATE = "fragment_duplicate"  # the same piece again (a link-level copy)
    CONFLICT = "fragment_conflict"  # another piece under a seen index: the group is dropped
    COUNT_MISMATCH = "fragment_count_mismatch"  # count differs from the group's
    LATE = "fragment_late"  # its group was completed or dropped already
    TIMEOUT = "fragment_timeout"  # a group still incomplete after timeout_s (a lost piece)
    EVICTED = "fragment_evicted"  # dropped for a newer group (memory bound)


def fragments_needed(nbytes: int, mtu_bytes: int) -> int:
    """Radio packets a datagram of ``nbytes`` takes at ``mtu_bytes`` (1 if it fits)."""
    if nbytes <= mtu_bytes:
        return 1
    return -(-nbytes // max(mtu_bytes - FRAGMENT_HEADER_BYTES, 1))


def is_fragment(data: bytes) -> bool:
    return len(data) > 0 and data[0] == FRAGMENT_MAGIC


def split(data: bytes, mtu_bytes: int, src: int, group: int) -> list[bytes]:
    """``data`` as it goes on the air: itself if it fits ``mtu_bytes``, else fragments.

    Raises ``ValueError`` when the MTU leaves no room for a piece or more than
    :data:`MAX_FRAGMENTS` would be needed (the caller refuses such a message).
    """
    if len(data) <= mtu_bytes:
        return [data]
    room = mtu_bytes - FRAGMENT_HEADER_BYTES
    if room < 1:
        raise ValueError(f"mtu_bytes {mtu_bytes} leaves no room after the "
                         f"{FRAGMENT_HEADER_BYTES}-byte fragment header")
    count = -(-len(data) // room)
    if count > MAX_FRAGMENTS:
        raise ValueError(f"a {len(data)}-byte datagram needs {count} fragments of "
                         f"{mtu_bytes} bytes, more than {MAX_FRAGMENTS}")
    group &= 0xFFFFFFFF
    return [_HEAD.pack(FRAGMENT_MAGIC, src, group, i, count) + data[i * room:(i + 1) * room]
            for i in range(count)]


@dataclass(frozen=True, slots=True)
class Reassembled:
    """What one received fragment gave: a whole datagram, a rejection, or nothing yet.

    ``expired`` lists the rejections of groups dropped since the last call (timeouts).
    """

    data: bytes | None = None
    error: FragmentError | None = None
    expired: tuple[FragmentError, ...] = ()


@dataclass(slots=True)
class _Group:
    count: int
    t_first_s: float
    pieces: dict[int, bytes] = field(default_factory=dict)


class Reassembler:
    """Partial groups of fragments, keyed by (sender id, group).

    Parameters
    ----------
    timeout_s : float
        A group incomplete this long after its first fragment is dropped (its message is
        lost; the sender's retry comes as a new group).
    max_groups : int
        Partial groups kept; a new one beyond it evicts the oldest.
    memory : int
        Finished groups remembered, so their late fragments are named ``fragment_late``.
    """

    def __init__(self, timeout_s: float = 2.0, max_groups: int = 8, memory: int = 64) -> None:
        if not timeout_s > 0:
            raise ValueError(f"timeout_s must be > 0, got {timeout_s}")
        if max_groups < 1 or memory < 1:
            raise ValueError("max_groups and memory must be >= 1")
        self.timeout_s = float(timeout_s)
        self.max_groups = max_groups
        self._memory = memory
        self._groups: dict[tuple[int, int], _Group] = {}
        self._done: dict[tuple[int, int], None] = {}  # insertion-ordered set
        self.counts: Counter[str] = Counter()

    @property
    def partial(self) -> int:
        return len(self._groups)

    def next_expiry_s(self) -> float:
        """The earliest time [s] after which :meth:`expire` drops a group (``inf``: none)."""
        return min((g.t_first_s for g in self._groups.values()), default=math.inf) \
            + self.timeout_s

    def expire(self, t: float) -> tuple[FragmentError, ...]:
        """Drop the groups older than ``timeout_s`` at ``t``; one TIMEOUT per group."""
        old = [k for k, g in self._groups.items() if t - g.t_first_s > self.timeout_s]
        for k in old:
            self._finish(k)
        return self._count((FragmentError.TIMEOUT,) * len(old))

    def accept(self, t: float, data: bytes) -> Reassembled:
        """Take one fragment received at ``t`` (out of order is fine)."""
        expired = self.expire(t)
        if len(data) <= FRAGMENT_HEADER_BYTES:
            return self._reject(FragmentError.MALFORMED, expired)
        magic, src, group, index, count = _HEAD.unpack_from(data)
        piece = data[FRAGMENT_HEADER_BYTES:]
        if magic != FRAGMENT_MAGIC or count < 2 or index >= count:
            return self._reject(FragmentError.MALFORMED, expired)
        key = (src, group)
        if key in self._done:
            return self._reject(FragmentError.LATE, expired)
        g = self._groups.get(key)
        if g is None:
            if len(self._groups) >= self.max_groups:
                oldest = min(self._groups, key=lambda k: self._groups[k].t_first_s)
                self._finish(oldest)
                expired += self._count((FragmentError.EVICTED,))
            g = self._groups[key] = _Group(count, t)
        elif g.count != count:
            return self._reject(FragmentError.COUNT_MISMATCH, expired)
        seen = g.pieces.get(index)
        if seen is not None:
            if seen == piece:
                return self._reject(FragmentError.DUPLICATE, expired)
            # Two different pieces under one index: one of them is not the sender's, and
            # which cannot be told before the tag; the message is lost, not mis-glued.
            self._finish(key)
            return self._reject(FragmentError.CONFLICT, expired)
        g.pieces[index] = piece
        if len(g.pieces) < g.count:
            return Reassembled(expired=expired)
        self._finish(key)
        self.counts["reassembled"] += 1
        return Reassembled(b"".join(g.pieces[i] for i in range(g.count)), expired=expired)

    def _finish(self, key: tuple[int, int]) -> None:
        self._groups.pop(key, None)
        self._done[key] = None
        while len(self._done) > self._memory:
            self._done.pop(next(iter(self._done)))

    def _count(self, errors: tuple[FragmentError, ...]) -> tuple[FragmentError, ...]:
        for e in errors:
            self.counts[e.value] += 1
        return errors

    def _reject(self, error: FragmentError, expired: tuple[FragmentError, ...]) -> Reassembled:
        self._count((error,))
        return Reassembled(error=error, expired=expired)
