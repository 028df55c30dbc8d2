"""Inter-agent transport: ACK, retry, duplicate suppression, bounded queues.

Two layers:

* :class:`RadioCore` -- the pure, time-explicit state machine (what to send, when to
  retry, what to hand to the application). It owns no socket and reads no clock: every
  call takes ``t`` and returns datagrams to put on the wire. The lockstep simulator drives
  it with its in-process channel; :class:`UdpRadio` drives it with a socket, so both
  shells share one ACK/retry logic.
* :class:`UdpRadio` -- the shell around one non-blocking UDP socket.

Reliable messages (``S_S`` and ``R_G`` by default) carry the header flag *ack requested*;
the receiver ACKs every copy it authenticates (also duplicates, whose first ACK may have
been lost) and hands each ``(kind, seq)`` to the application once. The sender retries an
unacknowledged message every ``spacing_s`` (jittered) up to ``max_attempts`` transmissions;
each retry is re-encrypted under a fresh AEAD counter. :func:`advised_spacing_s` gives the
spacing of method.md section 8 (``2 tau_max``) kept above the fading coherence time of
channel.md (``0.3 / f_D``) so that two attempts do not fall into the same fade.

Each datagram is reported to ``on_packet(record)`` in the form of the flight log's
``/radio`` topic (docs/run-folder.md): ``{t, direction, kind, seq, nbytes, delivered, ...}``.
A reliable datagram is reported once its message is resolved, with its own send time
``t``: ``delivered`` is True for the attempt whose ACK came back, False for attempts that
were not acknowledged; unreliable datagrams and ACKs are reported at once with
``delivered=None`` (the sender cannot know).
"""

from __future__ import annotations

import math
import secrets
import socket
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from onboard.link.crypto import MAX_SESSION
from onboard.link.fragments import Reassembler, is_fragment, split
from onboard.link.messages import (
    MAX_DATAGRAM_BYTES,
    Ack,
    Codec,
    Degraded,
    Hello,
    Message,
    MessageKind,
    Request,
    StandOnData,
)
from onboard.units.interfaces import LinkAttempt

PacketRecord = dict[str, Any]
PacketCallback = Callable[[PacketRecord], None]

SPEED_OF_LIGHT_MPS = 299_792_458.0
#: A request unanswered this long is reported lost even if no newer one was sent [s].
REQUEST_ANSWER_TIMEOUT_S = 5.0
RELIABLE_BY_DEFAULT = frozenset({MessageKind.STAND_ON_DATA, MessageKind.REQUEST})


def new_session_id() -> int:
    """A random 64-bit session id for this boot (never 0), from the OS CSPRNG: nonce
    uniqueness across reboots rests on it, not on a clock that may boot stale."""
    return 1 + secrets.randbelow(MAX_SESSION)


def advised_spacing_s(tau_max_s: float, v_rel_mps: float, *, carrier_hz: float = 2.4e9,
                      coherence_factor: float = 0.3, max_spacing_s: float = 1.0) -> float:
    """Retry spacing ``Delta`` [s]: ``2 tau_max``, at least one coherence time, at most a cap.

    Parameters
    ----------
    tau_max_s : float
        Current delay bound ``tau_max`` [s] (estimator D); an answer later than ``2 tau_max``
        is taken as lost (method.md section 8).
    v_rel_mps : float
        Relative speed of the agents [m/s]; Doppler ``f_D = v_rel / lambda``.
    carrier_hz : float
        Carrier frequency [Hz] (``lambda = c / f``, 0.125 m at 2.4 GHz).
    coherence_factor : float
        Coherence time as a multiple of ``1 / f_D`` (channel.md: 0.2-0.4).
    max_spacing_s : float
        Upper cap [s]: a nearly static channel would otherwise ask for very long waits.
    """
    if not (tau_max_s > 0 and math.isfinite(tau_max_s)):
        raise ValueError(f"tau_max_s must be finite and > 0, got {tau_max_s}")
    if not (v_rel_mps >= 0 and math.isfinite(v_rel_mps)):
        raise ValueError(f"v_rel_mps must be finite and >= 0, got {v_rel_mps}")
    f_d = v_rel_mps * carrier_hz / SPEED_OF_LIGHT_MPS
    coherence_s = coherence_factor / f_d if f_d > 0 else math.inf
    return min(max(2.0 * tau_max_s, coherence_s), max_spacing_s)


