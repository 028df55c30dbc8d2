"""Inter-agent messages: types, binary wire format, authentication, replay protection, keys.

The stand-on agent ``P_S`` and the give-way agent ``P_G`` exchange these messages
(method.md sections 4 and 8):

* :class:`StandOnData` -- ``S_S``: the stand-on's state at its send time and its remaining
  trajectory ``w_S`` as Bezier segments, sent on request, at scheduled times or pushed
  when its trajectory changes;
* :class:`Request` -- ``R_G``: the give-way's request, carrying the schedule of future
  communication times ``t_c,k+j``;
* :class:`Ack` -- acknowledges one message (kind and sequence number);
* :class:`Heartbeat` -- liveness;
* :class:`Hello` -- the session handshake (the codec's own business);
* :class:`Degraded` -- the sender gave up control.

:class:`Codec` turns them into authenticated datagrams and back. Every datagram is

``header (35 B, associated data) || ChaCha20-Poly1305(payload) || tag (16 B)``

with a 96-bit nonce ``sender id (4 B) || counter (8 B)`` under the key of the sender's
*session*: each boot draws a random 64-bit session id (the shell does), the key is
HKDF-SHA256 of the pre-shared key, both ids, the session id and the mission id, and the
counter counts from 0 per datagram, retransmissions included. So no nonce repeats across
reboots whatever the clock says, a datagram reflected to its sender cannot authenticate,
and a recording of another mission fails the tag. A receiver delivers only datagrams of
the peer session a challenge handshake confirmed (:meth:`Codec.hellos`), with one 64-entry
sliding window per session (duplicates refused, reordering accepted). Without a key
nothing is accepted. docs/messages.md has the field tables.

:meth:`Codec.decode` never raises: every failure is a :class:`DecodeResult` carrying a
:class:`DecodeError` reason, counted in :attr:`Codec.error_counts`. The codec holds state
(its counter, the sessions and their windows) but never reads a clock, a socket or the OS
RNG: the receive time is an argument and the challenges come from an injected generator.
"""

from __future__ import annotations

import enum
import math
import struct
from collections import Counter
from dataclasses import dataclass, field
from itertools import pairwise
from typing import TYPE_CHECKING, Any

import numpy as np
from cryptography.exceptions import InvalidTag
from cryptography.hazmat.primitives.ciphers.aead import ChaCha20Poly1305

from onboard.link.crypto import (
    MAX_COUNTER,
    MAX_ID,
    MAX_SESSION,
    LinkKeys,
    ReplayWindow,
)
from onboard.link.crypto import check_int as _check_int

__all__ = [
    "Ack",
    "Codec",
    "DecodeError",
    "DecodeResult",
    "FLOAT32_REL_ERROR",
    "HEADER_BYTES",
    "Degraded",
    "Heartbeat",
    "Hello",
    "MAX_ATTEMPT",
    "MAX_DATAGRAM_BYTES",
    "MAX_DEGREE",
    "MAX_SCHEDULE",
    "MAX_SEQ",
    "MIN_DATAGRAM_BYTES",
    "Message",
    "MessageKind",
    "MessageTooLarge",
    "NoKeyError",
    "Request",
    "StandOnData",
    "TAG_BYTES",
    "TrajectorySegment",
    "WIRE_VERSION",
    "AGENT_GROUND",
    "AGENT_QUADROTOR",
    "AGENT_UNSTATED",
    "decode_payload",
    "encode_payload",
]

if TYPE_CHECKING:  # only for annotations; see StandOnData.trajectory for the runtime import
    from onboard.trajectories.trajectory import Trajectory

WIRE_VERSION = 5
"""Wire format version; a receiver refuses any other (``bad_version``). 3: the
stand-on's measured state and tracking bound in ``StandOnData``, and the clock stamps of
``StandOnData`` and ``Request`` (issue 12). 4: the stand-on's agent type and motion limits
in ``StandOnData`` (issue 16: the give-way's set of a ground robot is planar)."""

#: ``StandOnData.agent_type`` values: limits not stated (the give-way keeps its briefing),
#: an aircraft (quadrotor), a ground robot (moves in its plane only).
AGENT_UNSTATED, AGENT_QUADROTOR, AGENT_GROUND = 0, 1, 2

TAG_BYTES = 16
# Ethernet/Wi-Fi MTU 1500 minus IPv4 (20) and UDP (8) headers: a larger datagram would be
# fragmented, and on a lossy link losing any fragment loses the datagram.
MAX_DATAGRAM_BYTES = 1472
MAX_SCHEDULE = 64
MAX_DEGREE = 15
MAX_SEQ = 0xFFFFFFFF
MAX_ATTEMPT = 15
FLOAT32_REL_ERROR = 2.0**-24
"""Relative rounding error of a float32 field (half an ulp): positions sent relative to
``p_m`` are exact to ``|x - p_m| * 2**-24`` (60 um at 1 km)."""

# version, kind, flags, src, dst, session, seq, counter, t_send_s
_HEADER = struct.Struct("<BBBHHQIQd")
HEADER_BYTES = _HEADER.size
MIN_DATAGRAM_BYTES = HEADER_BYTES + TAG_BYTES
_NONCE = struct.Struct(">IQ")  # sender id (4 B) || counter (8 B), the reliability.md nonce
_FLAG_ACK_REQUESTED = 0x01
_ATTEMPT_SHIFT = 4

