"""Inter-agent messages: round trips, authentication, replay window, key files."""

from __future__ import annotations

import base64
import os
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, invariant, rule

from onboard.config.keys import KeyFileError, load_psk, write_psk
from onboard.link.crypto import (
    REPLAY_WINDOW,
    LinkKeys,
    ReplayWindow,
    derive_session_key,
)
from onboard.link.messages import (
    FLOAT32_REL_ERROR,
    HEADER_BYTES,
    MAX_DATAGRAM_BYTES,
    MIN_DATAGRAM_BYTES,
    Ack,
    Codec,
    DecodeError,
    Heartbeat,
    MessageKind,
    MessageTooLarge,
    NoKeyError,
    Request,
    StandOnData,
    TrajectorySegment,
)

PSK = bytes(range(1, 33))
SO, GW = 1, 2  # stand-on and give-way agent ids
# float32 carries 24 significant bits: relative rounding 2**-24 of the value sent
# (FLOAT32_REL_ERROR); 4x covers the float64 subtraction/addition around it.
F32_REL = 4 * FLOAT32_REL_ERROR
F32_TINY = float(np.finfo(np.float32).tiny)


SO_SESSION, GW_SESSION = 0x1111, 0x2222


def pair(**kw) -> tuple[Codec, Codec]:
    """Codecs of the stand-on and give-way agents sharing PSK, each trusting the other's
    session (the handshake has its own tests in test_link_sessions.py)."""
    tx = Codec(LinkKeys.from_psk(PSK, SO, GW), session_id=SO_SESSION, **kw)
    rx = Codec(LinkKeys.from_psk(PSK, GW, SO), session_id=GW_SESSION, **kw)
    tx.trust_peer_session(GW_SESSION)
    rx.trust_peer_session(SO_SESSION)
    return tx, rx


def degree9_segments(rng: np.random.Generator, n: int, t0: float = 100.0,
                     scale_m: float = 300.0) -> tuple[TrajectorySegment, ...]:
    """n contiguous degree-9 segments whose join points are exactly equal."""
    segs, start = [], rng.uniform(-scale_m, scale_m, 3)
    for i in range(n):
        pts = start + rng.uniform(-20.0, 20.0, (10, 3))
        pts[0] = start
        segs.append(TrajectorySegment(t0 + 2.0 * i, t0 + 2.0 * (i + 1), pts))
        start = pts[-1]
    return tuple(segs)


def stand_on_data(rng: np.random.Generator, n_segments: int = 5) -> StandOnData:
    p = rng.uniform(-300, 300, 3)
    # the measured state off the reference by a push of up to a metre, 8 ms older
    return StandOnData(SO, 42, 99.25, p, rng.normal(size=3), rng.normal(size=3),
                       degree9_segments(rng, n_segments), 7, True,
                       p_meas_m=p + rng.uniform(-1.0, 1.0, 3), v_meas_mps=rng.normal(size=3),
                       t_meas_s=99.242, tracking_bound_m=0.375, t_request_rx_s=99.2)


def all_messages(rng: np.random.Generator) -> list:
    return [
        stand_on_data(rng),
        StandOnData(SO, 1, 0.0, [0, 0, 10], [0, 0, 0], [0, 0, 0]),  # no trajectory, push
        Request(SO, 3, 12.5, (13.0, 14.25, 20.0)),
        Request(SO, 4, 12.5, ()),
        Request(SO, 7, 12.5, (), echo_t_sent_s=12.0, echo_t_rx_s=12.25),  # clock stamps
        Ack(SO, 5, 1.0, MessageKind.REQUEST, 77, 2**63 + 5),
        Heartbeat(SO, 6, 2.0, 0xBEEF),
    ]


def assert_same(a, b, scale_m: float = 1.0) -> None:
    assert type(a) is type(b)
    for name in a.__slots__:
        x, y = getattr(a, name), getattr(b, name)
        if name == "segments":
            assert len(x) == len(y)
            for s, r in zip(x, y, strict=True):
                assert (s.t0_s, s.t1_s) == (r.t0_s, r.t1_s)  # times travel as float64
                np.testing.assert_allclose(s.points_m, r.points_m, rtol=0, atol=F32_REL * scale_m)
        elif isinstance(x, np.ndarray):
            np.testing.assert_allclose(x, y, rtol=F32_REL)
        else:
            assert x == y or (x != x and y != y), name  # NaN: a clock stamp meaning "none"