@dataclass(frozen=True, slots=True)
class RetryPolicy:
    """How :class:`RadioCore` retries and bounds its memory.

    Attributes
    ----------
    spacing_s : float
        Time between attempts ``Delta`` [s]; must exceed the round trip, or retries
        duplicate messages whose ACK is merely on its way. Change at run time with
        :meth:`RadioCore.set_spacing` (e.g. to :func:`advised_spacing_s`).
    max_attempts : int
        Retry budget: transmissions per message, the first included (1..15).
    jitter_frac : float
        Each wait is ``spacing_s * (1 + jitter_frac * U(-1, 1))``, in [0, 0.5]: keeps the
        two agents' retries and periodic fades from locking in step.
    supersede : bool
        A new reliable message of a kind drops the retries of older ones of that kind
        (a newer ``S_S`` or ``R_G`` makes the old one worthless).
    max_pending : int
        Unacknowledged messages kept; beyond it the oldest is dropped (counted).
    dedup_memory : int
        ``(kind, seq)`` pairs remembered to suppress duplicates (a peer whose sequence
        numbers restart after a reboot may see its first messages suppressed if they fall
        in this memory).
    """

    spacing_s: float = 0.05
    max_attempts: int = 8
    jitter_frac: float = 0.2
    supersede: bool = True
    max_pending: int = 16
    dedup_memory: int = 256

    def __post_init__(self) -> None:
        if not (self.spacing_s > 0 and math.isfinite(self.spacing_s)):
            raise ValueError(f"spacing_s must be finite and > 0, got {self.spacing_s}")
        if not 1 <= self.max_attempts <= 15:
            raise ValueError(f"max_attempts must be in [1, 15], got {self.max_attempts}")
        if not 0 <= self.jitter_frac <= 0.5:
            raise ValueError(f"jitter_frac must be in [0, 0.5], got {self.jitter_frac}")
        if not 1 <= self.max_pending <= 4096:
            raise ValueError(f"max_pending must be in [1, 4096], got {self.max_pending}")
        if not 1 <= self.dedup_memory <= 65536:
            raise ValueError(f"dedup_memory must be in [1, 65536], got {self.dedup_memory}")


@dataclass(frozen=True, slots=True)
class Received:
    """A message handed to the application.

    Attributes
    ----------
    msg : Message
        The decoded message (``Ack`` included: the sender side may want to see them).
    t_rx_s : float
        Reception time [s, receiver clock].
    src : int
        Sender's agent id (authenticated).
    attempt : int
        Sender's transmission attempt of this copy (0 first).
    nbytes : int
        Datagram size [bytes].
    addr : tuple or None
        UDP source address (``UdpRadio`` only; with the emulator it is the relay's).
    """

    msg: Message
    t_rx_s: float
    src: int
    attempt: int = 0
    nbytes: int = 0
    addr: tuple[str, int] | None = None


@dataclass(frozen=True, slots=True)
class RadioStats:
    """Counters of one radio since start; ``rtt_samples_s`` holds the last 256 round trips."""

    datagrams_sent: int = 0
    bytes_sent: int = 0
    messages_sent: int = 0
    reliable_sent: int = 0
    retries: int = 0
    acked: int = 0
    gave_up: int = 0
    superseded: int = 0
    queue_drops: int = 0
    late_acks: int = 0
    acks_sent: int = 0
    received: int = 0
    duplicates: int = 0
    decode_errors: dict[str, int] = field(default_factory=dict)
    rtt_samples_s: tuple[float, ...] = ()
    tx_errors: int = 0
    tx_queue_drops: int = 0
    rx_errors: int = 0
    hellos_sent: int = 0
    older_data: int = 0
    refused_mtu: int = 0
    fragments_sent: int = 0
    fragments_received: int = 0
    reassembled: int = 0
    fragment_errors: dict[str, int] = field(default_factory=dict)
    peer_degraded: bool = False

    def as_dict(self) -> dict[str, Any]:
        return {name: getattr(self, name) for name in self.__slots__}


