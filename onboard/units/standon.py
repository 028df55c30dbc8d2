"""The stand-on control unit ``A_S`` (method.md section 3): follows ``w_S,d``, replans on
its changes, pushes and answers ``S_S`` with its reference state, its measured state, its
current tracking bound and the remaining ``w_S``.

Its interfaces are in :mod:`onboard.units.interfaces`; :mod:`onboard.units.build` builds it
from a scenario.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from onboard.link.messages import Request, StandOnData
from onboard.units.clock import ClockConfig, ClockState, clock_estimate, clock_observe
from onboard.units.events import Event, EventType
from onboard.units.interfaces import (
    BOUND_GROWTH_PUSH,
    DELAY_REFRESH_S,
    QUIET_MARGIN_S,
    LocalState,
    StepOutput,
    excess_window,
    fast_init,
    schedule_after_clock_steps,
    split_inbox,
    tracking_error_m,
    window_after_quiet_steps,
)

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
    tracking_bound_m : float
        Declared bound on the tracking error ``e_S`` [m] (what the give-way's set assumes);
        the measured error is monitored against it, and every ``S_S`` carries the larger of
        the two (infinite: nothing declared, only the measured error is sent).
    agent_type, motion : int, MotionLimits or None
        This agent's type (``onboard.link.messages.AGENT_*``) and motion limits, stated in
        every ``S_S`` so the give-way's set fits this agent (issue 16); ``None``: unstated.
    push_min_interval_s : float
        Pushes are at least this far apart [s] (``T_min`` of the event generator): a change
        within it is pushed once the interval has passed, with the trajectory then in
        force, so that the give-way's event rate never depends on the stand-on's changes.
    delay : DelaySource or None
        The stand-on's own delay estimator (the article's flow): it learns from this
        radio's attempt reports, and its ``tau_max`` spaces this radio's resends of an
        unacknowledged ``S_S`` (``2 tau_max``). ``None``: no estimate, the radio keeps its
        configured spacing.
    delay_distance_m : float
        The distance the estimate is made for [m]: the give-way's ``s_max`` (the
        stand-on is told no position of the give-way; the aim keeps it within ``s_max``,
        and the attempts it learns from carry the real distance's losses).
    """

    agent_id: int
    peer_id: int
    desired: Any
    changes: tuple[tuple[float, Any], ...] = ()
    planner: Any = None
    push_on_change: bool = True
    send_horizon_s: float = 30.0
    push_min_interval_s: float = 0.1
    tracking_bound_m: float = math.inf
    clock: ClockConfig = ClockConfig()
    agent_type: int = 0
    motion: Any = None
    delay: Any = None
    delay_distance_m: float = math.nan


@fast_init
@dataclass(frozen=True, slots=True)
class StandOnState:
    """State of ``A_S``: its trajectory ``w_S``, next change index, message sequence, the
    time of the last push [s], whether a change waits to be pushed, whether the tracking
    error is above its declared bound, the errors beyond the declared bound of the last
    ``TRACK_WINDOW_S`` (``excess_window``; the largest is the bound stated), the bound last sent
    [m], whether a larger bound waits to be pushed, the clock exchanges with the give-way
    (from the stamps its requests echo), the give-way's tracking bound as its requests
    state it (first stated, largest) [m], the communication times the newest request
    scheduled as ``(reply_to, t_send_s)`` [s, own clock] and that request's
    seq, and the own delay estimator's state and estimate (a step of the own clock,
    reported as ``ClockStep``, cancels the schedule)."""

    trajectory: Any
    next_change: int = 0
    seq: int = 0
    push_t_s: float = -math.inf
    push_pending: bool = False
    tracking_exceeded: bool = False
    track_window: tuple[tuple[float, float], ...] = ()
    bound_sent_m: float = 0.0
    bound_pending: bool = False
    clock: ClockState = ClockState()
    peer_bound_m: tuple[float, float] = (0.0, 0.0)
    armed: tuple[tuple[int, float], ...] = ()
    armed_by: int = 0
    delay_state: Any = None
    delay: Any = None


#: Segments of ``w_S`` sent in one ``S_S`` (fits one datagram, docs/messages.md).
MAX_SEGMENTS_SENT = 8