_SSD_HEAD = struct.Struct("<IB3d3f3fB")  # reply_to, flags, p_m, v_mps, a_mps2, n_segments
_SSD_MEAS = struct.Struct("<d3f3ff")  # t_meas_s, p_meas_m - p_m, v_meas_mps, tracking_bound_m
_SEG_HEAD = struct.Struct("<ddB")  # t0_s, t1_s, degree
_SSD_TAIL = struct.Struct("<d")  # t_request_rx_s, after the segments
# agent_type, v_max_mps, a_h_max_mps2, a_z_min_mps2, a_z_max_mps2: last (wire 4). Doubles,
# so the bounds arrive exactly (a float32 could round a bound below the true one).
_SSD_MOTION = struct.Struct("<B4d")
# echo_t_sent_s, echo_t_rx_s, tracking_bound_m, after the schedule
_REQ_TAIL = struct.Struct("<ddf")
_ACK = struct.Struct("<BIQ")  # acked kind, acked seq, acked counter
_HEARTBEAT = struct.Struct("<H")  # status bits
_HELLO = struct.Struct("<QQQ")  # challenge, to_session, echo
_DEGRADED = struct.Struct("<H")  # reason
_F32_MAX = float(np.finfo(np.float32).max)


class MessageKind(enum.IntEnum):
    """Message type byte of the header."""

    STAND_ON_DATA = 1
    REQUEST = 2
    ACK = 3
    HEARTBEAT = 4
    HELLO = 5
    DEGRADED = 6


class DecodeError(enum.Enum):
    """Why :meth:`Codec.decode` refused a datagram, in the order the checks run."""

    NO_KEY = "no_key"
    TOO_SHORT = "too_short"
    TOO_LONG = "too_long"
    BAD_VERSION = "bad_version"
    BAD_TYPE = "bad_type"
    WRONG_DESTINATION = "wrong_destination"
    UNKNOWN_SOURCE = "unknown_source"
    REPLAY = "replay"
    AUTH_FAILED = "auth_failed"
    STALE = "stale"
    UNVERIFIED_SESSION = "unverified_session"
    """Authentic, but of a peer session no handshake has confirmed yet (a reboot of the
    peer, or a recording of an earlier boot): held back, answered with a challenge."""
    MALFORMED_PAYLOAD = "malformed_payload"
    INTERNAL = "internal_error"
    """A bug in the decoder (or input that is not bytes): counted apart so it cannot hide
    among malformed payloads; the fuzz tests expect none."""


class MessageTooLarge(ValueError):
    """The encoded message would not fit in :data:`MAX_DATAGRAM_BYTES`."""


class NoKeyError(RuntimeError):
    """Encoding was asked of a codec without keys (fail closed: nothing is sent)."""


# --------------------------------------------------------------------------- messages