@dataclass(slots=True)
class _Pending:
    """A reliable message waiting for its ACK (mutable: internal to RadioCore)."""

    msg: Message
    next_t: float
    attempts: list[tuple[int, float, int, int]]  # (AEAD counter, send time, bytes, fragments)


_KIND_NAMES = {k: k.name.lower() for k in MessageKind}


def _frag(wire: list[bytes]) -> dict[str, int]:
    """The /radio record's ``fragments`` field: only for a datagram sent in pieces."""
    return {"fragments": len(wire)} if len(wire) > 1 else {}


#: Attempts of given-up messages remembered for their late ACKs (about 16 messages).
GIVEN_UP_MEMORY = 64


class RadioCore:
    """ACK/retry state machine of one agent, pure and time-explicit.

    Parameters
    ----------
    codec : Codec
        Encodes and authenticates; its counter and replay window live on in it.
    policy : RetryPolicy
        Retry spacing and budget, memory bounds.
    rng : numpy.random.Generator, optional
        For the retry jitter; required when ``policy.jitter_frac > 0``.
    on_packet : callable, optional
        Receives one ``/radio`` record per datagram (module docstring).
    mtu_bytes : int, optional
        Largest datagram the radio carries; None: no limit.
    fragment : bool
        A datagram above ``mtu_bytes`` goes as fragments (``onboard.link.fragments``),
        reassembled by the peer before decoding; False refuses it (``refused_mtu``).
    reassembly_timeout_s : float
        An incomplete group of received fragments is dropped this long after its first.
    """

    def __init__(self, codec: Codec, policy: RetryPolicy | None = None,
                 rng: np.random.Generator | None = None,
                 on_packet: PacketCallback | None = None, mtu_bytes: int | None = None,
                 *, fragment: bool = True, reassembly_timeout_s: float = 2.0) -> None:
        if mtu_bytes is not None and not (isinstance(mtu_bytes, int) and mtu_bytes > 0):
            raise ValueError(f"mtu_bytes must be a positive integer or None, got {mtu_bytes!r}")
        self.mtu_bytes = mtu_bytes
        self.fragment = fragment
        self._reasm = Reassembler(reassembly_timeout_s)
        # Group numbers start from the session id, so a reboot's groups do not meet the
        # previous boot's partial ones at the receiver.
        self._group = codec.session_id & 0xFFFFFFFF
        self.codec = codec
        self.policy = policy or RetryPolicy()
        if self.policy.jitter_frac > 0 and rng is None:
            raise ValueError("rng is required when policy.jitter_frac > 0")
        self._rng = rng
        self._on_packet = on_packet
        self._spacing_s = self.policy.spacing_s
        self._pending: dict[tuple[int, int], _Pending] = {}
        self._seen: set[tuple[int, int]] = set()
        self._seen_order: deque[tuple[int, int]] = deque()
        self._ack_seq = 0
        self._rtt: deque[float] = deque(maxlen=256)
        # Send times of the attempts of messages given up on, by AEAD counter: an ACK that
        # comes after giving up is still a round trip. Without it a link slower than the
        # retries' span (4 x 0.1 s against 0.57 s with 0.29 s of unknown delay) never gave
        # a sample, the spacing never grew, and every S_S went out four times.
        self._given_up_sent: dict[int, float] = {}
        self._n: dict[str, int] = dict.fromkeys(
            ("datagrams_sent", "bytes_sent", "messages_sent", "reliable_sent", "retries",
             "acked", "gave_up", "superseded", "queue_drops", "late_acks", "acks_sent",
             "received", "duplicates", "hellos_sent", "older_data", "refused_mtu",
             "fragments_sent", "fragments_received"), 0)
        # Newest S_S send time applied per peer session (monotone data) and the session
        # that said it gave up control (blacked out from then on).
        self._newest_data_s: dict[int, float] = {}
        self._degraded_session: int | None = None
        # Outcomes of this agent's own attempts, for its delay estimator (take_attempts),
        # and the unanswered requests (seq -> send time) whose reply is their tx status.
        self._reports: deque[LinkAttempt] = deque(maxlen=1024)
        self._asked: dict[int, float] = {}

    # ------------------------------------------------------------------ public API

    @property
    def spacing_s(self) -> float:
        return self._spacing_s

    def set_spacing(self, spacing_s: float) -> None:
        """New retry spacing [s] for waits scheduled from now on."""
        if not (spacing_s > 0 and math.isfinite(spacing_s)):
            raise ValueError(f"spacing_s must be finite and > 0, got {spacing_s}")
        self._spacing_s = float(spacing_s)

    @property
    def pending(self) -> int:
        """Reliable messages still waiting for their ACK."""
        return len(self._pending)

    def next_due_s(self) -> float | None:
        """Earliest time :meth:`due` has work, or None."""
        return min((p.next_t for p in self._pending.values()), default=None)

    def quiet_until(self) -> float:
        """The earliest time [s] at which :meth:`due` may send, report or change anything:
        a retry, a request's answer timeout, a fragment group's expiry, a hello. Before
        it, with nothing received or sent, :meth:`due` returns ``[]`` and changes nothing
        (a shell that knows that, the lockstep, need not call it)."""
        return min(self.next_due_s() or math.inf,
                   min(self._asked.values(), default=math.inf) + REQUEST_ANSWER_TIMEOUT_S,
                   self._reasm.next_expiry_s(), self.codec.hellos_due_s())

    def send(self, t: float, msg: Message, reliable: bool | None = None) -> list[bytes]:
        """Datagrams to transmit now for ``msg`` (one); reliable ones are kept for retry.

        ``reliable=None`` uses the kind's default (:data:`RELIABLE_BY_DEFAULT`). Encoding
        errors (too large, no key, foreign sender id) raise as in :meth:`Codec.encode`. A
        datagram larger than the radio's ``mtu_bytes`` is refused: no datagram, the
        ``refused_mtu`` counter, and a tx record with ``outcome="refused_mtu"``.
        """
        if reliable is None:
            reliable = msg.kind in RELIABLE_BY_DEFAULT
        if reliable and msg.kind is MessageKind.ACK:
            raise ValueError("an Ack cannot be sent reliably (ACKs are not acknowledged)")
        data = self.codec.encode(msg, ack_requested=reliable)
        wire = self._wire(data)
        if wire is None:
            # Refused in the open (counted, and a /radio record with outcome
            # refused_mtu), never handed to a radio that would drop it silently.
            self._n["refused_mtu"] += 1
            self._emit(t, "tx", msg, len(data), False, attempt=0, outcome="refused_mtu",
                       mtu_bytes=self.mtu_bytes)
            return []
        self._n["messages_sent"] += 1
        self._count_tx(wire)
        if isinstance(msg, Request) and not reliable:
            self._ask(t, msg.seq)
        if not reliable:
            self._emit(t, "tx", msg, len(data), None, attempt=0, **_frag(wire))
            return wire
        self._n["reliable_sent"] += 1
        if self.policy.supersede:
            for key in [k for k in self._pending if k[0] == msg.kind]:
                self._resolve(key, "superseded")
        if len(self._pending) >= self.policy.max_pending:
            oldest = min(self._pending, key=lambda k: self._pending[k].attempts[0][1])
            self._resolve(oldest, "dropped")
        key = (int(msg.kind), msg.seq)
        if key in self._pending:  # the application reused a seq: the new message wins
            self._resolve(key, "superseded")
        self._pending[key] = _Pending(msg, self._after(t),
                                      [(self.codec.next_counter - 1, t, len(data), len(wire))])
        return wire

    def due(self, t: float) -> list[bytes]:
        """Retransmissions due at ``t``; gives up on messages whose budget is spent."""
        out: list[bytes] = []
        self._expire_fragments(t)
        for seq in [q for q, ts in self._asked.items() if t - ts > REQUEST_ANSWER_TIMEOUT_S]:
            self._reports.append(LinkAttempt(self._asked.pop(seq), True))
        for key in [k for k, p in self._pending.items() if p.next_t <= t]:
            p = self._pending[key]
            if len(p.attempts) >= self.policy.max_attempts:
                self._resolve(key, "gave_up")
                continue
            data = self.codec.encode(p.msg, ack_requested=True, attempt=len(p.attempts))
            wire = self._wire(data) or []  # it fitted the first time: the same size now
            p.attempts.append((self.codec.next_counter - 1, t, len(data), len(wire)))
            p.next_t = self._after(t)
            self._n["retries"] += 1
            self._count_tx(wire)
            out.extend(wire)
        return out + self._hellos(t)

    @property
    def peer_degraded(self) -> bool:
        """The peer's current session sent :class:`Degraded`: it gave up control."""
        return (self._degraded_session is not None
                and self._degraded_session == self.codec.peer_session)

    def _hellos(self, t: float) -> list[bytes]:
        out = []
        for data in self.codec.hellos(t):
            wire = self._wire(data) or []
            self._n["hellos_sent"] += 1
            self._count_tx(wire)
            self._record({"t": t, "direction": "tx", "kind": "hello", "seq": -1,
                          "nbytes": len(data), "delivered": None, **_frag(wire)})
            out.extend(wire)
        return out

    def receive(self, t: float, data: bytes) -> tuple[list[Received], list[bytes]]:
        """Process one datagram received at ``t``: (messages for the application, ACKs).

        Never raises on the datagram's content; rejected datagrams are counted by reason in
        ``codec.error_counts`` and reported with ``kind="rejected"`` and their ``reason``.
        A fragment is held until its datagram is whole (then decoded as one); rejected
        fragments and timed-out groups are reported the same way (``fragment_*`` reasons,
        counted in ``RadioStats.fragment_errors``).
        """
        nfrag = 1
        if is_fragment(data):
            self._n["fragments_received"] += 1
            got = self._reasm.accept(t, data)
            self._report_fragment_errors(t, got.expired, len(data))
            if got.error is not None:
                self._report_fragment_errors(t, (got.error,), len(data))
            if got.data is None:
                return [], []
            data, nfrag = got.data, -1  # -1: this datagram came in fragments
        res = self.codec.decode(data, t)
        if not res.ok:
            self._record({"t": t, "direction": "rx", "kind": "rejected", "seq": -1,
                          "nbytes": res.nbytes, "reason": res.error.value})
            return [], self._hellos(t)
        msg = res.msg
        if isinstance(msg, Hello):  # the codec's handshake: nothing for the application
            self._emit(t, "rx", msg, res.nbytes, None, attempt=res.attempt)
            return [], self._hellos(t)
        if res.session == self._degraded_session:
            # The peer gave up control: a blackout from then on (no delivery, no ACK).
            self.codec.error_counts["peer_degraded"] += 1
            return [], []
        if isinstance(msg, Degraded):
            self._degraded_session = res.session
            self._emit(t, "rx", msg, res.nbytes, None, attempt=res.attempt, reason=msg.reason)
            return [], []
        acks: list[bytes] = []
        if res.ack_requested and msg.kind is not MessageKind.ACK:
            acks.extend(self._ack(t, msg, res.counter))
        if isinstance(msg, Ack):
            self._on_ack(t, msg)
        else:
            key = (int(msg.kind), msg.seq)
            if key in self._seen:
                self._n["duplicates"] += 1
                self._emit(t, "rx", msg, res.nbytes, None, attempt=res.attempt, duplicate=True)
                return [], acks
            self._remember(key)
        if isinstance(msg, StandOnData) and msg.reply_to in self._asked:
            # The reply is the request's tx status: it got through, half the round trip.
            t_req = self._asked.pop(msg.reply_to)
            self._reports.append(LinkAttempt(t_req, False, max(t - t_req, 0.0) / 2.0))
        if isinstance(msg, StandOnData):
            # Monotone data: an S_S older than one already applied (held back in the
            # channel, or a retry overtaken by its successor) would replace newer w_S.
            newest = self._newest_data_s.get(res.session, -math.inf)
            if msg.t_send_s < newest:
                self._n["older_data"] += 1
                self._emit(t, "rx", msg, res.nbytes, None, attempt=res.attempt,
                           older_than_applied=True)
                return [], acks
            self._newest_data_s = {res.session: msg.t_send_s}
        self._n["received"] += 1
        self._emit(t, "rx", msg, res.nbytes, None, attempt=res.attempt,
                   **({"reassembled": True} if nfrag < 0 else {}))
        return [Received(msg, t, res.src, res.attempt, res.nbytes)], acks

    def take_attempts(self) -> list[LinkAttempt]:
        """The outcomes of this agent's attempts resolved since the last call, oldest
        resolution first (``onboard.units.interfaces.LinkAttempt``, for the estimator D).

        A UDP socket has no tx status, so an attempt is one datagram through the radio, its
        outcome what came back: a reliable message's attempt is delivered when its ACK
        names it (its delay half the round trip) and lost when the message was given up or
        another attempt was ACKed; an unreliable request is delivered when a reply names
        it and lost when the next request goes out unanswered (the control unit resent
        it: the article's ``2 tau`` rule) or after ``REQUEST_ANSWER_TIMEOUT_S``. Superseded
        and pending messages are not reported (their outcome is unknown).
        """
        out = list(self._reports)
        self._reports.clear()
        return out

    def stats(self) -> RadioStats:
        errors = {k: v for k, v in self._reasm.counts.items() if k != "reassembled"}
        return RadioStats(**self._n, decode_errors=dict(self.codec.error_counts),
                          rtt_samples_s=tuple(self._rtt), peer_degraded=self.peer_degraded,
                          reassembled=self._reasm.counts["reassembled"],
                          fragment_errors=errors)

    def abandon_pending(self) -> int:
        """Forget every unacknowledged message (end of a run), reporting its datagrams
        with ``outcome="unresolved"`` and ``delivered=None`` so the log holds every
        transmission; returns how many messages were pending."""
        keys = list(self._pending)
        for key in keys:
            self._resolve(key, "unresolved")
        return len(keys)

    # ------------------------------------------------------------------- internals

    def _after(self, t: float) -> float:
        jitter = self.policy.jitter_frac
        u = self._rng.uniform(-1.0, 1.0) if jitter > 0 else 0.0
        return t + self._spacing_s * (1.0 + jitter * u)

    def _wire(self, data: bytes) -> list[bytes] | None:
        """``data`` as datagrams that fit the MTU, or None when it must be refused."""
        if self.mtu_bytes is None or len(data) <= self.mtu_bytes:
            return [data]
        if not self.fragment:
            return None
        try:
            wire = split(data, self.mtu_bytes, self.codec.local_id, self._group)
        except ValueError:
            return None  # more than 255 fragments, or an MTU below the fragment header
        self._group = (self._group + 1) & 0xFFFFFFFF
        return wire

    def _ask(self, t: float, seq: int) -> None:
        for q in list(self._asked):  # sent again or superseded unanswered: lost
            self._reports.append(LinkAttempt(self._asked.pop(q), True))
        self._asked[seq] = t

    def _count_tx(self, wire: list[bytes]) -> None:
        self._n["datagrams_sent"] += len(wire)
        self._n["bytes_sent"] += sum(map(len, wire))
        if len(wire) > 1:
            self._n["fragments_sent"] += len(wire)

    def _expire_fragments(self, t: float) -> None:
        self._report_fragment_errors(t, self._reasm.expire(t), 0)

    def _report_fragment_errors(self, t: float, errors: tuple, nbytes: int) -> None:
        for e in errors:
            self._record({"t": t, "direction": "rx", "kind": "rejected", "seq": -1,
                          "nbytes": nbytes, "reason": e.value})

    def _ack(self, t: float, msg: Message, counter: int) -> list[bytes]:
        ack = Ack(self.codec.local_id, self._ack_seq, t, msg.kind, msg.seq, counter)
        self._ack_seq = (self._ack_seq + 1) & 0xFFFFFFFF
        data = self.codec.encode(ack)
        wire = self._wire(data) or []  # an ACK above 255 fragments: no MTU is that small
        self._n["acks_sent"] += 1
        self._count_tx(wire)
        self._emit(t, "tx", ack, len(data), None, attempt=0, acked_kind=_KIND_NAMES[msg.kind],
                   acked_seq=msg.seq, **_frag(wire))
        return wire

    def _on_ack(self, t: float, ack: Ack) -> None:
        key = (int(ack.acked_kind), ack.acked_seq)
        p = self._pending.get(key)
        if p is None:
            self._n["late_acks"] += 1  # resolved already: a duplicate ACK, or one after giving up
            t_sent = self._given_up_sent.pop(ack.acked_counter, None)
            if t_sent is not None:
                self._rtt.append(t - t_sent)
            return
        sent = {c: ts for c, ts, _, _ in p.attempts}
        rtt = t - sent[ack.acked_counter] if ack.acked_counter in sent else None
        if rtt is not None:
            self._rtt.append(rtt)
        self._resolve(key, "acked", acked_counter=ack.acked_counter, rtt_s=rtt)

    def _resolve(self, key: tuple[int, int], outcome: str, acked_counter: int | None = None,
                 rtt_s: float | None = None) -> None:
        p = self._pending.pop(key)
        if outcome == "gave_up":
            self._given_up_sent.update((c, ts) for c, ts, _, _ in p.attempts)
            while len(self._given_up_sent) > GIVEN_UP_MEMORY:
                self._given_up_sent.pop(next(iter(self._given_up_sent)))
        counter_name = {"acked": "acked", "gave_up": "gave_up", "superseded": "superseded",
                        "dropped": "queue_drops"}.get(outcome)
        if counter_name is not None:
            self._n[counter_name] += 1
        for i, (counter, ts, nbytes, nfrag) in enumerate(p.attempts):
            if outcome in ("acked", "gave_up"):
                delivered: bool | None = counter == acked_counter
            else:
                delivered = None  # its ACK may still be on the way: unknown
            extra = {"rtt_s": rtt_s} if delivered else {}
            if nfrag > 1:
                extra["fragments"] = nfrag
            if delivered is not None:
                half = rtt_s / 2.0 if delivered and rtt_s is not None else None
                self._reports.append(LinkAttempt(ts, not delivered, half))
            self._emit(ts, "tx", p.msg, nbytes, delivered, attempt=i, outcome=outcome, **extra)

    def _remember(self, key: tuple[int, int]) -> None:
        self._seen.add(key)
        self._seen_order.append(key)
        if len(self._seen_order) > self.policy.dedup_memory:
            self._seen.discard(self._seen_order.popleft())

    def _emit(self, t: float, direction: str, msg: Message, nbytes: int,
              delivered: bool | None, **extra: Any) -> None:
        if self._on_packet is not None:
            self._record({"t": t, "direction": direction, "kind": _KIND_NAMES[msg.kind],
                          "seq": msg.seq, "nbytes": nbytes, "delivered": delivered, **extra})

    def _record(self, record: PacketRecord) -> None:
        if self._on_packet is not None:
            self._on_packet(record)