def largest_standon_data_bytes() -> int:
    """Datagram size [B] of the largest ``S_S`` sent: ``MAX_SEGMENTS_SENT`` segments of the
    trajectories' degree (what a radio with a small MTU must fragment)."""
    from onboard.link.messages import HEADER_BYTES, TAG_BYTES, TrajectorySegment, encode_payload
    from onboard.trajectories.segments import SEGMENT_DEGREE

    segs = tuple(TrajectorySegment(float(i), float(i + 1), np.zeros((SEGMENT_DEGREE + 1, 3)))
                 for i in range(MAX_SEGMENTS_SENT))
    msg = StandOnData(1, 1, 0.0, [0, 0, 0], [0, 0, 0], [0, 0, 0], segs)
    return HEADER_BYTES + len(encode_payload(msg)) + TAG_BYTES


@dataclass(frozen=True, slots=True)
class _Segments:
    """Just ``.segments``, what ``StandOnData.segments_from`` reads."""

    segments: tuple


def standon_init(cfg: StandOnConfig, t0: float = 0.0) -> StandOnState:
    if cfg.delay is None:
        return StandOnState(trajectory=cfg.desired)
    ds, est = cfg.delay.estimate(cfg.delay.init(), t0, cfg.delay_distance_m, 0.0)
    return StandOnState(trajectory=cfg.desired, delay_state=ds, delay=est)


def _own_delay(cfg: StandOnConfig, state: StandOnState, t: float, inbox: Sequence[Any]
               ) -> tuple[Any, Any, list, list]:
    """The delay estimator's state and estimate after this step's attempt reports, the
    inbox's messages and its reports of steps of the own clock (the reports are the
    shell's and the radio's, not the give-way's)."""
    reports, steps, msgs = split_inbox(inbox)
    if cfg.delay is None:
        return state.delay_state, state.delay, msgs, steps
    ds, est = state.delay_state, state.delay
    for rep in reports:
        ds = cfg.delay.observe_attempt(ds, rep.t_s, rep.lost, cfg.delay_distance_m)
    if reports or t - getattr(est, "t", -math.inf) >= DELAY_REFRESH_S:
        ds, est = cfg.delay.estimate(ds, t, cfg.delay_distance_m, 0.0)
    return ds, est, msgs, steps


#: The largest step of the stand-on's clock the give-way's lower time bound of a scheduled
#: ``S_S`` allows without being told of it [s] (``GiveWayConfig.schedule_clock_step_s``).
#: The shells report every step of the clocks they run (``ClockStep``), which cancels the
#: schedule; this is slack for a clock adapter that steps below what its shell watches.
SCHEDULE_CLOCK_STEP_S = 0.01


def _arm(state_armed: tuple, armed_by: int, msg: Request, t_rx: float
         ) -> tuple[tuple[tuple[int, float], ...], int]:
    """The schedule after request ``msg`` (received at ``t_rx``, own clock): its times as
    delays after its send time, counted from its arrival, so that each ``S_S`` leaves no
    earlier than scheduled on the give-way's clock whatever the clocks' offset (it needs
    only their rates to agree). An older request (reordered) leaves the schedule as is."""
    if msg.seq <= armed_by:
        return state_armed, armed_by
    return tuple((msg.seq + j, t_rx + (t_c - msg.t_send_s))
                 for j, t_c in enumerate(msg.schedule_s, start=1)), msg.seq


def current_bound_m(cfg: StandOnConfig, window: tuple) -> float:
    """The tracking bound the stand-on states: declared, or the largest error beyond it
    measured in the last ``TRACK_WINDOW_S`` (``window``, from ``excess_window``). Windowed
    as the give-way's own margin is: before, one excursion (a gust, a push) made the
    stand-on state its largest error for the rest of the mission, and the give-way's set
    stayed that much wider."""
    declared = cfg.tracking_bound_m if math.isfinite(cfg.tracking_bound_m) else 0.0
    return max(declared, window[0][1]) if window else declared