def _check_time(name: str, value: Any) -> float:
    try:
        t = float(value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a finite float in seconds, got {value!r}") from exc
    if not math.isfinite(t):
        raise ValueError(f"{name} must be a finite float in seconds, got {value!r}")
    return t


def _check_stamp(name: str, value: Any) -> float:
    """A clock stamp: a finite time [s], or NaN for "none"."""
    try:
        t = float(value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a float in seconds or NaN, got {value!r}") from exc
    if math.isinf(t):
        raise ValueError(f"{name} must be finite or NaN, got {value!r}")
    return t


def _check_bound(value: Any) -> float:
    """A stated tracking bound [m]: finite, >= 0 and within float32 (it travels as f32)."""
    try:
        bound = float(value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"tracking_bound_m must be a float in metres, got {value!r}") from exc
    if not 0.0 <= bound <= _F32_MAX:  # NaN fails too
        raise ValueError(f"tracking_bound_m must be finite and >= 0 m, got {bound!r}")
    return bound


def _frozen_array(name: str, value: Any, shape: tuple[int | None, ...]) -> np.ndarray:
    arr = np.array(value, dtype=np.float64)  # a copy: the caller's array may change later
    if arr.ndim != len(shape) or any(
            s is not None and s != n for s, n in zip(shape, arr.shape, strict=True)):
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    # one reduction for both checks (NaN fails the comparison): this runs per decoded segment
    if arr.size and not np.abs(arr).max() <= _F32_MAX:
        raise ValueError(f"{name} must be finite and within the float32 range "
                         f"(|x| <= {_F32_MAX:.3g})")
    arr.flags.writeable = False
    return arr


def _set(obj: object, name: str, value: Any) -> None:
    object.__setattr__(obj, name, value)  # normalising fields of a frozen dataclass


def _check_motion(msg: Any) -> None:
    """The stated agent type and limits: none (all zero) or a usable set of bounds."""
    _set(msg, "agent_type", _check_int("agent_type", msg.agent_type, 0, AGENT_GROUND))
    names = ("v_max_mps", "a_h_max_mps2", "a_z_min_mps2", "a_z_max_mps2")
    vals = [float(getattr(msg, n)) for n in names]
    if not all(math.isfinite(v) for v in vals):
        raise ValueError(f"motion limits must be finite, got {dict(zip(names, vals, strict=True))}")
    if msg.agent_type == AGENT_UNSTATED:
        if any(vals):
            raise ValueError("motion limits need an agent_type (they are 0 when unstated)")
    elif not (vals[0] > 0.0 and vals[1] > 0.0 and vals[2] < vals[3]):
        raise ValueError(f"motion limits need v_max_mps > 0, a_h_max_mps2 > 0 and "
                         f"a_z_min_mps2 < a_z_max_mps2, got {dict(zip(names, vals, strict=True))}")
    for n, v in zip(names, vals, strict=True):
        _set(msg, n, v)


def _check_common(msg: Any) -> None:
    _set(msg, "sender_id", _check_int("sender_id", msg.sender_id, 0, MAX_ID))
    _set(msg, "seq", _check_int("seq", msg.seq, 0, MAX_SEQ))
    _set(msg, "t_send_s", _check_time("t_send_s", msg.t_send_s))


@dataclass(frozen=True, slots=True, eq=False)
class TrajectorySegment:
    """One Bezier segment ``w(t) = sum_k b_k B_k^m(u)``, ``u = (t - t0_s)/(t1_s - t0_s)``.

    Attributes
    ----------
    t0_s, t1_s : float
        Segment interval [s, sender clock], ``t0_s < t1_s``.
    points_m : numpy.ndarray, shape (m + 1, 3)
        Control points ``b_0 .. b_m`` [m, ENU world frame], degree ``1 <= m <= 15``.
    """

    t0_s: float
    t1_s: float
    points_m: np.ndarray

    def __post_init__(self) -> None:
        _set(self, "t0_s", _check_time("segment t0_s", self.t0_s))
        _set(self, "t1_s", _check_time("segment t1_s", self.t1_s))
        if not self.t0_s < self.t1_s:
            raise ValueError(f"segment needs t0_s < t1_s, got [{self.t0_s}, {self.t1_s}]")
        pts = _frozen_array("segment points_m", self.points_m, (None, 3))
        if not 2 <= pts.shape[0] <= MAX_DEGREE + 1:
            raise ValueError(
                f"segment points_m needs 2..{MAX_DEGREE + 1} rows (degree 1..{MAX_DEGREE}), "
                f"got {pts.shape[0]}"
            )
        _set(self, "points_m", pts)

    @property
    def degree(self) -> int:
        return self.points_m.shape[0] - 1


@dataclass(frozen=True, slots=True, eq=False)
class StandOnData:
    """``S_S``: the stand-on agent's state and remaining trajectory ``w_S``.

    Attributes
    ----------
    sender_id : int
        Sender's agent id (0..65535; the MAVLink system id on the bench).
    seq : int
        Message sequence number (0..2**32-1), chosen by the sender's control unit.
    t_send_s : float
        Time the state refers to and the message was sent [s, sender clock].
    p_m, v_mps, a_mps2 : numpy.ndarray, shape (3,)
        Reference position [m], velocity [m/s], acceleration [m/s^2] at ``t_send_s``
        (``w_S(t_send_s)``), ENU world frame.
    segments : tuple of TrajectorySegment
        Remaining trajectory ``w_S`` (may be empty), in time order.
    reply_to : int
        Sequence number of the :class:`Request` this answers, 0 for a push.
    changed : bool
        True when the stand-on changed its trajectory since its last ``S_S``.
    p_meas_m, v_meas_mps : numpy.ndarray, shape (3,), optional
        The stand-on's measured (estimated) position [m] and velocity [m/s], ENU, at
        ``t_meas_s``; default the reference ``p_m`` / ``v_mps`` (nothing measured).
    t_meas_s : float, optional
        Time of that estimate [s, sender clock], at most ``t_send_s``; default ``t_send_s``.
    tracking_bound_m : float
        The stand-on's current tracking bound [m]: its declared bound, or the largest error
        it measured when that is larger (issue 12); 0 when the sender states none.
    t_request_rx_s : float
        When the request ``reply_to`` arrived [s, sender clock] (``t2`` of the clock
        exchange, ``t_send_s`` is its ``t3``); NaN for a push.
    agent_type : int
        ``AGENT_UNSTATED`` (0, the limits below are 0 and unused), ``AGENT_QUADROTOR`` (1)
        or ``AGENT_GROUND`` (2).
    v_max_mps, a_h_max_mps2, a_z_min_mps2, a_z_max_mps2 : float
        The stand-on's motion limits (``onboard.units.prediction.MotionLimits``) the
        give-way's prediction set uses: speed cap, horizontal acceleration, vertical range.
    """

    sender_id: int
    seq: int
    t_send_s: float
    p_m: np.ndarray
    v_mps: np.ndarray
    a_mps2: np.ndarray
    segments: tuple[TrajectorySegment, ...] = ()
    reply_to: int = 0
    changed: bool = False
    p_meas_m: np.ndarray | None = None
    v_meas_mps: np.ndarray | None = None
    t_meas_s: float | None = None
    tracking_bound_m: float = 0.0
    t_request_rx_s: float = math.nan
    agent_type: int = AGENT_UNSTATED
    v_max_mps: float = 0.0
    a_h_max_mps2: float = 0.0
    a_z_min_mps2: float = 0.0
    a_z_max_mps2: float = 0.0

    kind = MessageKind.STAND_ON_DATA

    def __post_init__(self) -> None:
        _check_common(self)
        for name in ("p_m", "v_mps", "a_mps2"):
            _set(self, name, _frozen_array(name, getattr(self, name), (3,)))
        segs = tuple(self.segments)
        if len(segs) > 255:
            raise ValueError(f"segments: at most 255, got {len(segs)}")
        if not all(isinstance(s, TrajectorySegment) for s in segs):
            raise ValueError("segments must be TrajectorySegment instances")
        if any(b.t0_s < a.t1_s for a, b in pairwise(segs)):
            raise ValueError("segments must be in time order and must not overlap")
        _set(self, "segments", segs)
        _set(self, "reply_to", _check_int("reply_to", self.reply_to, 0, MAX_SEQ))
        if not isinstance(self.changed, bool | np.bool_):
            raise ValueError(f"changed must be a bool, got {self.changed!r}")
        _set(self, "changed", bool(self.changed))
        for name, ref in (("p_meas_m", self.p_m), ("v_meas_mps", self.v_mps)):
            value = getattr(self, name)
            _set(self, name, ref if value is None else _frozen_array(name, value, (3,)))
        t_meas = self.t_send_s if self.t_meas_s is None else _check_time("t_meas_s",
                                                                          self.t_meas_s)
        if t_meas > self.t_send_s:
            raise ValueError(f"t_meas_s must not be after t_send_s={self.t_send_s!r}, "
                             f"got {t_meas!r}")
        _set(self, "t_meas_s", t_meas)
        _set(self, "tracking_bound_m", _check_bound(self.tracking_bound_m))
        _set(self, "t_request_rx_s", _check_stamp("t_request_rx_s", self.t_request_rx_s))
        _check_motion(self)

    @staticmethod
    def segments_from(trajectory: Any) -> tuple[TrajectorySegment, ...]:
        """Segments of an ``onboard.trajectories.trajectory.Trajectory`` (its ``.segments`` of
        curves
        with ``.t0``, ``.t1``, ``.points``)."""
        return tuple(TrajectorySegment(c.t0, c.t1, c.points) for c in trajectory.segments)

    def trajectory(self) -> Trajectory:
        """The segments as an ``onboard.trajectories.trajectory.Trajectory`` (needs at least
        one)."""
        # Imported here so the decoder (on the receive path of every process) does not pull
        # in the planning stack, and messages stay importable on their own.
        from onboard.trajectories.bezier import BezierCurve
        from onboard.trajectories.trajectory import Trajectory

        if not self.segments:
            raise ValueError("StandOnData has no trajectory segments")
        return Trajectory([BezierCurve(s.points_m, s.t0_s, s.t1_s) for s in self.segments])


@dataclass(frozen=True, slots=True, eq=False)
class Request:
    """``R_G``: the give-way agent's request for ``S_S``.

    Attributes
    ----------
    sender_id, seq, t_send_s
        As in :class:`StandOnData` (``t_send_s`` on the give-way's clock).
    schedule_s : tuple of float
        Future communication times ``t_c,k+j, j = 1..N`` [s, give-way clock] at which the
        stand-on sends ``S_S`` unasked; increasing, at most 64, may be empty.
    echo_t_sent_s, echo_t_rx_s : float
        The last ``S_S`` reply received: its ``t_send_s`` [s, stand-on clock] and when it
        arrived [s, give-way clock]; with this request's ``t_send_s`` and its arrival they
        are the stand-on's four clock stamps. NaN when there is none yet.
    tracking_bound_m : float
        The give-way's current tracking bound [m]: its declared bound, or the largest error
        it measured when that is larger (issue 12: an agent beyond its bound tells its
        peer); 0 when the sender states none.
    """

    sender_id: int
    seq: int
    t_send_s: float
    schedule_s: tuple[float, ...] = ()
    echo_t_sent_s: float = math.nan
    echo_t_rx_s: float = math.nan
    tracking_bound_m: float = 0.0

    kind = MessageKind.REQUEST

    def __post_init__(self) -> None:
        _check_common(self)
        sched = tuple(_check_time("schedule_s entry", t) for t in self.schedule_s)
        if len(sched) > MAX_SCHEDULE:
            raise ValueError(f"schedule_s: at most {MAX_SCHEDULE} entries, got {len(sched)}")
        if any(b <= a for a, b in pairwise(sched)):
            raise ValueError("schedule_s must be strictly increasing")
        _set(self, "schedule_s", sched)
        for name in ("echo_t_sent_s", "echo_t_rx_s"):
            _set(self, name, _check_stamp(name, getattr(self, name)))
        _set(self, "tracking_bound_m", _check_bound(self.tracking_bound_m))


@dataclass(frozen=True, slots=True, eq=False)
class Ack:
    """Acknowledgement of one received message.

    Attributes
    ----------
    acked_kind : MessageKind
        Kind of the acknowledged message.
    acked_seq : int
        Its sequence number.
    acked_counter : int
        AEAD counter of the very datagram that arrived (0..2**64-1): identifies which
        transmission attempt got through, so the sender's round-trip sample is exact even
        after retries (Karn's ambiguity does not arise).
    """

    sender_id: int
    seq: int
    t_send_s: float
    acked_kind: MessageKind
    acked_seq: int
    acked_counter: int = 0

    kind = MessageKind.ACK

    def __post_init__(self) -> None:
        _check_common(self)
        try:
            _set(self, "acked_kind", MessageKind(self.acked_kind))
        except ValueError as exc:
            raise ValueError(f"acked_kind must be a MessageKind, got {self.acked_kind!r}") from exc
        _set(self, "acked_seq", _check_int("acked_seq", self.acked_seq, 0, MAX_SEQ))
        _set(self, "acked_counter", _check_int("acked_counter", self.acked_counter, 0, MAX_COUNTER))


@dataclass(frozen=True, slots=True, eq=False)
class Heartbeat:
    """Liveness message; ``status`` is 16 application-defined bits."""

    sender_id: int
    seq: int
    t_send_s: float
    status: int = 0

    kind = MessageKind.HEARTBEAT

    def __post_init__(self) -> None:
        _check_common(self)
        _set(self, "status", _check_int("status", self.status, 0, 0xFFFF))


@dataclass(frozen=True, slots=True, eq=False)
class Hello:
    """Session handshake (docs/messages.md, "Sessions"); handled by the codec itself.

    Attributes
    ----------
    challenge : int
        Fresh random challenge (1..2**64-1) for the peer session ``to_session``; 0: none.
    to_session : int
        The peer session being challenged (0: none, a plain announcement).
    echo : int
        The challenge the peer put to the sender's session, answered (0: none).
    """

    sender_id: int
    seq: int
    t_send_s: float
    challenge: int = 0
    to_session: int = 0
    echo: int = 0

    kind = MessageKind.HELLO

    def __post_init__(self) -> None:
        _check_common(self)
        for name in ("challenge", "to_session", "echo"):
            _set(self, name, _check_int(name, getattr(self, name), 0, MAX_COUNTER))


@dataclass(frozen=True, slots=True, eq=False)
class Degraded:
    """The sender gave up control (``reason``: its onboard exit code); from now on its peer
    treats the link as a blackout."""

    sender_id: int
    seq: int
    t_send_s: float
    reason: int = 0

    kind = MessageKind.DEGRADED

    def __post_init__(self) -> None:
        _check_common(self)
        _set(self, "reason", _check_int("reason", self.reason, 0, 0xFFFF))


Message = StandOnData | Request | Ack | Heartbeat | Hello | Degraded


# --------------------------------------------------------------------- payload format


def encode_payload(msg: Message) -> bytes:
    """Plaintext payload of ``msg`` (header fields excluded); docs/messages.md, table 2."""
    if isinstance(msg, StandOnData):
        p = msg.p_m
        parts = [
            _SSD_HEAD.pack(
                msg.reply_to, int(msg.changed), *p.tolist(),
                *msg.v_mps.tolist(), *msg.a_mps2.tolist(), len(msg.segments),
            ),
            # The measured position relative to p_m, as the control points: it is within
            # metres of the reference, so float32 keeps it to well below a millimetre.
            _SSD_MEAS.pack(msg.t_meas_s, *(msg.p_meas_m - p).tolist(),
                           *msg.v_meas_mps.tolist(), msg.tracking_bound_m),
        ]
        for s in msg.segments:
            parts.append(_SEG_HEAD.pack(s.t0_s, s.t1_s, s.degree))
            # Relative to p_m so float32 keeps ~1e-7 of the distance, not of the coordinate,
            # and two equal float64 join points stay exactly equal after decoding.
            parts.append((s.points_m - p).astype("<f4").tobytes())
        parts.append(_SSD_TAIL.pack(msg.t_request_rx_s))
        parts.append(_SSD_MOTION.pack(msg.agent_type, msg.v_max_mps, msg.a_h_max_mps2,
                                      msg.a_z_min_mps2, msg.a_z_max_mps2))
        return b"".join(parts)
    if isinstance(msg, Request):
        n = len(msg.schedule_s)
        return struct.pack(f"<B{n}d", n, *msg.schedule_s) + _REQ_TAIL.pack(
            msg.echo_t_sent_s, msg.echo_t_rx_s, msg.tracking_bound_m)
    if isinstance(msg, Ack):
        return _ACK.pack(int(msg.acked_kind), msg.acked_seq, msg.acked_counter)
    if isinstance(msg, Heartbeat):
        return _HEARTBEAT.pack(msg.status)
    if isinstance(msg, Hello):
        return _HELLO.pack(msg.challenge, msg.to_session, msg.echo)
    if isinstance(msg, Degraded):
        return _DEGRADED.pack(msg.reason)
    raise TypeError(f"not a message: {type(msg).__name__}")


def decode_payload(kind: MessageKind, sender_id: int, seq: int, t_send_s: float,
                   payload: bytes) -> Message:
    """Inverse of :func:`encode_payload`; raises ValueError or struct.error on bad input."""
    if kind is MessageKind.STAND_ON_DATA:
        head = _SSD_HEAD.unpack_from(payload, 0)
        reply_to, flags, n_seg = head[0], head[1], head[-1]
        if flags & ~1:
            raise ValueError("unknown StandOnData flag bits")
        p = np.array(head[2:5])
        if not np.all(np.isfinite(p)):
            raise ValueError("p_m not finite")
        off = _SSD_HEAD.size
        meas = _SSD_MEAS.unpack_from(payload, off)
        off += _SSD_MEAS.size
        rel_meas = np.array(meas[1:4])
        if not (np.all(np.isfinite(rel_meas)) and math.isfinite(meas[0])):
            raise ValueError("measured state not finite")
        segs = []
        for _ in range(n_seg):
            t0, t1, degree = _SEG_HEAD.unpack_from(payload, off)
            off += _SEG_HEAD.size
            n = 3 * (degree + 1)
            if off + 4 * n > len(payload):
                raise ValueError("segment points truncated")
            rel = np.frombuffer(payload, dtype="<f4", count=n, offset=off).reshape(-1, 3)
            off += 4 * n
            # before any arithmetic: a signalling NaN from the wire would raise FE_INVALID
            if not np.isfinite(rel).all():
                raise ValueError("segment points not finite")
            segs.append(TrajectorySegment(t0, t1, rel + p))
        if off + _SSD_TAIL.size + _SSD_MOTION.size != len(payload):
            raise ValueError("payload size does not match the segments, the clock stamp "
                             "and the motion limits")
        (t_rx_req,) = _SSD_TAIL.unpack_from(payload, off)
        motion = _SSD_MOTION.unpack_from(payload, off + _SSD_TAIL.size)
        return StandOnData(sender_id, seq, t_send_s, p, head[5:8], head[8:11],
                           tuple(segs), reply_to, bool(flags & 1), rel_meas + p, meas[4:7],
                           meas[0], meas[7], t_rx_req, *motion)
    if kind is MessageKind.REQUEST:
        n = payload[0]
        if len(payload) != 1 + 8 * n + _REQ_TAIL.size:
            raise ValueError("schedule length does not match the payload size")
        return Request(sender_id, seq, t_send_s, struct.unpack_from(f"<{n}d", payload, 1),
                       *_REQ_TAIL.unpack_from(payload, 1 + 8 * n))
    if kind is MessageKind.ACK:
        if len(payload) != _ACK.size:
            raise ValueError("Ack payload size")
        return Ack(sender_id, seq, t_send_s, *_ACK.unpack(payload))
    fixed = {MessageKind.HEARTBEAT: (Heartbeat, _HEARTBEAT), MessageKind.HELLO: (Hello, _HELLO),
             MessageKind.DEGRADED: (Degraded, _DEGRADED)}
    cls, layout = fixed[kind]
    if len(payload) != layout.size:
        raise ValueError(f"{cls.__name__} payload size")
    return cls(sender_id, seq, t_send_s, *layout.unpack(payload))


# ------------------------------------------------------------------------------ codec


@dataclass(frozen=True, slots=True, eq=False)
class DecodeResult:
    """Outcome of :meth:`Codec.decode`: exactly one of ``msg`` and ``error`` is set.

    Header fields are filled when they could be parsed (authenticated only when ``ok``).
    ``attempt`` is the sender's transmission attempt (0 first, saturating at 15);
    ``session`` the sender's session id.
    """

    msg: Message | None
    error: DecodeError | None
    t_rx_s: float
    nbytes: int
    src: int = -1
    kind: int = -1
    counter: int = -1
    ack_requested: bool = False
    attempt: int = 0
    session: int = 0

    @property
    def ok(self) -> bool:
        return self.error is None


@dataclass(slots=True)
class _PeerSession:
    """What a receiver keeps about one session of its peer (mutable: internal to Codec)."""

    cipher: ChaCha20Poly1305
    window: ReplayWindow = field(default_factory=ReplayWindow)
    challenge: int = 0            # our challenge to it (candidates only), 0: none yet
    t_seen_s: float = -math.inf   # last authentic datagram of it
    t_challenged_s: float = -math.inf
    challenges_left: int = 0      # re-sent while the answer may have been lost


class Codec:
    """Encode/authenticate and verify/decode datagrams of one agent towards its peer.

    Parameters
    ----------
    keys : LinkKeys
        Local and peer ids, pre-shared key and mission id (closed keys: nothing accepted
        or sent).
    session_id : int
        This boot's session id, 1..2**64-1, drawn at random by the shell
        (:func:`onboard.runtime.radio.new_session_id`). The send key is derived from it,
        so the AEAD counter starts at 0 and no clock is involved in nonce uniqueness.
    rng : numpy.random.Generator, optional
        Draws the handshake challenges. Without one, no new peer session is admitted
        (only :meth:`trust_peer_session` sets one): for codecs in one process.
    max_clock_offset_s : float or None
        When the agents share a time base, refuse (``stale``) datagrams whose ``t_send_s``
        differs from the receive time by more than this [s]. ``None`` disables the check
        (clock-free operation).
    hello_interval_s : float
        Least time between two Hellos of one kind (announcement, challenge of one
        session) [s]: bounds the handshake traffic a flood of replays can cause.
    max_candidates : int
        Unconfirmed peer sessions remembered at once (the oldest is forgotten).

    Sessions: datagrams are delivered only from the peer's *current* session, one a
    handshake confirmed: the codec challenges every new authentic session with a random
    number and promotes it when a Hello of that session echoes it. :meth:`hellos` returns
    the Hello datagrams to send (announcements while no peer session is confirmed,
    challenges, echoes). One replay window is kept per session.
    """

    def __init__(self, keys: LinkKeys, *, session_id: int,
                 rng: np.random.Generator | None = None,
                 max_clock_offset_s: float | None = None, hello_interval_s: float = 0.2,
                 max_candidates: int = 4) -> None:
        if not isinstance(keys, LinkKeys):
            raise ValueError("keys must be a LinkKeys")
        if max_clock_offset_s is not None and not max_clock_offset_s > 0:
            raise ValueError(f"max_clock_offset_s must be > 0 or None, got {max_clock_offset_s}")
        if not (hello_interval_s > 0 and math.isfinite(hello_interval_s)):
            raise ValueError(f"hello_interval_s must be finite and > 0, got {hello_interval_s}")
        self.keys = keys
        self.session_id = _check_int("session_id", session_id, 1, MAX_SESSION)
        self.max_clock_offset_s = max_clock_offset_s
        self.hello_interval_s = float(hello_interval_s)
        self.max_candidates = _check_int("max_candidates", max_candidates, 1, 64)
        self._rng = rng
        self._counter = 0
        self._tx = ChaCha20Poly1305(keys.tx_key(session_id)) if keys.is_open else None
        self._sessions: dict[int, _PeerSession] = {}
        self.peer_session: int | None = None
        """The peer's confirmed session id (None until a handshake succeeded)."""
        self._owed_echo = 0
        self._t_announced_s = -math.inf
        self._hello_seq = 0
        self.error_counts: Counter[str] = Counter()
        self.accepted = 0
        self.encoded = 0
        self.sessions_confirmed = 0

    @property
    def local_id(self) -> int:
        return self.keys.local_id

    @property
    def peer_id(self) -> int:
        return self.keys.peer_id

    @property
    def next_counter(self) -> int:
        return self._counter

    @property
    def window(self) -> ReplayWindow:
        """Replay window of the peer's current session (empty while there is none)."""
        s = self._sessions.get(self.peer_session) if self.peer_session else None
        return s.window if s is not None else ReplayWindow()

    def trust_peer_session(self, session_id: int) -> None:
        """Take ``session_id`` as the peer's current session without a handshake: for two
        codecs in one process (the lockstep simulator, tests) that know each other."""
        if self._tx is None:
            raise NoKeyError("codec has no key")
        self._confirm(_check_int("session_id", session_id, 1, MAX_SESSION),
                      self._session_state(session_id))

    def encode(self, msg: Message, *, ack_requested: bool = False, attempt: int = 0) -> bytes:
        """Authenticated datagram for ``msg`` (a fresh counter each call, also on retries).

        Raises :class:`NoKeyError` without keys, ValueError when ``msg.sender_id`` is not
        the local id, :class:`MessageTooLarge` beyond :data:`MAX_DATAGRAM_BYTES`.
        """
        if msg.sender_id != self.local_id:
            raise ValueError(f"msg.sender_id {msg.sender_id} is not this codec's {self.local_id}")
        return self.seal(msg.kind, encode_payload(msg), msg.seq, msg.t_send_s,
                         ack_requested=ack_requested, attempt=attempt)

    def seal(self, kind: int, payload: bytes, seq: int, t_send_s: float, *,
             ack_requested: bool = False, attempt: int = 0) -> bytes:
        """Lower level of :meth:`encode`: header + AEAD around raw ``payload`` bytes.

        Public so tools and fuzz tests can put arbitrary authenticated payloads in front
        of the parser (the flight code uses :meth:`encode`).
        """
        if self._tx is None:
            raise NoKeyError("codec has no key: refusing to send (fail closed)")
        if self._counter > MAX_COUNTER:
            raise NoKeyError("AEAD counter exhausted: restart to open a new session")
        if len(payload) + MIN_DATAGRAM_BYTES > MAX_DATAGRAM_BYTES:
            raise MessageTooLarge(
                f"{MessageKind(kind).name} of {len(payload) + MIN_DATAGRAM_BYTES} B exceeds "
                f"{MAX_DATAGRAM_BYTES} B (send fewer trajectory segments)"
            )
        flags = (_FLAG_ACK_REQUESTED if ack_requested else 0) | (
            min(max(int(attempt), 0), MAX_ATTEMPT) << _ATTEMPT_SHIFT)
        header = _HEADER.pack(WIRE_VERSION, int(kind), flags, self.local_id, self.peer_id,
                              self.session_id, seq, self._counter, t_send_s)
        nonce = _NONCE.pack(self.local_id, self._counter)
        self._counter += 1
        self.encoded += 1
        return header + self._tx.encrypt(nonce, payload, header)

    def hellos(self, now_s: float) -> list[bytes]:
        """Hello datagrams due at ``now_s``: a challenge per unconfirmed peer session seen
        since its last challenge (at most one per ``hello_interval_s`` each), the echo owed
        to the peer, and an announcement every ``hello_interval_s`` while no peer session
        is confirmed. Call after every :meth:`decode` and periodically."""
        if self._tx is None:
            return []
        out: list[Hello] = []
        for sid, s in self._sessions.items():
            if sid == self.peer_session or s.challenges_left <= 0 or self._rng is None:
                continue  # (without an rng no new session is ever admitted: fail closed)
            if now_s - s.t_challenged_s >= self.hello_interval_s:
                if not s.challenge:
                    s.challenge = self._draw_challenge()
                s.t_challenged_s = now_s
                s.challenges_left -= 1
                out.append(self._hello(now_s, s.challenge, sid))
        if self._owed_echo:
            if out:
                out[0] = self._hello(now_s, out[0].challenge, out[0].to_session,
                                     self._owed_echo)
            else:
                out.append(self._hello(now_s, 0, 0, self._owed_echo))
            self._owed_echo = 0
        if not out and self.peer_session is None and (
                now_s - self._t_announced_s >= self.hello_interval_s):
            out.append(self._hello(now_s, 0, 0, 0))
        if out:
            self._t_announced_s = now_s
        return [self.encode(h) for h in out]

    def hellos_due_s(self) -> float:
        """The earliest time [s] :meth:`hellos` may send or change anything (``inf``: not
        before a datagram is decoded): an owed echo at once, a challenge or an announcement
        ``hello_interval_s`` after the last."""
        if self._tx is None:
            return math.inf
        if self._owed_echo:
            return -math.inf
        due = math.inf
        if self._rng is not None:
            for sid, s in self._sessions.items():
                if sid != self.peer_session and s.challenges_left > 0:
                    due = min(due, s.t_challenged_s + self.hello_interval_s)
        if self.peer_session is None:
            due = min(due, self._t_announced_s + self.hello_interval_s)
        return due

    def _hello(self, now_s: float, challenge: int, to_session: int, echo: int = 0) -> Hello:
        self._hello_seq = (self._hello_seq + 1) & MAX_SEQ
        return Hello(self.local_id, self._hello_seq, now_s, challenge, to_session, echo)

    def _draw_challenge(self) -> int:
        return int(self._rng.integers(1, 2**63, dtype=np.int64))

    def _session_state(self, session_id: int) -> _PeerSession:
        s = self._sessions.get(session_id)
        if s is None:
            s = _PeerSession(ChaCha20Poly1305(self.keys.rx_key(session_id)))
        return s

    def _remember_candidate(self, session_id: int, s: _PeerSession) -> None:
        if session_id in self._sessions:
            return
        candidates = [k for k in self._sessions if k != self.peer_session]
        if len(candidates) >= self.max_candidates:
            oldest = min(candidates, key=lambda k: self._sessions[k].t_seen_s)
            del self._sessions[oldest]
        self._sessions[session_id] = s

    def _confirm(self, session_id: int, s: _PeerSession) -> None:
        # One current session: an earlier boot's datagrams are of a session no longer
        # known, so they start (and fail) a new handshake instead of being delivered.
        self._sessions = {session_id: s}
        self.peer_session = session_id
        self.sessions_confirmed += 1

    def _fail(self, reason: DecodeError, now_s: float, n: int, **hdr: Any) -> DecodeResult:
        self.error_counts[reason.value] += 1
        return DecodeResult(None, reason, now_s, n, **hdr)

    def decode(self, data: bytes, now_s: float) -> DecodeResult:
        """Verify and decode one datagram received at ``now_s`` [s, receiver clock].

        Never raises; checks run in the order of :class:`DecodeError`, cheap ones first, and
        a replay window advances only for datagrams that authenticate.
        """
        try:
            return self._decode(data, now_s)
        except Exception:  # the flight loop must never see a decoder exception
            return self._fail(DecodeError.INTERNAL, now_s, -1)

    def _decode(self, data: bytes, now_s: float) -> DecodeResult:
        n = len(data)
        if self._tx is None:
            return self._fail(DecodeError.NO_KEY, now_s, n)
        if n < MIN_DATAGRAM_BYTES:
            return self._fail(DecodeError.TOO_SHORT, now_s, n)
        if n > MAX_DATAGRAM_BYTES:
            return self._fail(DecodeError.TOO_LONG, now_s, n)
        (version, kind, flags, src, dst, session, seq, counter,
         t_send) = _HEADER.unpack_from(data, 0)
        hdr = {"src": src, "kind": kind, "counter": counter, "session": session}
        if version != WIRE_VERSION:
            return self._fail(DecodeError.BAD_VERSION, now_s, n, **hdr)
        if kind not in _KINDS:
            return self._fail(DecodeError.BAD_TYPE, now_s, n, **hdr)
        if dst != self.local_id:
            return self._fail(DecodeError.WRONG_DESTINATION, now_s, n, **hdr)
        if src != self.peer_id or session == 0:
            return self._fail(DecodeError.UNKNOWN_SOURCE, now_s, n, **hdr)
        state = self._session_state(session)
        if not state.window.accepts(counter):
            return self._fail(DecodeError.REPLAY, now_s, n, **hdr)
        header = bytes(data[:HEADER_BYTES])
        try:
            payload = state.cipher.decrypt(_NONCE.pack(src, counter),
                                           bytes(data[HEADER_BYTES:]), header)
        except InvalidTag:
            return self._fail(DecodeError.AUTH_FAILED, now_s, n, **hdr)
        # Authentic from here on: consume the counter whatever the payload holds, so the
        # same datagram is never processed twice.
        state.window = state.window.update(counter)
        state.t_seen_s = now_s
        state.challenges_left = CHALLENGE_ATTEMPTS
        self._remember_candidate(session, state)
        if self.max_clock_offset_s is not None and not (
                abs(now_s - t_send) <= self.max_clock_offset_s):
            return self._fail(DecodeError.STALE, now_s, n, **hdr)
        try:
            msg = decode_payload(MessageKind(kind), src, seq, t_send, payload)
        except (ValueError, struct.error, IndexError):
            return self._fail(DecodeError.MALFORMED_PAYLOAD, now_s, n, **hdr)
        if isinstance(msg, Hello):
            if msg.challenge and msg.to_session == self.session_id:
                self._owed_echo = msg.challenge
            if session != self.peer_session and state.challenge and msg.echo == state.challenge:
                self._confirm(session, state)
        if session != self.peer_session:
            return self._fail(DecodeError.UNVERIFIED_SESSION, now_s, n, **hdr)
        self.accepted += 1
        return DecodeResult(msg, None, now_s, n, src, kind, counter,
                            bool(flags & _FLAG_ACK_REQUESTED), flags >> _ATTEMPT_SHIFT, session)


_KINDS = frozenset(int(k) for k in MessageKind)
CHALLENGE_ATTEMPTS = 10
"""Challenges sent to an unconfirmed session after each of its authentic datagrams (one
per ``hello_interval_s``): a lost Hello is re-sent, a one-off replay costs a bounded few."""