class UdpRadio:
    """:class:`RadioCore` on a non-blocking UDP socket.

    Parameters
    ----------
    local_addr, peer_addr : (host, port)
        Where this agent listens, and where it sends (the peer, or the radio emulator's
        port for this agent on the bench). Datagrams are accepted from any address: the
        AEAD, not the address, says who sent them.
    codec : Codec
        This agent's codec (keys towards the peer).
    clock : callable, optional
        Returns the agent's time [s] for :meth:`send`; default ``time.monotonic``.
    rng : numpy.random.Generator, optional
        Retry jitter (seed it for repeatable runs).
    policy : RetryPolicy, optional
    on_packet : callable, optional
        ``/radio`` records (see :class:`RadioCore`).
    max_tx_queue : int
        Datagrams held while the socket buffer is full; beyond it the oldest is dropped.
    max_rx_per_poll : int
        Datagrams read per :meth:`poll`, so a flood cannot hold the caller's loop.
    mtu_bytes : int, optional
        The radio's MTU (the scenario channel's): larger datagrams go as fragments.
    """

    def __init__(self, local_addr: tuple[str, int], peer_addr: tuple[str, int], codec: Codec,
                 clock: Callable[[], float] = time.monotonic,
                 rng: np.random.Generator | None = None, policy: RetryPolicy | None = None,
                 on_packet: PacketCallback | None = None, *, max_tx_queue: int = 64,
                 max_rx_per_poll: int = 256, mtu_bytes: int | None = None) -> None:
        policy = policy or RetryPolicy()
        if rng is None and policy.jitter_frac > 0:
            rng = np.random.default_rng()
        self.core = RadioCore(codec, policy, rng, on_packet, mtu_bytes)
        self.peer_addr = peer_addr
        self._clock = clock
        self._tx: deque[bytes] = deque()
        self._max_tx_queue = max_tx_queue
        self._max_rx = max_rx_per_poll
        self._tx_errors = self._tx_drops = self._rx_errors = 0
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.setblocking(False)
            self._sock.bind(local_addr)
        except OSError:
            self._sock.close()
            raise

    @property
    def local_addr(self) -> tuple[str, int]:
        return self._sock.getsockname()

    def fileno(self) -> int:
        """The socket's descriptor, for ``select`` in the caller's loop."""
        return self._sock.fileno()

    def send(self, msg: Message, reliable: bool | None = None) -> None:
        """Queue and send ``msg`` now (never blocks); reliable ones are retried by
        :meth:`poll`."""
        self._queue(self.core.send(self._clock(), msg, reliable))

    def poll(self, now_s: float | None = None) -> list[Received]:
        """Read every waiting datagram (up to ``max_rx_per_poll``), ACK reliable ones, send
        due retries; returns the new messages. Never blocks."""
        now = self._clock() if now_s is None else now_s
        out: list[Received] = []
        for _ in range(self._max_rx):
            try:
                # one byte more than the limit, so an oversized datagram is seen as such
                data, addr = self._sock.recvfrom(MAX_DATAGRAM_BYTES + 1)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                self._rx_errors += 1  # e.g. an ICMP error reported on the socket
                continue
            msgs, acks = self.core.receive(now, data)
            self._queue(acks)
            out.extend(Received(r.msg, r.t_rx_s, r.src, r.attempt, r.nbytes, addr)
                       for r in msgs)
        self._queue(self.core.due(now))
        return out

    def stats(self) -> RadioStats:
        s = self.core.stats().as_dict()
        s.update(tx_errors=self._tx_errors, tx_queue_drops=self._tx_drops,
                 rx_errors=self._rx_errors)
        return RadioStats(**s)

    def close(self) -> None:
        """Report still-pending messages (:meth:`RadioCore.abandon_pending`), close."""
        self.core.abandon_pending()
        self._sock.close()

    def __enter__(self) -> UdpRadio:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _queue(self, datagrams: list[bytes]) -> None:
        for d in datagrams:
            if len(self._tx) >= self._max_tx_queue:
                self._tx.popleft()
                self._tx_drops += 1
            self._tx.append(d)
        while self._tx:
            try:
                self._sock.sendto(self._tx[0], self.peer_addr)
            except (BlockingIOError, InterruptedError):
                return  # socket buffer full: keep the rest for the next call
            except OSError:
                self._tx_errors += 1  # unreachable peer and the like: this datagram is lost
            self._tx.popleft()
