"""Event-based control units ``A_S`` and ``A_G`` (thesis Fig. 1.5, method.md sections 3-4).

Each unit is a pure, time-explicit step ``step(t, local, inbox) -> StepOutput`` over a
frozen state; the classes hold the state and call the pure functions
(:func:`standon_step`, :func:`giveway_step`), so the lockstep simulator, the bench runtime
and flight all run the very same code.

* :class:`StandOnUnit` follows its desired trajectory ``w_S,d`` (which may change at any
  time: it then replans from its current reference state and may push ``S_S``), and answers
  every request ``R_G`` with ``S_S``: its *reference* position and velocity now plus its
  remaining trajectory. Sending the reference (not the estimate) makes the give-way's set
  grow from the planning limits, with the stand-on's tracking-error bound as the sample's
  position error.
* :class:`GiveWayUnit` wires the delay estimator D, the prediction unit G, the event
  generator E and the planning unit T: it keeps ``P_S`` from the last reply, requests
  data at ``t_k - tau_max``, plans proactive changes against the communicated ``w_S``,
  switches to the verified contingency at ``t_k`` when no data came, and returns to
  ``w_G,d`` when it can.
* Baselines behind the same interface: :class:`PeriodicGiveWayUnit` (requests at a fixed
  rate instead of on events) and :class:`IdealGiveWayUnit` (continuous exact knowledge of
  the stand-on, no radio).

Messages in the outbox are ``onboard.messages`` objects; the shell seals and transports them
(``onboard.radio.RadioCore``). The inbox holds received items with ``.msg`` and
``.t_rx_s`` (``onboard.radio.Received``).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from onboard.events import (
    Event,
    EventConfig,
    EventType,
    Schedule,
    answer_time,
    check_plan,
    min_inter_event_time,
    schedule_next,
)
from onboard.messages import Request, StandOnData
from onboard.prediction import InclusionSet, MotionLimits, StandOnSample, predict, speed_ball

# --------------------------------------------------------------------------- interfaces


@dataclass(frozen=True, slots=True)
class LocalState:
    """What an agent knows about itself at ``t`` (thesis Assumption 1.1).

    Attributes
    ----------
    p_m, v_mps : ndarray, shape (3,)
        Estimated position [m] and velocity [m/s], ENU.
    peer_p_m, peer_v_mps : ndarray or None
        The other agent's *true* state; only the ideal baseline reads it (lockstep only).
    peer_trajectory : object or None
        The other agent's current trajectory; ideal baseline only.
    """

    p_m: np.ndarray
    v_mps: np.ndarray
    peer_p_m: np.ndarray | None = None
    peer_v_mps: np.ndarray | None = None
    peer_trajectory: Any = None


@dataclass(frozen=True, slots=True)
class StepOutput:
    """Result of one control step.

    Attributes
    ----------
    outbox : tuple of Message
        Messages to send now.
    trajectory : Trajectory
        The agent's current trajectory ``w`` (the controller tracks it).
    trajectory_changed : bool
        True when ``trajectory`` differs from the previous step's (log ``/trajectory``).
    events : tuple of Event
    prediction : InclusionSet or None
        ``P_S(t)`` (give-way only).
    delay_estimate : object or None
        Current delay estimate (give-way only; has ``tau_max_s``).
    """

    outbox: tuple
    trajectory: Any
    trajectory_changed: bool
    events: tuple[Event, ...]
    prediction: InclusionSet | None = None
    delay_estimate: Any = None


@runtime_checkable
class ControlUnit(Protocol):
    """A control unit: ``role`` and the pure-by-contract ``step``."""

    role: str

    def step(self, t: float, local: LocalState, inbox: Sequence[Any]) -> StepOutput: ...


class GiveWayPlanner(Protocol):
    """The planning unit T as the give-way uses it (``onboard.planning`` behind it).

    Every method returns a trajectory that starts at ``t0`` from ``traj``'s state there
    (C4 join) and spans at least the look-ahead, or ``None`` if infeasible.
    """

    def evade(self, t0: float, traj: Any, threat_center_m: np.ndarray,
              threat_velocity_mps: np.ndarray) -> Any: ...

    def keep_separation(self, t0: float, traj: Any, desired: Any, other: Any, s_lo_m: float,
                        s_hi_m: float, horizon_s: float) -> Any: ...

    def rejoin(self, t0: float, traj: Any, desired: Any, reactive: bool = False) -> Any: ...

    def brake(self, t0: float, traj: Any) -> Any: ...


class StandOnPlanner(Protocol):
    """The planning unit T as the stand-on uses it: join a new desired path from ``traj``."""

    def rejoin(self, t0: float, traj: Any, desired: Any) -> Any: ...


class DelaySource(Protocol):
    """The delay estimator D in pure form (``onboard.delay``): state in, state out.

    ``estimate`` returns ``(state, estimate)`` where the estimate has ``tau_max_s`` and
    ``recomputed`` (event type 5); ``observe_round_trip`` refines the model online.
    """

    def init(self) -> Any: ...

    def estimate(self, state: Any, t: float, d_max_m: float, v_rel_mps: float
                 ) -> tuple[Any, Any]: ...

    def observe_round_trip(self, state: Any, t: float, rtt_s: float) -> Any: ...


@dataclass(frozen=True, slots=True)
class FixedDelayEstimate:
    """Estimate of :class:`FixedDelay`: a constant ``tau_max_s``, never recomputed."""

    tau_max_s: float
    recomputed: bool = False


@dataclass(frozen=True, slots=True)
class FixedDelay:
    """Null delay estimator: a constant bound ``tau_max_s`` [s] (tests, ideal links)."""

    tau_max_s: float

    def init(self) -> None:
        return None

    def estimate(self, state: Any, t: float, d_max_m: float, v_rel_mps: float
                 ) -> tuple[Any, FixedDelayEstimate]:
        return None, FixedDelayEstimate(self.tau_max_s)

    def observe_round_trip(self, state: Any, t: float, rtt_s: float) -> Any:
        return None


@dataclass(frozen=True, slots=True)
class ChannelDelay:
    """The channel-model estimator D of ``onboard.delay`` (pure functions on its state)."""

    params: Any
    config: Any = None

    def _cfg(self):
        from onboard.delay import EstimatorConfig

        return self.config if self.config is not None else EstimatorConfig()

    def init(self) -> Any:
        from onboard.delay import EstimatorState

        return EstimatorState()

    def estimate(self, state: Any, t: float, d_max_m: float, v_rel_mps: float
                 ) -> tuple[Any, Any]:
        from onboard.delay import estimate

        return estimate(state, t, d_max_m, v_rel_mps, self.params, self._cfg())

    def observe_round_trip(self, state: Any, t: float, rtt_s: float) -> Any:
        from onboard.delay import observe_round_trip

        return observe_round_trip(state, t, rtt_s, self._cfg())


#: Cap [s] on the delay bound used for retry spacing and ``T_min`` when the estimator
#: reports that no finite bound meets epsilon (``tau_max = inf``): requests keep going, and
#: safety rests on the contingency, which does not depend on delivery.
TAU_CAP_S = 1.0


def _tau(est: Any) -> float:
    return min(float(est.tau_max_s), TAU_CAP_S)


def shift_trajectory(traj: Any, offset_s: float) -> Any:
    """``traj`` with every segment moved by ``offset_s`` [s] (sender clock -> own clock)."""
    if offset_s == 0.0:
        return traj
    from onboard.bezier import BezierCurve
    from onboard.trajectory import Trajectory

    return Trajectory([BezierCurve(s.points, s.t0 + offset_s, s.t1 + offset_s)
                       for s in traj.segments])


# ------------------------------------------------------------------------------ stand-on


@dataclass(frozen=True, slots=True)
class StandOnConfig:
    """Configuration of ``A_S``.

    Attributes
    ----------
    agent_id, peer_id : int
        Own and give-way agent ids.
    desired : Trajectory
        Initial desired trajectory ``w_S,d``.
    changes : tuple of (float, Trajectory)
        Changes of ``w_S,d`` at given times (the scenario's swerves), increasing in time.
    planner : StandOnPlanner
        Replans from the current reference onto a new desired trajectory.
    push_on_change : bool
        Push ``S_S`` unasked when the trajectory changes (helps; never relied upon).
    send_horizon_s : float
        Segments of ``w_S`` starting within this horizon are sent [s].
    """

    agent_id: int
    peer_id: int
    desired: Any
    changes: tuple[tuple[float, Any], ...] = ()
    planner: Any = None
    push_on_change: bool = True
    send_horizon_s: float = 30.0


@dataclass(frozen=True, slots=True)
class StandOnState:
    """State of ``A_S``: its trajectory ``w_S``, next change index, message sequence."""

    trajectory: Any
    next_change: int = 0
    seq: int = 0


#: Segments of ``w_S`` sent in one ``S_S`` (fits one datagram, docs/messages.md).
MAX_SEGMENTS_SENT = 8


@dataclass(frozen=True, slots=True)
class _Segments:
    """Just ``.segments``, what ``StandOnData.segments_from`` reads."""

    segments: tuple


def standon_init(cfg: StandOnConfig) -> StandOnState:
    return StandOnState(trajectory=cfg.desired)


def _standon_data(cfg: StandOnConfig, traj: Any, t: float, seq: int, reply_to: int,
                  changed: bool) -> StandOnData:
    p, v, a = (np.asarray(traj.eval(t, k), dtype=float) for k in (0, 1, 2))
    if not hasattr(traj, "segments"):
        # A circle movement is Bezier in (phi, z), not in ENU: send the state only.
        return StandOnData(sender_id=cfg.agent_id, seq=seq, t_send_s=t, p_m=p, v_mps=v,
                           a_mps2=a, reply_to=reply_to, changed=changed)
    remaining = traj.split(t)[1] if traj.t0 < t < traj.t1 else traj
    # One datagram holds about ten degree-9 segments; the give-way plans over a horizon,
    # so the segments starting within it (at most MAX_SEGMENTS_SENT) are enough.
    segs = [s for s in remaining.segments if s.t0 < t + cfg.send_horizon_s]
    segs = segs[:MAX_SEGMENTS_SENT]
    return StandOnData(sender_id=cfg.agent_id, seq=seq, t_send_s=t, p_m=p, v_mps=v, a_mps2=a,
                       segments=StandOnData.segments_from(_Segments(tuple(segs))),
                       reply_to=reply_to, changed=changed)


def standon_step(cfg: StandOnConfig, state: StandOnState, t: float, local: LocalState,
                 inbox: Sequence[Any]) -> tuple[StandOnState, StepOutput]:
    """One step of ``A_S``: apply due trajectory changes, answer requests."""
    traj, seq, nxt = state.trajectory, state.seq, state.next_change
    events: list[Event] = []
    out: list = []
    changed = False
    while nxt < len(cfg.changes) and cfg.changes[nxt][0] <= t:
        t_c, desired = cfg.changes[nxt]
        new = cfg.planner.rejoin(t, traj, desired) if cfg.planner is not None else desired
        if new is not None:
            traj, changed = new, True
            events.append(Event(t, EventType.DESIRED_CHANGE, {"t_change_s": t_c}))
        nxt += 1
    if changed and cfg.push_on_change:
        seq += 1
        out.append(_standon_data(cfg, traj, t, seq, 0, True))
    for item in inbox:
        msg = item.msg
        if isinstance(msg, Request):
            seq += 1
            out.append(_standon_data(cfg, traj, t, seq, msg.seq, changed))
    new_state = StandOnState(traj, nxt, seq)
    return new_state, StepOutput(tuple(out), traj, changed, tuple(events))


class StandOnUnit:
    """``A_S`` as an object: holds :class:`StandOnState`, calls :func:`standon_step`."""

    role = "stand_on"

    def __init__(self, cfg: StandOnConfig) -> None:
        self.cfg = cfg
        self.state = standon_init(cfg)

    def step(self, t: float, local: LocalState, inbox: Sequence[Any]) -> StepOutput:
        self.state, out = standon_step(self.cfg, self.state, t, local, inbox)
        return out


# ------------------------------------------------------------------------------ give-way


@dataclass(frozen=True, slots=True)
class GiveWayConfig:
    """Configuration of ``A_G``.

    Attributes
    ----------
    agent_id, peer_id : int
    desired : Trajectory
        ``w_G,d``.
    standon_limits : MotionLimits
        The stand-on's limits (its planning bounds): the set ``P_S`` assumes only these.
    standon_error_m : float
        Bound on the stand-on's true position vs its communicated reference [m]
        (its tracking error).
    events : EventConfig
    planner : GiveWayPlanner
    delay : DelaySource
    initial_sample : StandOnSample
        What is known before any reply (the briefed start state of the stand-on).
    request_period_s : float or None
        Periodic baseline: request every this many seconds regardless of events.
    ideal : bool
        Ideal baseline: read the stand-on's true state from ``LocalState`` each step.
    proactive_margin_m : float
        Extra margin of proactive plans against the communicated ``w_S`` [m].
    proactive_horizon_s : float
        Longest horizon of proactive plans (and their rejoin) [s].
    emit_prediction : bool
        Put ``P_S(t)`` into every :class:`StepOutput` (for ``/prediction``); off saves
        ~40 us per step when nothing logs it.
    """

    agent_id: int
    peer_id: int
    desired: Any
    standon_limits: MotionLimits
    standon_error_m: float
    events: EventConfig
    planner: Any
    delay: Any
    initial_sample: StandOnSample
    request_period_s: float | None = None
    ideal: bool = False
    proactive_margin_m: float = 0.3
    proactive_horizon_s: float = 25.0
    emit_prediction: bool = True


@dataclass(frozen=True, slots=True)
class GiveWayState:
    """State of ``A_G``.

    Attributes
    ----------
    trajectory : Trajectory
        Current plan ``w_G``.
    mode : str
        ``"desired"``, ``"proactive"`` or ``"reactive"``.
    sample : StandOnSample
        Data the set ``P_S`` grows from.
    standon_traj : Trajectory or None
        Communicated ``w_S`` on the own clock.
    schedule : Schedule or None
    seq : int
        Last request sequence number used.
    requests : tuple of (int, float)
        Recent requests ``(seq, t_send)``, newest last.
    outstanding : bool
        A request is waiting for its reply.
    delay : object
        Last delay estimate (``tau_max_s``).
    delay_state : object
        State of the delay estimator D.
    rtts_s : tuple of float
        Last observed request-to-answer times [s] (own clock), newest last.
    reacted_t_s, reacted_on_s : float
        Time of the last reactive change and the sample it reacted on.
    """

    trajectory: Any
    mode: str
    sample: StandOnSample
    standon_traj: Any
    schedule: Schedule | None
    seq: int
    requests: tuple[tuple[int, float], ...]
    outstanding: bool
    delay: Any
    delay_state: Any = None
    rtts_s: tuple[float, ...] = ()
    reacted_t_s: float = -math.inf
    reacted_on_s: float = -math.inf


_REQUEST_MEMORY = 32


def giveway_init(cfg: GiveWayConfig, t0: float = 0.0) -> GiveWayState:
    ds, est = cfg.delay.estimate(cfg.delay.init(), t0, cfg.events.s_max_m, 0.0)
    return GiveWayState(trajectory=cfg.desired, mode="desired", sample=cfg.initial_sample,
                        standon_traj=None, schedule=None, seq=0, requests=(),
                        outstanding=False, delay=est, delay_state=ds)


def _contingency_planner(cfg: GiveWayConfig, sample: StandOnSample):
    lim = cfg.standon_limits

    def plan(t_sw: float, traj: Any) -> Any:
        s = predict(sample, lim, t_sw)
        return cfg.planner.evade(t_sw, traj, s.ellipsoids[0].center, sample.velocity_mps)

    return plan


def _schedule(cfg: GiveWayConfig, sample: StandOnSample, requests: tuple, answer_s: float,
              t: float, traj: Any) -> Schedule:
    t_last = requests[-1][1] if requests else -math.inf
    # schedule_next leads by 2 tau + latency; express the answer bound in that form.
    tau_eff = max(0.5 * (answer_s - cfg.events.latency_s), 0.0)
    return schedule_next(sample, cfg.standon_limits, traj, t, tau_eff, t_last,
                         cfg.events, _contingency_planner(cfg, sample))


def _band_ok(cfg: GiveWayConfig, traj: Any, other: Any, t0: float, t1: float) -> bool:
    """``traj`` keeps the band (with the proactive margin) against ``other`` on ``[t0, t1]``."""
    from onboard.trajectory import distance_extrema

    if other is None or t1 <= t0:
        return True
    d_min, _, d_max, _ = distance_extrema(traj, other, t0, t1, 1e-3)
    e = cfg.events.own_error_m + cfg.standon_error_m + cfg.proactive_margin_m
    # Half the margin as hysteresis: a plan made for the band is not re-planned at once.
    return d_min >= cfg.events.s_min_m + 0.5 * e and d_max <= cfg.events.s_max_m - 0.5 * e


def _accept_sample(cfg: GiveWayConfig, current: StandOnSample, requests: tuple,
                   msg: StandOnData, t_rx: float) -> StandOnSample | None:
    req = dict(requests)
    if msg.reply_to not in req:
        return None  # a push or a reply to a forgotten request: no lower time bound
    cand = StandOnSample.clock_free(msg.p_m, msg.v_mps, req[msg.reply_to], t_rx,
                                    cfg.standon_error_m, 0.0)
    # Reordered replies: keep the sample whose interval starts later (the smaller set).
    return cand if cand.t_lo_s >= current.t_lo_s else None


#: Observed round trips kept for the empirical answer bound.
_RTT_MEMORY = 16
#: Factor on the largest recent round trip in the empirical answer bound (covers jitter
#: between the recent maximum and the next answer; the model bound applies as well).
RTT_BOUND_FACTOR = 1.25


def _answer_bound(cfg: GiveWayConfig, est: Any, rtts: tuple[float, ...]) -> float:
    """Request-to-answer bound [s]: the model's ``2 tau_max + latency`` or, if the link was
    slower lately (delays the model does not know of), the observed round trips."""
    model = answer_time(cfg.events, _tau(est))
    return max(model, RTT_BOUND_FACTOR * max(rtts)) if rtts else model


#: The delay estimate is refreshed at least this often [s] (and on every reception and
#: whenever the distance leaves its band): its cost is ~0.1 ms and it changes slowly.
DELAY_REFRESH_S = 1.0


def giveway_step(cfg: GiveWayConfig, st: GiveWayState, t: float, local: LocalState,
                 inbox: Sequence[Any]) -> tuple[GiveWayState, StepOutput]:
    """One step of ``A_G``: receptions, delay update, proactive/return, reactive, requests."""
    events: list[Event] = []
    out: list = []
    traj0 = traj = st.trajectory
    mode, sample, w_s = st.mode, st.sample, st.standon_traj
    outstanding, requests, seq, sched = st.outstanding, st.requests, st.seq, st.schedule
    dstate, est, rtts = st.delay_state, st.delay, st.rtts_s
    new_data = False

    # (2) receptions
    for item in inbox:
        msg = item.msg
        if not isinstance(msg, StandOnData):
            continue
        if msg.segments:
            req = dict(requests)
            # Stand-on clock -> own clock: its stamp lies in [t_req, t_rx] of our clock.
            off = 0.0
            if msg.reply_to in req:
                off = 0.5 * (req[msg.reply_to] + item.t_rx_s) - msg.t_send_s
            w_s = shift_trajectory(msg.trajectory(), off)
        acc = _accept_sample(cfg, sample, requests, msg, item.t_rx_s)
        if acc is not None:
            sample = acc
            outstanding = False
            # Request sent to reply received: a round trip on our clock (refines D).
            rtt = item.t_rx_s - acc.t_lo_s
            dstate = cfg.delay.observe_round_trip(dstate, item.t_rx_s, rtt)
            rtts = (rtts + (rtt,))[-_RTT_MEMORY:]
        new_data = True
        events.append(Event(t, EventType.RECEPTION, {
            "seq": msg.seq, "reply_to": msg.reply_to, "changed": msg.changed,
            "used_for_set": acc is not None,
            "t_data_lo_s": sample.t_lo_s, "t_data_hi_s": sample.t_hi_s}))
    if cfg.ideal and local.peer_p_m is not None:
        # Continuous exact knowledge: fresh data whenever the event generator would ask.
        sample = StandOnSample(local.peer_p_m, local.peer_v_mps, t, t, 0.0, 0.0)
        if sched is None or t >= sched.t_request_s or local.peer_trajectory is not w_s:
            w_s = local.peer_trajectory
            new_data = True

    # (5) delay-estimate update from the largest distance expected now (the speed ball's
    # far side bounds it), refreshed on data, on leaving the band, and periodically.
    flat = traj.flat_outputs(t)
    w_now = flat[0]
    d_max = max(speed_ball(sample, cfg.standon_limits, t).max_distance_bound(w_now),
                cfg.events.s_min_m)
    band = getattr(est, "band_m", None)
    recomputed = False
    if (new_data or band is None or not band[0] <= d_max <= band[1]
            or t - getattr(est, "t", -math.inf) >= DELAY_REFRESH_S):
        v_rel = float(np.linalg.norm(flat[1] - sample.velocity_mps))
        dstate, est = cfg.delay.estimate(dstate, t, d_max, v_rel)
        recomputed = bool(est.recomputed)
        if recomputed:
            events.append(Event(t, EventType.DELAY_UPDATE, {
                "tau_max_s": float(est.tau_max_s), "distance_m": d_max,
                "reason": getattr(est, "reason", "")}))
    need_schedule = sched is None or new_data or recomputed
    answer_s = _answer_bound(cfg, est, rtts)

    # (3) proactive change / return, only on new data, over the span where w_S is known
    # (beyond its end a trajectory holds its end point, which the stand-on need not do).
    if new_data and w_s is not None and w_s.t1 > t + cfg.events.t_min_s:
        h = min(cfg.proactive_horizon_s, w_s.t1 - t)
        e = cfg.events.own_error_m + cfg.standon_error_m + cfg.proactive_margin_m
        lo, hi = cfg.events.s_min_m + e, cfg.events.s_max_m - e
        returned = False
        if mode != "desired" and _band_ok(cfg, cfg.desired, w_s, t, t + h):
            # Back to w_G,d: within the band by a proactive rejoin; from outside it (after
            # an escape) by a plain join, s_max being restored on the way.
            cand = cfg.planner.keep_separation(t, traj, cfg.desired, w_s, lo, hi, h)
            if cand is None:
                cand = cfg.planner.rejoin(t, traj, cfg.desired, reactive=True)
            if cand is not None and _safe_now(cfg, sample, answer_s, t, cand):
                traj, mode, returned = cand, "desired", True
                events.append(Event(t, EventType.RETURN, {}))
        # An escape ends on the first data that allows it, whether or not w_G,d is clear:
        # the escape serves s_min only and would otherwise run on, away from the band.
        if not returned and (mode == "reactive" or not _band_ok(cfg, traj, w_s, t, t + h)):
            cause = "end_escape" if mode == "reactive" else "conflict_with_w_S"
            cand = cfg.planner.keep_separation(t, traj, cfg.desired, w_s, lo, hi, h)
            if cand is not None and _safe_now(cfg, sample, answer_s, t, cand):
                traj, mode = cand, "proactive"
                events.append(Event(t, EventType.PROACTIVE, {"cause": cause, "horizon_s": h}))
            elif mode == "reactive":
                # No plan into the band yet (too far or too fast): stop escaping once data
                # says it is safe to, so that the way back stays short.
                cand = cfg.planner.brake(t, traj)
                if cand is not None and _safe_now(cfg, sample, answer_s, t, cand):
                    traj, mode = cand, "proactive"
                    events.append(Event(t, EventType.PROACTIVE, {"cause": "end_escape"}))
    if need_schedule or traj is not traj0:
        sched = _schedule(cfg, sample, requests, answer_s, t, traj)

    # (4) reactive change: t_k reached without data. Once per data, or again after half
    # the contingency's verified horizon (a long blackout): this bounds the event rate.
    reacted_t, reacted_on = st.reacted_t_s, st.reacted_on_s
    may_react = (sample.t_lo_s != reacted_on
                 or t >= reacted_t + 0.5 * cfg.events.verify_horizon_s)
    if t >= sched.t_event_s and sched.contingency is not None and may_react:
        traj, mode = sched.contingency, "reactive"
        reacted_t, reacted_on = t, sample.t_lo_s
        events.append(Event(t, EventType.REACTIVE, {"verified": sched.verified,
                                                    "cause": sched.cause}))
        sched = _schedule(cfg, sample, requests, answer_s, t, traj)

    # (1) requests: event-based at t_c,k, or periodic; retry when the answer is overdue.
    tau = _tau(est)
    t_last = requests[-1][1] if requests else -math.inf
    if cfg.ideal:
        due = False
    elif cfg.request_period_s is not None:
        due = t - t_last >= cfg.request_period_s - 1e-9
    elif outstanding:
        # A retry is a request like any other: it also keeps the minimum spacing T_min.
        due = t - t_last >= max(answer_s, min_inter_event_time(cfg.events, tau)) - 1e-9
    else:
        due = t >= sched.t_request_s and t - t_last >= min_inter_event_time(cfg.events, tau)
    if due:
        seq += 1
        out.append(Request(sender_id=cfg.agent_id, seq=seq, t_send_s=t))
        events.append(Event(t, EventType.REQUEST, {"seq": seq, "retry": outstanding,
                                                   "t_event_s": sched.t_event_s,
                                                   "tau_max_s": tau, "answer_s": answer_s,
                                                   "cause": sched.cause}))
        requests = (requests + ((seq, t),))[-_REQUEST_MEMORY:]
        outstanding = True

    new = GiveWayState(trajectory=traj, mode=mode, sample=sample, standon_traj=w_s,
                       schedule=sched, seq=seq, requests=requests, outstanding=outstanding,
                       delay=est, delay_state=dstate, rtts_s=rtts, reacted_t_s=reacted_t,
                       reacted_on_s=reacted_on)
    p_set = predict(sample, cfg.standon_limits, t) if cfg.emit_prediction else None
    return new, StepOutput(tuple(out), traj, traj is not traj0, tuple(events), p_set, est)


def _safe_now(cfg: GiveWayConfig, sample: StandOnSample, answer_s: float, t: float,
              cand: Any) -> bool:
    """A new plan is taken only if the set cannot reach it before data could be renewed."""
    hold = answer_s + min_inter_event_time(cfg.events, 0.5 * answer_s)
    return check_plan(sample, cfg.standon_limits, cand, t, t + hold, cfg.events) is None


class GiveWayUnit:
    """``A_G`` (event-based): holds :class:`GiveWayState`, calls :func:`giveway_step`."""

    role = "give_way"

    def __init__(self, cfg: GiveWayConfig, t0: float = 0.0) -> None:
        self.cfg = cfg
        self.state = giveway_init(cfg, t0)

    def step(self, t: float, local: LocalState, inbox: Sequence[Any]) -> StepOutput:
        self.state, out = giveway_step(self.cfg, self.state, t, local, inbox)
        return out


class PeriodicGiveWayUnit(GiveWayUnit):
    """Baseline: requests ``S_S`` every ``period_s`` (10 Hz default), same safety logic."""

    def __init__(self, cfg: GiveWayConfig, period_s: float = 0.1, t0: float = 0.0) -> None:
        super().__init__(dataclasses.replace(cfg, request_period_s=period_s), t0)


class IdealGiveWayUnit(GiveWayUnit):
    """Baseline: continuous exact knowledge of the stand-on (``LocalState.peer_*``), no radio."""

    def __init__(self, cfg: GiveWayConfig, t0: float = 0.0) -> None:
        super().__init__(dataclasses.replace(cfg, ideal=True), t0)


# ------------------------------------------------------------------- planning unit T


def timed_trajectory(times_s: Sequence[float], points_m: np.ndarray, limits: Any) -> Any:
    """Desired trajectory through timed waypoints: degree-9 segments at rest in a, j, s (1.12).

    Via velocities are Catmull-Rom (``(p_{i+1} - p_{i-1}) / (t_{i+1} - t_{i-1})``), the end
    velocities one-sided chords (zero where the path starts or ends with a hold, i.e. a
    repeated point); the limits are verified by ``onboard.planning.check_limits``.

    Raises
    ------
    ValueError
        If a segment violates ``limits`` (the message names the segment and the reason).
    """
    from onboard.planning import check_limits, rest_segment
    from onboard.trajectory import Trajectory

    t = np.asarray(times_s, dtype=float)
    p = np.asarray(points_m, dtype=float)
    vel = np.zeros_like(p)
    vel[1:-1] = (p[2:] - p[:-2]) / (t[2:] - t[:-2])[:, None]
    vel[0] = (p[1] - p[0]) / (t[1] - t[0])
    vel[-1] = (p[-1] - p[-2]) / (t[-1] - t[-2])
    # A waypoint repeated (a hold) must be passed at rest, or the path overshoots it.
    for i in range(1, len(p) - 1):
        if np.allclose(p[i], p[i - 1]) or np.allclose(p[i], p[i + 1]):
            vel[i] = 0.0
    segs = [rest_segment(p[i], vel[i], p[i + 1], vel[i + 1], t[i], t[i + 1])
            for i in range(len(t) - 1)]
    traj = Trajectory(segs)
    rep = check_limits(traj, limits)
    if not rep.ok:
        raise ValueError(f"waypoints {t[0]}..{t[-1]} s: desired trajectory violates the limits "
                         f"({rep.reason})")
    return traj


#: Sampling step [s] of the band projection of ``w_G,d`` (:meth:`PlanningT.band_shadow`).
SHADOW_STEP_S = 1.0
#: Share of the band width kept off each edge by the band projection: interpolation between
#: the 1-s samples cuts corners by much less than this on the shipped scenarios.
SHADOW_MARGIN = 0.3


@dataclass(frozen=True, slots=True)
class PlanningT:
    """The planning unit T over ``onboard.planning`` (tasks + the one planning algorithm).

    Implements :class:`GiveWayPlanner` and :class:`StandOnPlanner`; every result starts
    from the current plan's full state at ``t0`` (C4 join); the slower changes keep the
    plan's past (``splice``), the escape starts at ``t0``.

    Attributes
    ----------
    limits : onboard.planning.Limits
        Speed (nominal and reactive), tilt and thrust limits of this agent.
    evade_cruise_s : float
        Cruise time of a reactive escape [s]: long enough to cover the verification horizon.
    join_min_s : float
        Shortest join onto a new desired trajectory [s] (stand-on).
    """

    limits: Any
    evade_cruise_s: float = 10.0
    join_min_s: float = 1.5

    def evade(self, t0: float, traj: Any, threat_center_m: np.ndarray,
              threat_velocity_mps: np.ndarray) -> Any:
        from onboard.planning import Evade, plan

        task = Evade(traj.flat_outputs(t0), t0, threat_center_m, threat_velocity_mps,
                     cruise_s=self.evade_cruise_s)
        # No refinement: the shortest escape matters less than planning it in time, and the
        # escape is verified against P_S anyway. Not spliced: it is only followed from t0 on
        # (the event generator switches to it at t0), and a splice costs a Trajectory build.
        res = plan(task, self.limits, refine_steps=0)
        # An escape beyond the limits is still the best fallback there is (best effort; the
        # event generator reports it as unverified).
        return res.trajectory

    def keep_separation(self, t0: float, traj: Any, desired: Any, other: Any, s_lo_m: float,
                        s_hi_m: float, horizon_s: float) -> Any:
        from onboard.planning import KeepSeparation, plan

        if not s_lo_m < s_hi_m:
            return None
        task = KeepSeparation(traj.flat_outputs(t0), t0, desired, other, s_lo_m, s_hi_m,
                              horizon_s)
        res = plan(task, self.limits)
        if res.feasible:
            return traj.splice(res.trajectory)
        # No rejoin with w_G,d inside the horizon: w_G,d itself conflicts with w_S up to the
        # horizon's end (the stand-on takes the give-way's path or destination). Keep the
        # band by following w_G,d's projection into it instead, the closest path to w_G,d
        # the band allows; the return to w_G,d itself follows once data shows it is clear.
        shadow = self.band_shadow(t0, desired, other, s_lo_m, s_hi_m, horizon_s)
        if shadow is None:
            return None
        res = plan(KeepSeparation(traj.flat_outputs(t0), t0, shadow, other, s_lo_m, s_hi_m,
                                  horizon_s), self.limits)
        return traj.splice(res.trajectory) if res.feasible else None

    def band_shadow(self, t0: float, desired: Any, other: Any, s_lo_m: float, s_hi_m: float,
                    horizon_s: float) -> Any:
        """``desired`` projected into the band around ``other`` on ``[t0, t0 + horizon_s]``.

        Radial projection of ``desired(t)`` onto ``[s_lo + m, s_hi - m]`` around
        ``other(t)`` at ``SHADOW_STEP_S`` (``m = SHADOW_MARGIN`` of the band width: the
        interpolation between samples may cut corners), ending at rest: a timed path
        through those points (:func:`timed_trajectory`). ``None`` if it breaks the limits.
        """
        n = max(int(math.ceil(horizon_s / SHADOW_STEP_S)), 1)
        times = t0 + np.linspace(0.0, horizon_s, n + 1)
        o = np.asarray(other.eval(times), dtype=float)
        rel = np.asarray(desired.eval(times), dtype=float) - o
        dist = np.linalg.norm(rel, axis=1)
        m = SHADOW_MARGIN * (s_hi_m - s_lo_m)
        target = np.clip(dist, s_lo_m + m, s_hi_m - m)
        # Where desired meets other the direction is undefined: keep the previous one.
        unit = np.empty_like(rel)
        last = np.array([0.0, 1.0, 0.0])
        for i in range(len(times)):
            if dist[i] > 1e-6:
                last = rel[i] / dist[i]
            unit[i] = last
        pts = o + target[:, None] * unit
        # Repeat the last point: the shadow ends at rest and holds there.
        times = np.append(times, times[-1] + SHADOW_STEP_S)
        pts = np.vstack([pts, pts[-1]])
        try:
            return timed_trajectory(times, pts, self.limits)
        except ValueError:
            return None

    def brake(self, t0: float, traj: Any) -> Any:
        """Brake to hover from ``traj``'s state at ``t0`` (``BrakeToHover``), or ``None``."""
        from onboard.planning import BrakeToHover, plan

        if float(np.linalg.norm(traj.eval(t0, 1))) < 0.05:
            return None  # already at rest
        res = plan(BrakeToHover(traj.flat_outputs(t0), t0), self.limits)
        return traj.splice(res.trajectory) if res.feasible else None

    def rejoin(self, t0: float, traj: Any, desired: Any, reactive: bool = False) -> Any:
        """Join ``desired`` at its first breakpoint at least ``join_min_s`` ahead that keeps
        the limits (the reactive speed cap if ``reactive``: a give-way coming back from an
        escape); if none does from the current state (large jerk or snap make long joins
        swing out), brake to hover first (``BrakeToHover``) and join from rest. ``None`` if
        neither works."""
        from onboard.planning import BrakeToHover, plan

        new = self._join(t0, traj, desired, reactive)
        if new is not None:
            return new
        res = plan(BrakeToHover(traj.flat_outputs(t0), t0), self.limits)
        if not res.feasible:
            return None
        braked = traj.splice(res.trajectory)
        return self._join(res.trajectory.t1, braked, desired, reactive)

    def _join(self, t0: float, traj: Any, desired: Any, reactive: bool) -> Any:
        from onboard.planning import check_limits, segment_from_derivatives
        from onboard.trajectory import Trajectory

        start = traj.flat_outputs(t0)
        cands = [b for b in desired.breakpoints if b >= t0 + self.join_min_s]
        if not cands or cands[-1] < desired.t1:
            cands.append(max(desired.t1, t0 + self.join_min_s))
        for tj in cands:
            seg = segment_from_derivatives(start, desired.flat_outputs(tj), t0, tj)
            tail = desired.split(tj)[1].segments if desired.t0 < tj < desired.t1 else ()
            new = Trajectory((seg,) + tuple(tail))
            if check_limits(new, self.limits, t0, tj, reactive).ok:
                return traj.splice(new)
        return None


# ------------------------------------------------------------------ circular movement


@dataclass(frozen=True, slots=True)
class CircularStandOnPlanner:
    """Stand-on planner on a circle: a change is ``("speed", v_mps)`` or ``("z", z_m)``."""

    limits: Any
    omega_min_radps: float
    omega_max_radps: float
    hold_s: float = 600.0

    def rejoin(self, t0: float, traj: Any, change: tuple[str, float]) -> Any:
        from onboard.planning import CircularSpeedChange, HeightChange, plan

        start = traj.phase_z.flat_outputs(t0)
        kind, value = change
        d = 1.0 if start[1, 0] >= 0 else -1.0
        if kind == "speed":
            w = min(max(d * value / traj.radius_m, self.omega_min_radps), self.omega_max_radps)
            task = CircularSpeedChange(start, t0, w, traj.radius_m, traj.center_m,
                                       self.omega_min_radps, self.omega_max_radps, self.hold_s)
        else:
            task = HeightChange(start, t0, value, traj.radius_m, traj.center_m, self.hold_s)
        res = plan(task, self.limits)
        return res.trajectory if res.feasible else None


@dataclass(frozen=True, slots=True)
class FormationConfig:
    """Configuration of the give-way on a circle (thesis (1.3)-(1.7), Assumption 1.3).

    Attributes
    ----------
    agent_id, peer_id : int
    desired : CylindricalTrajectory
        The give-way's desired circle movement.
    standon_limits : CircularLimits
        The stand-on's phase-rate, tangential-acceleration and height bounds (for ``P_S``).
    gamma_deg : float
        Tolerance of the phase difference around 180 deg.
    limits : onboard.planning.Limits
        The give-way's planning limits.
    omega_min_radps, omega_max_radps : float
        The give-way's angular-rate range (signed by the direction).
    standon_error_m : float
        Stand-on tracking error bound (phase error ``e / r``, height error ``e``).
    latency_s, t_min_s : float
        As in :class:`onboard.events.EventConfig`.
    margin_deg : float
        Requests aim to keep the phase interval this far inside the band.
    phase_gain_per_s : float
        Phase correction rate: ``omega = omega_S + gain * phase error``.
    horizon_s : float
        Look-ahead of the phase-interval search [s].
    """

    agent_id: int
    peer_id: int
    desired: Any
    standon_limits: Any
    gamma_deg: float
    limits: Any
    omega_min_radps: float
    omega_max_radps: float
    standon_error_m: float
    latency_s: float
    t_min_s: float = 0.1
    margin_deg: float = 5.0
    phase_gain_per_s: float = 0.5
    horizon_s: float = 10.0
    hold_s: float = 600.0
    emit_prediction: bool = True


@dataclass(frozen=True, slots=True)
class FormationState:
    """State of the circular give-way: plan, stand-on sample, requests, next event."""

    trajectory: Any
    sample: Any
    seq: int = 0
    requests: tuple[tuple[int, float], ...] = ()
    outstanding: bool = False
    t_event_s: float = -math.inf
    rtts_s: tuple[float, ...] = ()


def _circle_sample(cfg: FormationConfig, p: np.ndarray, v: np.ndarray, t_lo: float,
                   t_hi: float) -> Any:
    from onboard.prediction import CircularSample

    c = cfg.desired.center_m
    phase = math.atan2(float(p[1]) - float(c[1]), float(p[0]) - float(c[0]))
    e = cfg.standon_error_m
    return CircularSample(phase, math.hypot(float(v[0]), float(v[1])), float(p[2]),
                          float(v[2]), t_lo, t_hi, e / cfg.desired.radius_m, e)


def _phase_event_time(cfg: FormationConfig, sample: Any, traj: Any, t: float) -> float:
    """First time (grid 0.05 s) the phase-difference interval may leave the inner band."""
    from onboard.prediction import predict_circular

    band_lo = math.pi - math.radians(cfg.gamma_deg - cfg.margin_deg)
    band_hi = math.pi + math.radians(cfg.gamma_deg - cfg.margin_deg)
    for tt in np.arange(t, t + cfg.horizon_s, 0.05):
        inc = predict_circular(sample, cfg.standon_limits, float(tt))
        phi_g = float(traj.phase_z.eval(float(tt))[0])
        lo, hi = phi_g - inc.phase_hi_rad, phi_g - inc.phase_lo_rad
        shift = 2.0 * math.pi * math.floor(0.5 * (lo + hi) / (2.0 * math.pi))
        if lo - shift < band_lo or hi - shift > band_hi:
            return float(tt)
    return t + cfg.horizon_s


def _formation_replan(cfg: FormationConfig, sample: Any, traj: Any, t: float) -> Any:
    """Height change to the other height if the stand-on takes ours, else a phase correction."""
    from onboard.planning import CircularSpeedChange, HeightChange, plan

    lim = cfg.standon_limits
    start = traj.phase_z.flat_outputs(t)
    z_g = float(start[0, 1])
    heading = lim.z_h_m if sample.v_z_mps > 0.05 else lim.z_l_m if sample.v_z_mps < -0.05 \
        else (lim.z_h_m if abs(sample.z_m - lim.z_h_m) < abs(sample.z_m - lim.z_l_m)
              else lim.z_l_m)
    z_target = lim.z_l_m if heading == lim.z_h_m else lim.z_h_m
    if abs(z_g - z_target) > 1e-3 and abs(float(start[1, 1])) < 1e-6:
        res = plan(HeightChange(start, t, z_target, traj.radius_m, traj.center_m, cfg.hold_s),
                   cfg.limits)
        if res.feasible:
            return res.trajectory
    d = lim.direction
    w_s = d * sample.speed_mps / lim.radius_m
    tm = 0.5 * (sample.t_lo_s + sample.t_hi_s)
    err = (sample.phase_rad + w_s * (t - tm) + math.pi) - float(start[0, 0])
    err = (err + math.pi) % (2.0 * math.pi) - math.pi
    w = min(max(w_s + cfg.phase_gain_per_s * err, cfg.omega_min_radps), cfg.omega_max_radps)
    if abs(w - float(start[1, 0])) < 1e-3:
        return None
    res = plan(CircularSpeedChange(start, t, w, traj.radius_m, traj.center_m,
                                   cfg.omega_min_radps, cfg.omega_max_radps, cfg.hold_s),
               cfg.limits)
    return res.trajectory if res.feasible else None


def formation_step(cfg: FormationConfig, st: FormationState, t: float, local: LocalState,
                   inbox: Sequence[Any]) -> tuple[FormationState, StepOutput]:
    """One step of the circular give-way: receptions -> phase/height plan, requests at
    ``t_k - answer bound`` where ``t_k`` is when the phase interval may leave the band."""
    events: list[Event] = []
    out: list = []
    traj0 = traj = st.trajectory
    sample, seq, requests, outstanding = st.sample, st.seq, st.requests, st.outstanding
    t_event, rtts = st.t_event_s, st.rtts_s
    req = dict(requests)
    new_data = False
    for item in inbox:
        msg = item.msg
        if isinstance(msg, StandOnData) and msg.reply_to in req:
            t_req = req[msg.reply_to]
            if t_req >= sample.t_lo_s:
                sample = _circle_sample(cfg, msg.p_m, msg.v_mps, t_req, item.t_rx_s)
                rtts = (rtts + (item.t_rx_s - t_req,))[-_RTT_MEMORY:]
                outstanding, new_data = False, True
                events.append(Event(t, EventType.RECEPTION, {"seq": msg.seq,
                                                             "reply_to": msg.reply_to}))
    if new_data:
        cand = _formation_replan(cfg, sample, traj, t)
        if cand is not None:
            traj = cand
            events.append(Event(t, EventType.PROACTIVE, {"cause": "phase_or_height"}))
    if new_data or traj is not traj0 or t_event == -math.inf:
        t_event = _phase_event_time(cfg, sample, traj, t)
    answer = max(2.0 * 0.005 + cfg.latency_s, RTT_BOUND_FACTOR * max(rtts) if rtts else 0.0)
    t_last = requests[-1][1] if requests else -math.inf
    spacing = max(cfg.t_min_s, answer) if outstanding else cfg.t_min_s
    if t >= t_event - answer and t - t_last >= spacing - 1e-9:
        seq += 1
        out.append(Request(sender_id=cfg.agent_id, seq=seq, t_send_s=t))
        events.append(Event(t, EventType.REQUEST, {"seq": seq, "retry": outstanding,
                                                   "t_event_s": t_event, "answer_s": answer}))
        requests = (requests + ((seq, t),))[-_REQUEST_MEMORY:]
        outstanding = True
    new = FormationState(traj, sample, seq, requests, outstanding, t_event, rtts)
    return new, StepOutput(tuple(out), traj, traj is not traj0, tuple(events), None, None)


class FormationGiveWayUnit:
    """The give-way on a circle (formation scenario): holds :class:`FormationState`."""

    role = "give_way"

    def __init__(self, cfg: FormationConfig, initial_sample: Any) -> None:
        self.cfg = cfg
        self.state = FormationState(cfg.desired, initial_sample)

    def step(self, t: float, local: LocalState, inbox: Sequence[Any]) -> StepOutput:
        self.state, out = formation_step(self.cfg, self.state, t, local, inbox)
        return out