def _standon_data(cfg: StandOnConfig, traj: Any, t: float, seq: int, reply_to: int,
                  changed: bool, local: LocalState, bound_m: float,
                  t_request_rx_s: float = math.nan) -> StandOnData:
    p, v, a = (np.asarray(traj.eval(t, k), dtype=float) for k in (0, 1, 2))
    # The estimate the step ran on is the measured state at t (issue 12: the thesis sends
    # measured data; the reference alone hid every deviation from the give-way).
    meas = {"p_meas_m": local.p_m, "v_meas_mps": local.v_mps, "t_meas_s": t,
            "tracking_bound_m": bound_m}
    if cfg.motion is not None:  # the give-way's set uses our type and limits (issue 16)
        m = cfg.motion
        meas.update(agent_type=cfg.agent_type, v_max_mps=m.v_max_mps,
                    a_h_max_mps2=m.a_h_max_mps2, a_z_min_mps2=m.a_z_min_mps2,
                    a_z_max_mps2=m.a_z_max_mps2)
    if not hasattr(traj, "segments"):
        # A circle movement is Bezier in (phi, z), not in ENU: send the state only.
        return StandOnData(sender_id=cfg.agent_id, seq=seq, t_send_s=t, p_m=p, v_mps=v,
                           a_mps2=a, reply_to=reply_to, changed=changed,
                           t_request_rx_s=t_request_rx_s, **meas)
    remaining = traj.pieces(t)[1] if traj.t0 < t < traj.t1 else traj.segments
    # One datagram holds about ten degree-9 segments; the give-way plans over a horizon,
    # so the segments starting within it (at most MAX_SEGMENTS_SENT) are enough.
    segs = [s for s in remaining if s.t0 < t + cfg.send_horizon_s]
    segs = segs[:MAX_SEGMENTS_SENT]
    return StandOnData(sender_id=cfg.agent_id, seq=seq, t_send_s=t, p_m=p, v_mps=v, a_mps2=a,
                       segments=StandOnData.segments_from(_Segments(tuple(segs))),
                       reply_to=reply_to, changed=changed, t_request_rx_s=t_request_rx_s,
                       **meas)


def standon_step(cfg: StandOnConfig, state: StandOnState, t: float, local: LocalState,
                 inbox: Sequence[Any]) -> tuple[StandOnState, StepOutput]:
    """One step of ``A_S``: apply due trajectory changes, push (rate-limited), answer."""
    traj, seq, nxt = state.trajectory, state.seq, state.next_change
    events: list[Event] = []
    err = tracking_error_m(local, traj, t)
    exceeded = err > cfg.tracking_bound_m
    window = excess_window(state.track_window, t, err, cfg.tracking_bound_m)
    bound = current_bound_m(cfg, window)
    # The give-way's set assumes e_S: when it no longer holds, say so and tell the give-way
    # at once (a push), and again while the error keeps growing past what it was told.
    tell = exceeded and (not state.tracking_exceeded
                         or bound > (1.0 + BOUND_GROWTH_PUSH) * state.bound_sent_m)
    if exceeded and not state.tracking_exceeded:
        events.append(Event(t, EventType.TRACKING_BOUND_EXCEEDED, {
            "error_m": err, "bound_m": cfg.tracking_bound_m}))
    out: list = []
    changed = False
    while nxt < len(cfg.changes) and cfg.changes[nxt][0] <= t:
        t_c, desired = cfg.changes[nxt]
        new = cfg.planner.rejoin(t, traj, desired) if cfg.planner is not None else desired
        if new is not None:
            traj, changed = new, True
            events.append(Event(t, EventType.DESIRED_CHANGE, {"t_change_s": t_c}))
        else:
            events.append(Event(t, EventType.DESIRED_CHANGE_REFUSED,
                                {"t_change_s": t_c, "reason": "no join within the limits"}))
        nxt += 1
    pending = state.push_pending or (changed and cfg.push_on_change)
    tell = state.bound_pending or tell
    push_t, sent = state.push_t_s, state.bound_sent_m
    if (pending or tell) and t - push_t >= cfg.push_min_interval_s - 1e-9:
        seq += 1
        out.append(_standon_data(cfg, traj, t, seq, 0, pending, local, bound))
        pending, tell, push_t, sent = False, False, t, bound
    clock, peer_bound = state.clock, state.peer_bound_m
    dstate, delay, msgs, steps = _own_delay(cfg, state, t, inbox)
    armed = schedule_after_clock_steps(state.armed, steps, t, events)
    armed_by = state.armed_by
    for item in msgs:
        msg = item.msg
        if isinstance(msg, Request):
            peer_bound = _peer_bound(peer_bound, msg, t, events)
            seq += 1
            out.append(_standon_data(cfg, traj, t, seq, msg.seq, changed, local, bound,
                                     item.t_rx_s))
            sent, tell = bound, False
            clock = standon_clock(cfg.clock, clock, msg, item.t_rx_s)
            armed, armed_by = _arm(armed, armed_by, msg, item.t_rx_s)
    due = [e for e in armed if e[1] <= t + 1e-9]
    if due:
        # The scheduled S_S (the article's flow), unasked; of several due at once (a
        # stalled step) only the newest: the give-way needs the newest data, not a queue.
        armed = armed[len(due):]
        seq += 1
        out.append(_standon_data(cfg, traj, t, seq, due[-1][0], changed, local, bound))
        sent, tell = bound, False
    new_state = StandOnState(traj, nxt, seq, push_t, pending, exceeded, window, sent, tell,
                             clock, peer_bound, armed, armed_by, dstate, delay)
    est = clock_estimate(cfg.clock, clock, t) if clock is not state.clock else None
    return new_state, StepOutput(tuple(out), traj, changed, tuple(events), clock=est,
                                 delay_estimate=delay)