def test_round_trip_every_kind():
    rng = np.random.default_rng(1)
    tx, rx = pair()
    for msg in all_messages(rng):
        res = rx.decode(tx.encode(msg), now_s=0.0)
        assert res.ok, res.error
        assert res.src == SO and res.kind == msg.kind
        # positions travel relative to p_m: the bound scales with the spread of the points
        assert_same(res.msg, msg, scale_m=2000.0)
    assert rx.accepted == len(all_messages(rng)) and not rx.error_counts


def test_position_state_is_float64_exact_and_joins_stay_equal():
    rng = np.random.default_rng(2)
    tx, rx = pair()
    msg = stand_on_data(rng)
    got = rx.decode(tx.encode(msg), 0.0).msg
    np.testing.assert_array_equal(got.p_m, msg.p_m)  # p_m travels as float64
    for a, b in zip(got.segments, got.segments[1:], strict=False):
        assert a.t1_s == b.t0_s
        np.testing.assert_array_equal(a.points_m[-1], b.points_m[0])


def test_stand_on_data_with_five_degree9_segments_fits_one_datagram():
    tx, _ = pair()
    data = tx.encode(stand_on_data(np.random.default_rng(3)))
    # 35 header + 54 state + 36 measured state + 5 * (17 + 120) segments + 8 clock stamp
    # + 33 agent type and motion limits + 16 tag
    assert len(data) == HEADER_BYTES + 54 + 36 + 5 * 137 + 8 + 33 + 16 == 867


def test_measured_state_and_tracking_bound_travel_and_default_to_the_reference():
    rng = np.random.default_rng(4)
    tx, rx = pair()
    msg = stand_on_data(rng)
    got = rx.decode(tx.encode(msg), 0.0).msg
    # relative to p_m in float32: exact to |p_meas - p_m| * 2**-24 (under a micrometre here)
    np.testing.assert_allclose(got.p_meas_m, msg.p_meas_m, rtol=0, atol=1e-6)
    assert (got.t_meas_s, got.tracking_bound_m) == (99.242, 0.375)
    bare = StandOnData(SO, 1, 5.0, [1, 2, 3], [0, 1, 0], [0, 0, 0])
    back = rx.decode(tx.encode(bare), 0.0).msg
    np.testing.assert_array_equal(back.p_meas_m, bare.p_m)
    assert back.t_meas_s == 5.0 and back.tracking_bound_m == 0.0


@pytest.mark.parametrize(("field", "value", "match"), [
    ("t_meas_s", 5.5, "t_meas_s must not be after"),
    ("tracking_bound_m", -0.1, "tracking_bound_m"),
    ("tracking_bound_m", float("nan"), "tracking_bound_m"),
    ("p_meas_m", [0.0, float("inf"), 0.0], "p_meas_m"),
])
def test_bad_measured_state_is_refused_naming_the_field(field, value, match):
    with pytest.raises(ValueError, match=match):
        StandOnData(SO, 1, 5.0, [1, 2, 3], [0, 1, 0], [0, 0, 0], **{field: value})


def test_oversized_message_is_refused_at_encode():
    tx, _ = pair()
    with pytest.raises(MessageTooLarge, match="exceeds"):
        tx.encode(stand_on_data(np.random.default_rng(4), n_segments=11))


def test_ack_requested_and_attempt_travel_in_the_header():
    tx, rx = pair()
    res = rx.decode(tx.encode(Heartbeat(SO, 1, 0.0), ack_requested=True, attempt=3), 0.0)
    assert res.ack_requested and res.attempt == 3


@pytest.mark.parametrize("make, match", [
    (lambda: Heartbeat(SO, -1, 0.0), "seq"),
    (lambda: Heartbeat(70000, 1, 0.0), "sender_id"),
    (lambda: Heartbeat(SO, 1, float("nan")), "t_send_s"),
    (lambda: StandOnData(SO, 1, 0.0, [0, 0], [0, 0, 0], [0, 0, 0]), "p_m"),
    (lambda: StandOnData(SO, 1, 0.0, [0, 0, np.inf], [0, 0, 0], [0, 0, 0]), "p_m"),
    (lambda: TrajectorySegment(1.0, 1.0, np.zeros((10, 3))), "t0_s < t1_s"),
    (lambda: TrajectorySegment(0.0, 1.0, np.zeros((1, 3))), "degree"),
    (lambda: Request(SO, 1, 0.0, (2.0, 1.0)), "increasing"),
    (lambda: Ack(SO, 1, 0.0, 9, 1), "acked_kind"),
])
def test_bad_fields_are_named(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_message_arrays_are_copies_and_read_only():
    p = np.array([1.0, 2.0, 3.0])
    msg = StandOnData(SO, 1, 0.0, p, [0, 0, 0], [0, 0, 0])
    p[0] = 99.0
    assert msg.p_m[0] == 1.0
    with pytest.raises(ValueError):
        msg.p_m[0] = 5.0


# ----------------------------------------------------------------- rejection cases


def test_forged_with_another_key_is_rejected_and_counted():
    forger = Codec(LinkKeys.from_psk(bytes(range(2, 34)), SO, GW), session_id=SO_SESSION)
    _, rx = pair()
    res = rx.decode(forger.encode(Heartbeat(SO, 1, 0.0)), 0.0)
    assert res.error is DecodeError.AUTH_FAILED and res.msg is None
    assert rx.error_counts["auth_failed"] == 1 and rx.accepted == 0


def test_forged_high_counter_does_not_advance_the_window():
    tx, rx = pair()
    good = tx.encode(Heartbeat(SO, 1, 0.0))
    forged = bytearray(good)
    struct.pack_into("<Q", forged, 19, 2**60)  # counter field of the header
    assert rx.decode(bytes(forged), 0.0).error is DecodeError.AUTH_FAILED
    assert rx.decode(good, 0.0).ok  # a window moved by the forgery would call this a replay


def test_replayed_datagram_is_rejected_and_counted():
    tx, rx = pair()
    data = tx.encode(Request(SO, 1, 0.0, (1.0,)))
    assert rx.decode(data, 0.0).ok
    for _ in range(3):
        assert rx.decode(data, 0.1).error is DecodeError.REPLAY
    assert rx.error_counts["replay"] == 3 and rx.accepted == 1


def test_reflected_datagram_fails_at_its_sender():
    tx, _ = pair()
    data = tx.encode(Heartbeat(SO, 1, 0.0))
    assert tx.decode(data, 0.0).error is DecodeError.WRONG_DESTINATION
    # Rewriting src/dst to look like it came from the peer breaks the tag (keys per direction).
    swapped = bytearray(data)
    struct.pack_into("<HH", swapped, 3, GW, SO)
    assert tx.decode(bytes(swapped), 0.0).error is DecodeError.AUTH_FAILED
    assert tx.accepted == 0


def test_session_keys_depend_on_ids_direction_session_and_mission():
    keys = {derive_session_key(PSK, m, a, b, s) for a, b in [(1, 2), (2, 1), (1, 3), (3, 1)]
            for s in (1, 2) for m in ("", "relay@1765630000")}
    assert len(keys) == 16


def test_truncated_datagrams_are_rejected():
    tx, rx = pair()
    data = tx.encode(stand_on_data(np.random.default_rng(5)))
    for cut in range(len(data)):
        res = rx.decode(data[:cut], 0.0)
        expected = DecodeError.TOO_SHORT if cut < MIN_DATAGRAM_BYTES else DecodeError.AUTH_FAILED
        assert res.error is expected, cut
    assert rx.accepted == 0
    assert rx.error_counts["too_short"] == MIN_DATAGRAM_BYTES


def test_input_that_is_not_bytes_is_an_internal_error_not_an_exception():
    _, rx = pair()
    assert rx.decode(None, 0.0).error is DecodeError.INTERNAL  # type: ignore[arg-type]
    assert rx.error_counts["internal_error"] == 1


def test_oversized_datagram_is_rejected():
    _, rx = pair()
    assert rx.decode(bytes(MAX_DATAGRAM_BYTES + 1), 0.0).error is DecodeError.TOO_LONG


def test_every_single_bit_flip_is_rejected():
    tx, rx = pair()
    data = tx.encode(Request(SO, 9, 5.0, (6.0, 7.0)), ack_requested=True)
    for bit in range(8 * len(data)):
        flipped = bytearray(data)
        flipped[bit // 8] ^= 1 << (bit % 8)
        assert not rx.decode(bytes(flipped), 5.0).ok, bit
    assert rx.accepted == 0
    assert rx.decode(data, 5.0).ok  # the original still goes through afterwards


def test_bad_version_and_type_are_typed():
    tx, rx = pair()
    data = bytearray(tx.encode(Heartbeat(SO, 1, 0.0)))
    v = bytearray(data)
    v[0] = 1  # the previous wire version (no session id) is refused, not misparsed
    assert rx.decode(bytes(v), 0.0).error is DecodeError.BAD_VERSION
    k = bytearray(data)
    k[1] = 200
    assert rx.decode(bytes(k), 0.0).error is DecodeError.BAD_TYPE


def test_unknown_source_is_rejected():
    third = Codec(LinkKeys.from_psk(PSK, 3, GW), session_id=3)
    _, rx = pair()
    assert rx.decode(third.encode(Heartbeat(3, 1, 0.0)), 0.0).error is DecodeError.UNKNOWN_SOURCE


def test_reordered_datagrams_within_the_window_are_all_accepted():
    rng = np.random.default_rng(6)
    tx, rx = pair()
    data = [tx.encode(Heartbeat(SO, i, float(i))) for i in range(REPLAY_WINDOW)]
    order = rng.permutation(len(data))
    assert all(rx.decode(data[i], 0.0).ok for i in order)
    assert rx.accepted == REPLAY_WINDOW
    assert not any(rx.decode(data[i], 0.0).ok for i in order)  # and each only once


def test_datagram_older_than_the_window_is_refused():
    tx, rx = pair()
    old = tx.encode(Heartbeat(SO, 0, 0.0))
    for i in range(REPLAY_WINDOW):
        assert rx.decode(tx.encode(Heartbeat(SO, i + 1, 0.0)), 0.0).ok
    assert rx.decode(old, 0.0).error is DecodeError.REPLAY


def test_stale_datagrams_are_refused_when_clocks_are_shared():
    tx, rx = pair(max_clock_offset_s=0.5)
    assert rx.decode(tx.encode(Heartbeat(SO, 1, 10.0)), 10.4).ok
    assert rx.decode(tx.encode(Heartbeat(SO, 2, 10.0)), 10.6).error is DecodeError.STALE


# ------------------------------------------------------------------- fail closed


def test_codec_without_key_accepts_and_sends_nothing():
    tx, _ = pair()
    closed = Codec(LinkKeys.closed(GW, SO), session_id=GW_SESSION)
    res = closed.decode(tx.encode(Heartbeat(SO, 1, 0.0)), 0.0)
    assert res.error is DecodeError.NO_KEY and closed.accepted == 0
    with pytest.raises(NoKeyError):
        closed.encode(Heartbeat(GW, 1, 0.0))


def test_all_zero_key_is_refused():
    with pytest.raises(ValueError, match="all zero"):
        LinkKeys.from_psk(bytes(32), SO, GW)
    with pytest.raises(ValueError, match="all zero"):
        LinkKeys(SO, GW, bytes(32))


def test_equal_ids_are_refused():
    with pytest.raises(ValueError, match="must differ"):
        LinkKeys.from_psk(PSK, 1, 1)


def test_key_repr_hides_key_bytes():
    text = repr(LinkKeys.from_psk(PSK, SO, GW))
    assert "psk=" not in text and PSK.hex() not in text


def test_wrong_sender_id_is_refused_at_encode():
    tx, _ = pair()
    with pytest.raises(ValueError, match="sender_id"):
        tx.encode(Heartbeat(GW, 1, 0.0))


# ------------------------------------------------------------------------ key files


def test_key_file_round_trip_hex_and_base64(tmp_path):
    path = tmp_path / "link.key"
    write_psk(path, PSK)
    assert os.stat(path).st_mode & 0o777 == 0o600
    assert load_psk(path) == PSK
    b64 = tmp_path / "b64.key"
    b64.write_text("# comment\n" + base64.b64encode(PSK).decode() + "\n")
    b64.chmod(0o600)
    assert load_psk(b64) == PSK
    with pytest.raises(FileExistsError):
        write_psk(path, PSK)


def test_key_file_readable_by_others_is_refused(tmp_path):
    path = tmp_path / "link.key"
    write_psk(path, PSK)
    path.chmod(0o644)
    with pytest.raises(KeyFileError, match="chmod 600"):
        load_psk(path)
    assert load_psk(path, allow_insecure_permissions=True) == PSK


@pytest.mark.parametrize("text, match", [
    ("00" * 32, "all zero"),
    (base64.b64encode(bytes(range(1, 32))).decode(), "32 bytes"),
    ("not a key!", "hex or base64"),
])
def test_bad_key_files_are_refused(tmp_path, text, match):
    path = tmp_path / "bad.key"
    path.write_text(text)
    path.chmod(0o600)
    with pytest.raises(KeyFileError, match=match):
        load_psk(path)


def test_missing_key_file_is_a_key_file_error(tmp_path):
    with pytest.raises(KeyFileError, match="cannot read"):
        load_psk(tmp_path / "absent.key")


# ------------------------------------------------- replay window against a reference


class ReplayWindowMachine(RuleBasedStateMachine):
    """The bitmap window against a plain set model of the same acceptance rule."""

    def __init__(self) -> None:
        super().__init__()
        self.window = ReplayWindow()
        self.seen: set[int] = set()

    def _expected(self, c: int) -> bool:
        top = max(self.seen, default=-1)
        return c not in self.seen and (c > top or top - c < REPLAY_WINDOW)

    @rule(delta=st.integers(-80, 80))
    def near_top(self, delta: int) -> None:
        self._offer(max(0, self.window.top + delta))

    @rule(c=st.integers(0, 2**64 - 1))
    def anywhere(self, c: int) -> None:
        self._offer(c)

    def _offer(self, c: int) -> None:
        ok = self.window.accepts(c)
        assert ok == self._expected(c)
        if ok:
            self.window = self.window.update(c)
            self.seen.add(c)

    @invariant()
    def top_is_max_seen(self) -> None:
        assert self.window.top == max(self.seen, default=-1)


TestReplayWindow = ReplayWindowMachine.TestCase
TestReplayWindow.settings = settings(max_examples=200, stateful_step_count=60, deadline=None)


@settings(max_examples=200, deadline=None)
@given(
    p=st.lists(st.floats(-1e4, 1e4), min_size=3, max_size=3),
    sched=st.lists(st.floats(0, 1e3), max_size=20, unique=True),
    seq=st.integers(0, 2**32 - 1),
    t=st.floats(-1e6, 1e6),
)
def test_round_trip_property(p, sched, seq, t):
    tx, rx = pair()
    req = Request(SO, seq, t, tuple(sorted({t + s for s in sched})))
    got = rx.decode(tx.encode(req), t).msg
    assert (got.seq, got.t_send_s, got.schedule_s) == (seq, t, req.schedule_s)
    ssd = StandOnData(SO, seq, t, p, p, p)
    got = rx.decode(tx.encode(ssd), t).msg
    np.testing.assert_array_equal(got.p_m, ssd.p_m)
    # float32 flushes values below its smallest normal (1.2e-38) towards zero
    np.testing.assert_allclose(got.v_mps, ssd.v_mps, rtol=F32_REL, atol=F32_TINY)


def test_trajectory_round_trip_through_the_wire():
    from onboard.trajectories.bezier import BezierCurve
    from onboard.trajectories.trajectory import Trajectory

    rng = np.random.default_rng(8)
    segs = degree9_segments(rng, 3, t0=50.0)
    traj = Trajectory([BezierCurve(s.points_m, s.t0_s, s.t1_s) for s in segs])
    tx, rx = pair()
    msg = StandOnData(SO, 1, 50.0, traj.eval(50.0), traj.eval(50.0, 1), traj.eval(50.0, 2),
                      StandOnData.segments_from(traj))
    got = rx.decode(tx.encode(msg), 50.0).msg.trajectory()
    t = np.linspace(traj.t0, traj.t1, 200)
    # points are within F32_REL * |b_k - p_m| (<= ~400 m here) of the sent ones and the
    # Bernstein basis sums to 1, so the curve moves by at most as much
    np.testing.assert_allclose(got.eval(t), traj.eval(t), rtol=0, atol=F32_REL * 400.0)
    assert (got.t0, got.t1) == (traj.t0, traj.t1)