def quiet_until(cfg: StandOnConfig, state: StandOnState) -> float:
    """The time [s, own clock] before which every step after ``state``'s leaves it as it is
    and sends nothing, provided its inbox is empty and its tracking error within the
    declared ``cfg.tracking_bound_m``; ``-inf`` when the next step may do more. From the
    thresholds of :func:`standon_step`: the next desired change, a push waiting for
    ``push_min_interval_s``, the scheduled ``S_S``, and ``DELAY_REFRESH_S`` of its estimate.
    Errors beyond the bound stay in its window (``track_window``), which only ages."""
    if state.tracking_exceeded:
        return -math.inf
    until = math.inf
    if state.next_change < len(cfg.changes):
        until = cfg.changes[state.next_change][0]
    if state.push_pending or state.bound_pending:
        until = min(until, state.push_t_s + cfg.push_min_interval_s - 1e-9)
    if state.armed:
        until = min(until, min(e[1] for e in state.armed) - 1e-9)
    if cfg.delay is not None:
        until = min(until, getattr(state.delay, "t", -math.inf) + DELAY_REFRESH_S)
    return until - QUIET_MARGIN_S


def _peer_bound(peer: tuple[float, float], msg: Request, t: float, events: list[Event]
                ) -> tuple[float, float]:
    """The give-way's stated bound ``(first, largest)`` after ``msg``: the first one stated
    is its declared bound (the stand-on is not briefed on the give-way's vehicle); a larger
    one means it is beyond it, which ``peer_tracking_bound`` records, once and again per
    growth by ``BOUND_GROWTH_PUSH``. The stand-on has right of way and plans against
    nobody, so knowing is all it can do; the event is the record for the flight review."""
    first, largest = peer
    told = msg.tracking_bound_m
    if told <= 0.0:
        return peer
    if first == 0.0:
        return told, told
    if told > max(first, largest) * (1.0 + BOUND_GROWTH_PUSH if largest > first else 1.0):
        events.append(Event(t, EventType.PEER_TRACKING_BOUND, {"error_m": told,
                                                               "bound_m": first}))
    return first, max(largest, told)


def standon_clock(cfg: ClockConfig, clock: ClockState, msg: Request, t_rx: float
                  ) -> ClockState:
    """The stand-on's side of the clock exchange: its reply sent at ``echo_t_sent_s``
    (own clock) arrived at ``echo_t_rx_s`` (give-way clock), this request left at
    ``t_send_s`` (give-way clock) and arrived at ``t_rx`` (own): the four stamps of one
    exchange seen from here. Impossible stamps are ignored (the give-way's own estimate,
    from its side, is what margins use)."""
    if math.isnan(msg.echo_t_sent_s) or math.isnan(msg.echo_t_rx_s):
        return clock
    try:
        return clock_observe(cfg, clock, msg.echo_t_sent_s, msg.echo_t_rx_s, msg.t_send_s,
                             t_rx)
    except ValueError:
        return clock


class StandOnUnit:
    """``A_S`` as an object: holds :class:`StandOnState`, calls :func:`standon_step`."""

    role = "stand_on"

    def __init__(self, cfg: StandOnConfig) -> None:
        self.cfg = cfg
        self.state = standon_init(cfg)

    def step(self, t: float, local: LocalState, inbox: Sequence[Any]) -> StepOutput:
        self.state, out = standon_step(self.cfg, self.state, t, local, inbox)
        return out

    def quiet_until(self) -> tuple[float, float]:
        """``(t_s, error_bound_m)``: as ``GiveWayUnit.quiet_until`` (:func:`quiet_until`)."""
        return quiet_until(self.cfg, self.state), self.cfg.tracking_bound_m

    def skip_quiet(self, t_s: Sequence[float], p_m: Any, p_ref_m: Any) -> None:
        """The quiet steps at the times ``t_s`` taken at once: the state holds no step time,
        only the window ages (``GiveWayUnit.skip_quiet`` for the arguments)."""
        self.state = dataclasses.replace(self.state, track_window=window_after_quiet_steps(
            self.state.track_window, t_s, p_m, p_ref_m, self.cfg.tracking_bound_m))
