"""The event-based give-way control unit ``A_G`` (method.md section 4): delay estimator D,
prediction G, event generator E and planning unit T wired in one pure step.

The baselines are in :mod:`onboard.units.baselines`; :mod:`onboard.units.build` builds the
units from a scenario.
"""

from __future__ import annotations

import bisect
import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from onboard.link.messages import AGENT_UNSTATED, MAX_SCHEDULE, Request, StandOnData
from onboard.units.clock import (
    ClockConfig,
    ClockEstimate,
    ClockState,
    clock_estimate,
    clock_observe,
)
from onboard.units.events import (
    Event,
    EventConfig,
    EventType,
    Schedule,
    answer_time,
    check_plan,
    min_inter_event_time,
    schedule_next,
)
from onboard.units.interfaces import (
    DELAY_REFRESH_S,
    QUIET_MARGIN_S,
    TRACK_WINDOW_S,
    LocalState,
    StepOutput,
    _tau,
    excess_window,
    fast_init,
    in_excursion,
    schedule_after_clock_steps,
    shift_trajectory,
    split_inbox,
    told_standon_bound_m,
    tracking_error_m,
    tries,
    window_after_quiet_steps,
)
from onboard.units.planning_unit import ESCAPE_SEARCH_BUDGET
from onboard.units.prediction import (
    MotionLimits,
    StandOnSample,
    predict,
    speed_ball_max_distance,
)
from onboard.units.standon import SCHEDULE_CLOCK_STEP_S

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
    clock : ClockConfig or None
        The stand-on's clock offset is estimated from the request/reply stamps and its
        bound widens every use of ``w_S`` (:mod:`onboard.units.clock`). ``None``: one
        common clock is assumed (a reply's ``w_S`` is moved by the midpoint of its own
        exchange, a push's not at all), what the code did before issue 12.
    track_monitor : bool
        Margins use the measured tracking error once it exceeds the declared one. Off only
        in tests and campaigns (``--disable-monitor tracking_bound``), never in flight.
    schedule_entries : int
        The article's message flow (method.md section 8) when > 0: every request carries
        this many future communication times ``t_c,k+j`` at which the stand-on sends
        ``S_S`` unasked, and a request is sent only when the next of them is too late for
        the data or its ``S_S`` is overdue by one answer bound (lost). 0: a request for
        every ``S_S`` (the thesis' flow). ``docs/messages.md`` compares the two.
    schedule_clock_step_s : float
        The stand-on counts the delays of a schedule on its clock and cancels the schedule
        when its shell reports a step of that clock (``ClockStep``); the lower time bound
        of a scheduled ``S_S`` allows a step this large [s] that nobody reported
        (``onboard.units.standon.SCHEDULE_CLOCK_STEP_S``).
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
    clock: ClockConfig | None = ClockConfig()
    track_monitor: bool = True
    schedule_entries: int = 0
    schedule_clock_step_s: float = SCHEDULE_CLOCK_STEP_S

    def __post_init__(self) -> None:
        n = self.schedule_entries
        if not (isinstance(n, int) and 0 <= n <= MAX_SCHEDULE):
            raise ValueError(f"GiveWayConfig.schedule_entries must be an integer in "
                             f"[0, {MAX_SCHEDULE}], got {n!r}")
        if not (math.isfinite(self.schedule_clock_step_s) and self.schedule_clock_step_s >= 0):
            raise ValueError(f"GiveWayConfig.schedule_clock_step_s must be >= 0, got "
                             f"{self.schedule_clock_step_s!r}")


@fast_init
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
    verified_until_s : float
        The current plan is verified against a sound ``P_S`` up to this time [s] (an
        escape: its verification horizon from its start, renewed while data confirms it).
    push_t_s : float
        Time of the last push used [s] (pushes are rate-limited to ``T_min``).
    observed_error_m : float
        Largest tracking error beyond the declared bound measured in the last
        ``TRACK_WINDOW_S`` [m] (0: none), ``||p_est - w_G(t)||``.
    track_window : tuple of (float, float)
        Those errors as ``(t_s, error_m)``, a running maximum: times increasing, errors
        decreasing (each one is the largest since it was measured).
    standon_told : (float, float)
        ``(t_send_s, bound_m)`` of the newest stand-on tracking error told: the bound its
        ``S_S`` stated (its largest error of the last ``TRACK_WINDOW_S``), or the distance
        of its measured position from its reference (``standon_observed_m``: the bound).
    t_step_s : float
        Time of the last step [s].
    clock : ClockState
        Clock exchanges with the stand-on (its offset and bound).
    last_reply_s : tuple of float
        ``(t_send_s, t_rx_s)`` of the last reply received (stand-on clock, own clock),
        echoed in the next request for the stand-on's estimate; NaN before any.
    standon_limits : MotionLimits or None
        The motion limits (and so the type: planar for a ground robot) the stand-on stated
        in its last ``S_S``; ``None`` before any: the briefed ``cfg.standon_limits`` hold.
    armed : tuple of (int, float, float)
        The communication times the last request scheduled (``schedule_entries`` > 0):
        ``(reply_to, t_c, t_request)``, the ``reply_to`` the stand-on's unasked ``S_S``
        will carry, the time it is sent no earlier than, and when the request that
        scheduled it was sent [s, own clock].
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
    verified_until_s: float = -math.inf
    push_t_s: float = -math.inf
    observed_error_m: float = 0.0
    track_window: tuple[tuple[float, float], ...] = ()
    standon_told: tuple[float, float] = (-math.inf, 0.0)
    t_step_s: float = -math.inf
    clock: ClockState = ClockState()
    last_reply_s: tuple[float, float] = (math.nan, math.nan)
    standon_limits: MotionLimits | None = None
    armed: tuple[tuple[int, float, float], ...] = ()

    @property
    def standon_observed_m(self) -> float:
        """The stand-on tracking error the newest ``S_S`` told [m]."""
        return self.standon_told[1]


_REQUEST_MEMORY = 32


def giveway_init(cfg: GiveWayConfig, t0: float = 0.0) -> GiveWayState:
    ds, est = cfg.delay.estimate(cfg.delay.init(), t0, cfg.events.s_max_m, 0.0)
    return GiveWayState(trajectory=cfg.desired, mode="desired", sample=cfg.initial_sample,
                        standon_traj=None, schedule=None, seq=0, requests=(),
                        outstanding=False, delay=est, delay_state=ds)


def start_schedule(cfg: GiveWayConfig, st: GiveWayState, t: float) -> Schedule:
    """The schedule the first step at ``t`` computes from ``st`` before any data (what the
    start gate, ``onboard.units.preflight.giveway_start``, needs verified)."""
    lead_s = tries(st.delay) * _answer_bound(cfg, st.delay, ())
    return _schedule(cfg, st.sample, (), lead_s, t, st.trajectory)


def _contingency_planner(cfg: GiveWayConfig, sample: StandOnSample):
    """``(plan, room)`` for :func:`schedule_next`: the escapes leaving a plan at a switch
    time, best first (every direction the planner's search offers, when it offers one),
    and the share of escape directions the airspace leaves open there."""
    lim = cfg.standon_limits
    search = getattr(cfg.planner, "escapes", None)
    room_of = getattr(cfg.planner, "escape_room", None)

    centres: dict[float, np.ndarray] = {}
    rooms: dict[tuple[float, int], tuple[Any, float]] = {}

    def centre(t_sw: float) -> np.ndarray:
        if t_sw not in centres:  # the plan and the room at one switch time share it
            centres[t_sw] = predict(sample, lim, t_sw).ellipsoids[0].center
        return centres[t_sw]

    budget = [ESCAPE_SEARCH_BUDGET]  # shared by every switch time of this schedule

    def plan(t_sw: float, traj: Any) -> Any:
        if search is None:
            return cfg.planner.evade(t_sw, traj, centre(t_sw), sample.velocity_mps)
        return search(t_sw, traj, centre(t_sw), sample.velocity_mps, budget)

    def room(t_sw: float, traj: Any) -> float:
        if room_of is None:
            return 1.0
        # schedule_next asks at the first crossing and at the switch time: often the same.
        hit = rooms.get((t_sw, id(traj)))
        if hit is None or hit[0] is not traj:
            hit = rooms[(t_sw, id(traj))] = (traj, room_of(t_sw, traj, centre(t_sw)))
        return hit[1]

    return plan, room


def _schedule(cfg: GiveWayConfig, sample: StandOnSample, requests: tuple, answer_s: float,
              t: float, traj: Any, prev: Schedule | None = None,
              t_prev: float = -math.inf) -> Schedule:
    """The schedule of ``traj`` from ``sample``; ``prev`` is the schedule in force for the
    same ``traj`` (``None`` after a plan change), ``t_prev`` the time of the previous step.

    If the new data verifies no contingency, ``prev``'s verified one stays in force with its
    ``t_k``: it was checked against a set that is still sound (new data never invalidates
    an old inclusion), whereas an unverified escape guarantees nothing. That includes a
    ``t_k`` passed since the previous step (data arriving in the step that is due to switch:
    the switch is then as late as any, one step at most). The request is still timed from
    the new data (as early as ``T_min`` allows).
    """
    t_last = requests[-1][1] if requests else -math.inf
    # schedule_next leads by 2 tau + latency; express the answer bound in that form.
    tau_eff = max(0.5 * (answer_s - cfg.events.latency_s), 0.0)
    new = schedule_next(sample, cfg.standon_limits, traj, t, tau_eff, t_last,
                        cfg.events, *_contingency_planner(cfg, sample))
    if new.verified or prev is None or not prev.verified or prev.t_event_s <= t_prev:
        return new
    return dataclasses.replace(prev, t_request_s=min(new.t_request_s, prev.t_request_s),
                               margin_bound_s=new.margin_bound_s, kept=True)


def standon_margin_m(cfg: GiveWayConfig, clock_bound_s: float) -> float:
    """Margin of plans against the communicated ``w_S`` [m]: both tracking bounds, the
    proactive margin, and how far ``w_S`` can move within the clock offset's bound (it is
    evaluated at a time known to ``+- clock_bound_s`` only, at most ``v_S,max`` fast)."""
    return (cfg.events.own_error_m + cfg.standon_error_m + cfg.proactive_margin_m
            + cfg.standon_limits.v_max_mps * clock_bound_s)


def _band_ok(cfg: GiveWayConfig, traj: Any, other: Any, t0: float, t1: float,
             e: float) -> bool:
    """``traj`` keeps the band (with the margin ``e`` [m]) against ``other`` on ``[t0, t1]``."""
    from onboard.trajectories.trajectory import distance_extrema

    if other is None or t1 <= t0:
        return True
    d_min, _, d_max, _ = distance_extrema(traj, other, t0, t1, 1e-3)
    # Half the margin as hysteresis: a plan made for the band is not re-planned at once.
    return d_min >= cfg.events.s_min_m + 0.5 * e and d_max <= cfg.events.s_max_m - 0.5 * e


#: Deadline of a return into the band [s after the data that ends an escape]: the escape
#: first matches the band's velocity (~0.5-1.5 s), then closes an excess of several metres
#: relative to it (relay, seed 1: in the band 6.2 s after the data at 32.77 s; a 6-s
#: deadline found no plan). Later entries are not worth the longer time outside the band.
RETURN_ENTER_BY_S = 8.0


def _band_plan(cfg: GiveWayConfig, t: float, traj: Any, mode: str, w_s: Any, lo: float,
               hi: float, h: float) -> Any:
    """A plan that keeps the band ``[lo, hi]`` from ``w_s`` and rejoins ``w_G,d``, or ``None``.

    From an escape, or faster than the nominal cap (on the way back from one), the plan is
    verified against the reactive speed cap. If an escape is in flight and no plan keeps
    the band from ``t`` on (it is outside the band, or too far from the band projection to
    reach a via point within a via step), a return that enters the band by
    ``RETURN_ENTER_BY_S`` is sought (``s_lo`` held throughout, ``s_hi`` from the entry on):
    without it the escape was followed by a drift back (relay: 2337 steps beyond s_max).
    Only after an escape: in every mode, the entry form made study_infeasible worse (9528
    steps beyond s_max instead of 7042: the earlier return on the join met the stand-on's
    stop, further escapes followed, the last cruising away to 36 m).
    """
    fast = float(np.linalg.norm(traj.eval(t, 1))) > cfg.planner.limits.speed_cap_mps(False)
    cand = cfg.planner.keep_separation(t, traj, cfg.desired, w_s, lo, hi, h,
                                       reactive=mode == "reactive" or fast)
    if cand is None and mode == "reactive":
        cand = cfg.planner.keep_separation(t, traj, cfg.desired, w_s, lo, hi, h,
                                           enter_by_s=RETURN_ENTER_BY_S, reactive=True)
    return cand


def _asked(cfg: GiveWayConfig, requests: tuple, armed: tuple
           ) -> tuple[dict[int, float], dict[int, float]]:
    """``reply_to -> t`` for the ``S_S`` we asked for: the earliest its data can be (the
    request's send time, or the scheduled communication time an unasked ``S_S`` is sent
    no earlier than, less the clocks' drift over the delay the stand-on counted and a
    clock step too small for it to see), and when the request behind it left (its clock
    exchange)."""
    lower, sent = dict(requests), dict(requests)
    for reply_to, t_c, t_req in armed:
        lower[reply_to], sent[reply_to] = _scheduled_lower(cfg, t_c, t_req), t_req
    return lower, sent


#: The clock settings of a unit without clock estimation (built once: asked every step).
_DEFAULT_CLOCK = ClockConfig()


def _scheduled_lower(cfg: GiveWayConfig, t_c: float, t_req: float) -> float:
    """The earliest the data of the ``S_S`` scheduled at ``t_c`` by the request sent at
    ``t_req`` can be [s, own clock] (``_asked``)."""
    drift = (cfg.clock or _DEFAULT_CLOCK).drift_max
    return t_c - drift * (t_c - t_req) - cfg.schedule_clock_step_s


def _accept_sample(cfg: GiveWayConfig, current: StandOnSample, asked: dict[int, float],
                   msg: StandOnData, t_rx: float) -> StandOnSample | None:
    if msg.reply_to not in asked:
        return None  # a push or a reply to a forgotten request: no lower time bound
    if asked[msg.reply_to] > t_rx:
        # A scheduled S_S that arrived before its time: the stand-on's clock ran fast, and
        # its data may be older than the schedule says. Used as a push (no lower bound).
        return None
    cand = StandOnSample.clock_free(msg.p_m, msg.v_mps, asked[msg.reply_to], t_rx,
                                    cfg.standon_error_m, 0.0)
    # Reordered replies: keep the sample whose interval starts later (the smaller set).
    return cand if cand.t_lo_s >= current.t_lo_s else None


#: Observed round trips kept for the empirical answer bound.
_RTT_MEMORY = 16
#: Factor on the largest recent round trip in the empirical answer bound (covers jitter
#: between the recent maximum and the next answer; the model bound applies as well).
RTT_BOUND_FACTOR = 1.25


def _answer_bound(cfg: GiveWayConfig, est: Any, rtts: tuple[float, ...]) -> float:
    """Request-to-answer bound of one try [s]: the model's ``2 tau_try + latency`` or, if
    the link was slower lately (delays the model does not know of), the observed round
    trips. An unanswered request is resent after it; the answer is due within
    ``tries(est)`` of them (:func:`onboard.units.delay.resend_plan`)."""
    model = answer_time(cfg.events, _tau(est))
    return max(model, RTT_BOUND_FACTOR * max(rtts)) if rtts else model



def _delay_stale(cfg: GiveWayConfig, est: Any, sample: StandOnSample, limits: MotionLimits,
                 t: float, w_now: Any) -> tuple[float, bool]:
    """The largest distance expected now (the speed ball's far side bounds it, never below
    ``s_min``) and whether D's estimate must be recomputed for it: it left the estimate's
    distance band, or the estimate is ``DELAY_REFRESH_S`` old."""
    d_max = max(speed_ball_max_distance(sample, limits, t, w_now), cfg.events.s_min_m)
    band = getattr(est, "band_m", None)
    return d_max, (band is None or not band[0] <= d_max <= band[1]
                   or t - getattr(est, "t", -math.inf) >= DELAY_REFRESH_S)


def _react_due(cfg: GiveWayConfig, sched: Schedule, sample: StandOnSample, reacted_t: float,
               reacted_on: float, t: float) -> bool:
    """``t_k`` reached without data: once per data, or again after half the contingency's
    verified horizon (a long blackout): this bounds the event rate."""
    return t >= sched.t_event_s and (sample.t_lo_s != reacted_on
                                     or t >= reacted_t + 0.5 * cfg.events.verify_horizon_s)


def _request_due(cfg: GiveWayConfig, t: float, sched: Schedule, requests: tuple,
                 outstanding: bool, tau: float, resend_s: float) -> bool:
    """A request is due: event-based at ``t_c,k``, or periodic; a retry when the answer is
    overdue. Every request keeps the minimum spacing ``T_min``."""
    t_last = requests[-1][1] if requests else -math.inf
    if cfg.ideal:
        return False
    if cfg.request_period_s is not None:
        return t - t_last >= cfg.request_period_s - 1e-9
    if outstanding:
        return t - t_last >= max(resend_s, min_inter_event_time(cfg.events, tau)) - 1e-9
    return t >= sched.t_request_s and t - t_last >= min_inter_event_time(cfg.events, tau)


def _request_sent(cfg: GiveWayConfig, t: float, sched: Schedule, requests: tuple,
                  outstanding: bool, tau: float, resend_s: float, armed: tuple,
                  sample: StandOnSample) -> tuple[bool, bool]:
    """``(sent, lost)``: a request goes out (:func:`_request_due`, unless the scheduled
    ``S_S`` it would duplicate is on its way), and whether that is because the scheduled
    ``S_S`` is overdue (lost)."""
    due = _request_due(cfg, t, sched, requests, outstanding, tau, resend_s)
    nxt = _next_armed(cfg, armed, sample)
    if due and not outstanding and nxt is not None and nxt[1] <= t + 1e-9:
        # The article's flow: the stand-on sends S_S unasked at the scheduled time, which
        # has come: its data is no older than a request's sent now would be. A request
        # only once that S_S is overdue (lost); one for a time still to come, which is too
        # late for this schedule (the request is due), goes out at once.
        due = t >= nxt[1] + resend_s - 1e-9
        return due, due
    return due, False


def _standon_limits_now(cfg: GiveWayConfig, st: GiveWayState) -> MotionLimits:
    """The stand-on's limits ``P_S`` is built for: those it stated, else the briefed ones
    (what ``_standon_motion`` puts into the step's configuration without an ``S_S``)."""
    return cfg.standon_limits if st.standon_limits is None else st.standon_limits


def _quiet_step(cfg: GiveWayConfig, st: GiveWayState, t: float, local: LocalState,
                inbox: Sequence[Any]) -> tuple[GiveWayState, StepOutput] | None:
    """The step when nothing is new but the own tracking error, or ``None`` when the full
    step is needed: an empty inbox, the same margins, D's estimate still valid, ``t_k`` and
    the next request not yet reached. Nearly every step is such a step (the unit is event
    based); the full step would compute the same state from the same predicates
    (``_delay_stale``, ``_react_due``, ``_request_due``), which
    ``tests/test_giveway_quiet.py`` checks step by step on every shipped scenario."""
    sched = st.schedule
    if inbox or sched is None or cfg.ideal or float(local.compute_delay_s) > 0.0:
        return None
    events: list[Event] = []
    track, cfg, margin_changed = _tracking_monitor(cfg, st, t, local, events)
    told = st.standon_told[1]
    sample, est = st.sample, st.delay
    if margin_changed or sample.position_error_m < max(told, cfg.standon_error_m):
        return None
    limits = _standon_limits_now(cfg, st)
    traj = st.trajectory
    if (_delay_stale(cfg, est, sample, limits, t, traj.flat_outputs(t)[0])[1]
            or _react_due(cfg, sched, sample, st.reacted_t_s, st.reacted_on_s, t)
            or _request_sent(cfg, t, sched, st.requests, st.outstanding, _tau(est),
                             _answer_bound(cfg, est, st.rtts_s), st.armed, sample)[0]):
        return None
    p_set = predict(sample, limits, t) if cfg.emit_prediction else None
    return _quiet_state(st, t, track), StepOutput((), traj, False, tuple(events), p_set, est,
                                                  None)


def _quiet_state(st: GiveWayState, t: float, window: tuple) -> GiveWayState:
    """``st`` after quiet steps up to ``t``: the step time, the tracking window and the error
    observed from it (built field by field: ``dataclasses.replace`` costs ~9 us, about half
    of a quiet step)."""
    return GiveWayState(
        trajectory=st.trajectory, mode=st.mode, sample=st.sample, standon_traj=st.standon_traj,
        schedule=st.schedule, seq=st.seq, requests=st.requests, outstanding=st.outstanding,
        delay=st.delay, delay_state=st.delay_state, rtts_s=st.rtts_s,
        reacted_t_s=st.reacted_t_s, reacted_on_s=st.reacted_on_s,
        verified_until_s=st.verified_until_s, push_t_s=st.push_t_s,
        observed_error_m=window[0][1] if window else 0.0, track_window=window,
        standon_told=st.standon_told, t_step_s=t, clock=st.clock,
        last_reply_s=st.last_reply_s, standon_limits=st.standon_limits, armed=st.armed)


def quiet_until(cfg: GiveWayConfig, st: GiveWayState, speed_bound_mps: float) -> float:
    """The time [s, own clock] before which every step after ``st``'s is quiet
    (:func:`_quiet_step` takes it, and it changes nothing but the step time) provided its
    inbox is empty, its measured compute delay 0 and its tracking error within the declared
    ``cfg.events.own_error_m``; ``-inf`` when the next step may not be quiet.

    From the thresholds of :func:`_react_due` and :func:`_request_due`, the estimate's
    ``DELAY_REFRESH_S``, and the distance band: the largest expected distance (the speed
    ball's far side) moves at most at ``v_S,max`` (the ball's growth; its centre is the data)
    plus the own plan's speed, bounded by ``speed_bound_mps``. A shell that knows its
    inputs for a span of steps (the lockstep) takes them at once (:func:`skip_quiet`).
    """
    sched, sample, est = st.schedule, st.sample, st.delay
    band = getattr(est, "band_m", None)
    if (sched is None or cfg.ideal or band is None
            or sample.position_error_m < max(st.standon_told[1], cfg.standon_error_m)):
        return -math.inf
    t = st.t_step_s
    limits = _standon_limits_now(cfg, st)
    d_max, stale = _delay_stale(cfg, est, sample, limits, t, st.trajectory.flat_outputs(t)[0])
    if stale:
        return -math.inf
    until = min(getattr(est, "t", -math.inf) + DELAY_REFRESH_S,
                t + min(d_max - band[0], band[1] - d_max) / (limits.v_max_mps
                                                             + speed_bound_mps + 1e-9))
    react = sched.t_event_s
    if sample.t_lo_s == st.reacted_on_s:
        react = max(react, st.reacted_t_s + 0.5 * cfg.events.verify_horizon_s)
    tau = _tau(est)
    t_last = st.requests[-1][1] if st.requests else -math.inf
    t_min = min_inter_event_time(cfg.events, tau)
    resend_s = _answer_bound(cfg, est, st.rtts_s)
    if cfg.request_period_s is not None:
        request = t_last + cfg.request_period_s - 1e-9
    elif st.outstanding:
        request = t_last + max(resend_s, t_min) - 1e-9
    else:
        request = max(sched.t_request_s, t_last + t_min)
    nxt = None if st.outstanding else _next_armed(cfg, st.armed, sample)
    if nxt is not None and request >= nxt[1] - 1e-9:
        # Due once the scheduled S_S's time has come: held back until it is overdue
        # (_request_sent), for up to an answer bound of steps with nothing to do.
        request = max(request, nxt[1] + resend_s - 1e-9)
    if st.track_window:  # its largest errors leave the window: the margin may fall
        until = min(until, _margin_kept_until(cfg.events.own_error_m, st.track_window))
    return min(until, react, request) - QUIET_MARGIN_S


def _margin_kept_until(declared: float, window: tuple) -> float:
    """The time [s] up to which ``window``'s errors alone keep the margin in force
    (:func:`_track_margin_m`): when the last of its leading errors that round to that
    margin leaves the window (errors decrease along it). A quiet step's error stays below
    the margin, so it cannot raise it, nor lower it before then."""
    margin = _track_margin_m(declared, window)
    k = bisect.bisect_right(window, -margin, key=lambda e: -_track_margin_m(declared, (e,)))
    return window[max(k, 1) - 1][0] + TRACK_WINDOW_S


def quiet_error_bound_m(cfg: GiveWayConfig, st: GiveWayState) -> float:
    """The tracking error a quiet step may measure [m]: the margin in force (the declared
    bound, or the window's largest error rounded up); beyond it the margin changes."""
    return _track_margin_m(cfg.events.own_error_m, st.track_window)


def skip_quiet(cfg: GiveWayConfig, st: GiveWayState, t_s: Sequence[float], p_m: Any,
               p_ref_m: Any) -> GiveWayState:
    """The state after quiet steps (:func:`quiet_until`, errors within
    :func:`quiet_error_bound_m`) at the times ``t_s``, with the estimated positions ``p_m``
    and references ``p_ref_m`` (n, 3) they measured: the step time and the tracking window
    (and the error observed from it), as the quiet steps leave them."""
    return _quiet_state(st, t_s[-1], window_after_quiet_steps(
        st.track_window, t_s, p_m, p_ref_m, cfg.events.own_error_m))


def giveway_step(cfg: GiveWayConfig, st: GiveWayState, t: float, local: LocalState,
                 inbox: Sequence[Any]) -> tuple[GiveWayState, StepOutput]:
    """One step of ``A_G``: receptions, delay update, proactive/return, reactive, requests."""
    quiet = _quiet_step(cfg, st, t, local, inbox)
    return quiet if quiet is not None else full_step(cfg, st, t, local, inbox)


def full_step(cfg: GiveWayConfig, st: GiveWayState, t: float, local: LocalState,
              inbox: Sequence[Any]) -> tuple[GiveWayState, StepOutput]:
    """:func:`giveway_step` without the quiet step's shortcut (what it must equal)."""
    events: list[Event] = []
    track, cfg, margin_changed = _tracking_monitor(cfg, st, t, local, events)
    observed = track[0][1] if track else 0.0
    standon_told, cfg = _standon_bound(cfg, st, t, inbox, events)
    told_limits, cfg = _standon_motion(cfg, st, inbox)
    cfg = _with_compute_delay(cfg, local)
    out: list = []
    traj0 = traj = st.trajectory
    mode, sample, w_s = st.mode, st.sample, st.standon_traj
    outstanding, requests, seq, sched = st.outstanding, st.requests, st.seq, st.schedule
    dstate, est, rtts = st.delay_state, st.delay, st.rtts_s
    clock, last_reply, armed = st.clock, st.last_reply_s, st.armed
    # A new own margin (larger, or back down) re-plans as new data would: the schedule,
    # its contingency and the band plans are checked with it, and the way back to w_G,d
    # is tried again (a hover kept by a stale large margin never ended).
    new_data = margin_changed

    # (2) receptions; the radio's reports of our own attempts refine D
    attempts, steps, msgs = split_inbox(inbox)
    for item in attempts:
        d_est = believed_distance_m(local.p_m, sample, w_s, item.t_s)
        dstate = cfg.delay.observe_attempt(dstate, item.t_s, item.lost, d_est)
    # Our clock stepped: the scheduled times (and the data's lower bounds from them) were
    # counted on the clock before it. Cancelled; the request logic asks when data is next
    # needed.
    armed = schedule_after_clock_steps(armed, steps, t, events)
    push_t, t_min = st.push_t_s, min_inter_event_time(cfg.events, _tau(est))
    asked, sent_at = _asked(cfg, requests, armed) if msgs else ({}, {})
    requested = {q for q, _ in requests} if msgs else set()
    for item in msgs:
        msg = item.msg
        if not isinstance(msg, StandOnData):
            continue
        is_push = msg.reply_to not in asked
        if is_push and t - push_t < t_min - 1e-9:
            # Pushes are unasked: at most one per T_min is acted upon, so that the event
            # rate (section 7) does not depend on the stand-on behaving.
            events.append(Event(t, EventType.RECEPTION, {
                "seq": msg.seq, "reply_to": msg.reply_to, "changed": msg.changed,
                "used_for_set": False, "rate_limited": True}))
            continue
        push_t = t if is_push else push_t
        if not is_push:
            clock, last_reply = _observe_clock(cfg, clock, sent_at[msg.reply_to], msg,
                                               item.t_rx_s, last_reply, events)
        if msg.segments:
            w_s = _own_clock_w_s(cfg, clock, asked, msg, item.t_rx_s, w_s)
        acc = _accept_sample(cfg, sample, asked, msg, item.t_rx_s)
        if acc is not None:
            sample = acc
            outstanding = False
            if msg.reply_to in requested:
                # Request sent to reply received: a round trip on our clock (refines D).
                # Not a scheduled S_S: from its time it took one way and a loop tick, and
                # counted as a round trip it held the answer bound at 25-40 ms while the
                # bench's requests took 40-120 ms (false reactive changes; 0.49 m tracking).
                rtt = item.t_rx_s - acc.t_lo_s
                dstate = cfg.delay.observe_round_trip(dstate, item.t_rx_s, rtt)
                rtts = (rtts + (rtt,))[-_RTT_MEMORY:]
        new_data = True
        events.append(Event(t, EventType.RECEPTION, {
            "seq": msg.seq, "reply_to": msg.reply_to, "changed": msg.changed,
            "used_for_set": acc is not None,
            "t_data_lo_s": sample.t_lo_s, "t_data_hi_s": sample.t_hi_s}))
    if sample.position_error_m < cfg.standon_error_m:
        # Told of a larger stand-on error (a push, too): the set grows from the same data
        # with the larger radius at once (a superset, so still sound), not at the next reply.
        sample = dataclasses.replace(sample, position_error_m=cfg.standon_error_m)
        new_data = True
    if cfg.ideal and local.peer_p_m is not None:
        # Continuous exact knowledge: fresh data whenever the event generator would ask.
        sample = StandOnSample(local.peer_p_m, local.peer_v_mps, t, t, 0.0, 0.0)
        if sched is None or t >= sched.t_request_s or local.peer_trajectory is not w_s:
            w_s = local.peer_trajectory
            new_data = True

    # (5) delay-estimate update from the largest distance expected now (the speed ball's
    # far side bounds it), refreshed on data, on leaving the band, and periodically.
    flat = traj.flat_outputs(t)
    d_max, stale = _delay_stale(cfg, est, sample, cfg.standon_limits, t, flat[0])
    recomputed = False
    if new_data or stale:
        v_rel = float(np.linalg.norm(flat[1] - sample.velocity_mps))
        dstate, est = cfg.delay.estimate(dstate, t, d_max, v_rel)
        recomputed = bool(est.recomputed)
        if recomputed:
            events.append(Event(t, EventType.DELAY_UPDATE, {
                "tau_max_s": float(est.tau_max_s), "distance_m": d_max,
                "reason": getattr(est, "reason", "")}))
    need_schedule = sched is None or new_data or recomputed
    # One try's bound spaces the resends and the hold of new plans; the request leads t_k
    # by all the tries epsilon needs (``est.tries``), so that resends still land before it.
    # The tries in the hold too were tried: on study_loss (30 % bursty loss, learned by D)
    # plans held that long were refused and s_max was lost for 5558 steps against none.
    answer_s = resend_s = _answer_bound(cfg, est, rtts)
    lead_s = tries(est) * resend_s

    fresh = None  # the schedule of the plan in force from this step's data, once computed
    # (3) proactive change / return, only on new data, over the span where w_S is known
    # (beyond its end a trajectory holds its end point, which the stand-on need not do).
    if new_data and w_s is not None and w_s.t1 > t + cfg.events.t_min_s:
        # The clock's bound widens the margins against w_S (computed only where used: the
        # steps without data, nearly all, need no estimate).
        bound_s = _clock_now(cfg, clock, t).bound_s if cfg.clock is not None else 0.0
        e_w_s = standon_margin_m(cfg, bound_s)
        h = min(cfg.proactive_horizon_s, w_s.t1 - t)
        if (sched is not None and sched.boxed_in and t >= st.verified_until_s
                and not _escape_verifies(cfg, sample, t, traj, mode)):
            # Cornered by the last schedule: is the plan in force still, with this data?
            fresh = _schedule(cfg, sample, requests, lead_s, t, traj, sched, st.t_step_s)
        cornered = fresh if fresh is not None and fresh.boxed_in else None
        lo, hi = cfg.events.s_min_m + e_w_s, cfg.events.s_max_m - e_w_s
        returned = False
        if mode != "desired" and _band_ok(cfg, cfg.desired, w_s, t, t + h, e_w_s):
            # Back to w_G,d: within the band by a proactive rejoin; from outside it (after
            # an escape) by a return into the band, else a plain join.
            cand = _band_plan(cfg, t, traj, mode, w_s, lo, hi, h)
            if cand is None:
                cand = cfg.planner.rejoin(t, traj, cfg.desired, reactive=True)
            adopted = _adopt(cfg, sample, requests, answer_s, t, cand, cornered)
            if adopted is not None:
                traj, mode, returned, sched = cand, "desired", True, adopted
                events.append(Event(t, EventType.RETURN, {}))
        # An escape ends on the first data that allows it, whether or not w_G,d is clear:
        # the escape serves s_min only and would otherwise run on, away from the band.
        if not returned and (mode == "reactive" or not _band_ok(cfg, traj, w_s, t, t + h, e_w_s)):
            cause = "end_escape" if mode == "reactive" else "conflict_with_w_S"
            cand = _band_plan(cfg, t, traj, mode, w_s, lo, hi, h)
            adopted = _adopt(cfg, sample, requests, answer_s, t, cand, cornered)
            if adopted is not None:
                traj, mode, sched = cand, "proactive", adopted
                events.append(Event(t, EventType.PROACTIVE, {"cause": cause, "horizon_s": h}))
            elif mode == "reactive":
                # No plan into the band yet (too far or too fast): stop escaping once data
                # says it is safe to, so that the way back stays short.
                cand = cfg.planner.brake(t, traj)
                adopted = _adopt(cfg, sample, requests, answer_s, t, cand, cornered)
                if adopted is not None:
                    traj, mode, sched = cand, "proactive", adopted
                    events.append(Event(t, EventType.PROACTIVE, {"cause": "end_escape"}))
    verified_until = st.verified_until_s
    reacted_t, reacted_on = st.reacted_t_s, st.reacted_on_s
    if traj is not traj0:
        verified_until = -math.inf  # a new plan: its own schedule says how far it is safe
        # Its t_k must be acted on even if the data it came with was reacted on already
        # (a return on a push, whose t_k then passed unheeded). Plans change only on data,
        # so this keeps reactive changes bounded by receptions.
        reacted_on = -math.inf
    elif need_schedule:
        sched = fresh if fresh is not None else _schedule(cfg, sample, requests, lead_s, t,
                                                          traj, sched, st.t_step_s)

    # (4) reactive change: t_k reached without data. Once per data, or again after half
    # the contingency's verified horizon (a long blackout): this bounds the event rate.
    if _react_due(cfg, sched, sample, reacted_t, reacted_on, t):
        reacted_t, reacted_on = t, sample.t_lo_s
        switch, verified_until = _react(cfg, sample, t, traj, mode, sched, verified_until,
                                        events)
        if switch is not None:
            traj, mode = switch, "reactive"
            sched = _schedule(cfg, sample, requests, lead_s, t, traj)

    if sched.boxed_in and (st.schedule is None or not st.schedule.boxed_in):
        # Cornered: the airspace closed escape directions and none left verifies. Said
        # once per episode; the request already leads by the closed share (schedule_next).
        events.append(Event(t, EventType.BOXED_IN, {
            "escape_room": sched.escape_room, "t_event_s": sched.t_event_s,
            "t_request_s": sched.t_request_s, "has_escape": sched.contingency is not None}))

    # (1) requests: event-based at t_c,k, or periodic; retry when the answer is overdue.
    tau = _tau(est)
    due, lost = _request_sent(cfg, t, sched, requests, outstanding, tau, resend_s, armed,
                              sample)
    if due:
        seq += 1
        req_seq = seq
        times = _future_requests(cfg, sched, w_s, traj, t, lead_s, answer_s, tau, rtts)
        # The times already come stay known (their S_S may be on the way); those to come
        # are replaced, as the stand-on replaces them when this request arrives.
        armed = tuple(e for e in armed if t - ARMED_MEMORY_S < e[1] <= t) + tuple(
            (req_seq + j, t_c, t) for j, t_c in enumerate(times, start=1))
        seq += len(times)
        # Its own bound goes with every request: beyond the declared one, the stand-on hears
        # of it at the next request (the event generator asks often enough that no extra
        # message is spent on telling it).
        out.append(Request(sender_id=cfg.agent_id, seq=req_seq, t_send_s=t, schedule_s=times,
                           echo_t_sent_s=last_reply[0], echo_t_rx_s=last_reply[1],
                           tracking_bound_m=max(cfg.events.own_error_m, observed)))
        details = {"seq": req_seq, "retry": outstanding or lost, "t_event_s": sched.t_event_s,
                   "tau_max_s": tau, "answer_s": answer_s, "lead_s": lead_s,
                   "cause": "schedule_lost" if lost else sched.cause}
        if cfg.schedule_entries:
            details["schedule_s"] = list(times)
        events.append(Event(t, EventType.REQUEST, details))
        requests = (requests + ((req_seq, t),))[-_REQUEST_MEMORY:]
        outstanding = True

    new = GiveWayState(trajectory=traj, mode=mode, sample=sample, standon_traj=w_s,
                       schedule=sched, seq=seq, requests=requests, outstanding=outstanding,
                       delay=est, delay_state=dstate, rtts_s=rtts, reacted_t_s=reacted_t,
                       reacted_on_s=reacted_on, verified_until_s=verified_until,
                       push_t_s=push_t, observed_error_m=observed, track_window=track,
                       standon_told=standon_told, t_step_s=t,
                       clock=clock, last_reply_s=last_reply, standon_limits=told_limits,
                       armed=armed)
    p_set = predict(sample, cfg.standon_limits, t) if cfg.emit_prediction else None
    return new, StepOutput(tuple(out), traj, traj is not traj0, tuple(events), p_set, est,
                           _clock_now(cfg, clock, t) if clock is not st.clock else None)


def _next_armed(cfg: GiveWayConfig, armed: tuple, sample: StandOnSample
                ) -> tuple[int, float, float] | None:
    """The first scheduled communication whose data would be newer than the data in hand
    (``None``: none); compared by the lower time bound its data gets."""
    return next((e for e in armed if _scheduled_lower(cfg, e[1], e[2]) > sample.t_lo_s + 1e-9),
                None)


#: Scheduled times kept after a newer request replaced them [s]: an S_S of theirs still in
#: flight (or resent by the radio) is still data from its time, not a push.
ARMED_MEMORY_S = 5.0


#: How much earlier than forecast the scheduled communication times are [s] (relay,
#: kinematic, seed 1: the forecast was 0.3-3 ms later than the schedule the data then gave).
FORECAST_MARGIN_S = 0.02


def _future_requests(cfg: GiveWayConfig, sched: Schedule, w_s: Any, traj: Any, t: float,
                     lead_s: float, answer_s: float, tau_s: float,
                     rtts: tuple[float, ...] = ()) -> tuple[float, ...]:
    """The communication times ``t_c,k+j, j = 1..N`` a request sent at ``t`` schedules
    (the article's flow; ``()`` when ``cfg.schedule_entries`` is 0).

    They are a forecast, never relied upon: each ``S_S`` that arrives is scheduled from
    anew, and a request goes out at once when the next scheduled time is later than that
    schedule's own (or its ``S_S`` is lost). Each is computed as the event generator would
    from the data it expects:

    - the stand-on on the communicated ``w_S`` where it will be when that data leaves,
      half the mean observed round trip after the previous time (the reply to this
      request, then each scheduled ``S_S``). Taken at the previous time itself, the
      forecast ran late by the stand-on's way over the request's delay: with 0.29 s of
      delay the model does not know, every scheduled time came 17 ms after the
      schedule's own, and each cost a request;
    - with the lower time bound that data will get, answered within one answer bound;
    - the request leading the crossing as this schedule's does (``request_lead_s``: the
      contingency's back-off and the tries), never less than ``lead_s``;
    - ``FORECAST_MARGIN_S`` early: the data comes a little later than forecast and its set
      is then a little smaller, so the forecast ran a few ms late;
    - spaced ``T_min`` apart, and no later than the end of ``w_S`` (beyond it a trajectory
      holds its end point, which the stand-on need not do).
    """
    from onboard.units.events import request_crossing

    if not cfg.schedule_entries or w_s is None:
        return ()
    lead = lead_s
    if math.isfinite(sched.request_lead_s):
        lead = max(sched.request_lead_s, lead_s)
    # Spaced as asked-for data can come: T_min = max(t_min_s, tau_max) apart, and one
    # answer bound (a request is answered, or resent, before the next goes out). Closer
    # times pipelined data the give-way's lead asked for at once: on the relay's lossy
    # campaign 2.4 times the S_S of one request per S_S (an S_S every 0.1-0.3 s).
    t_min = max(min_inter_event_time(cfg.events, tau_s), answer_s)
    times: list[float] = []
    t_c = t_lo = t  # the reply to this request, then each scheduled S_S (_scheduled_lower)
    way = 0.5 * sum(rtts) / len(rtts) if rtts else 0.0  # the request's way to the stand-on
    while len(times) < cfg.schedule_entries and w_s.t0 <= t_c <= w_s.t1:
        t_send = min(t_c + way, w_s.t1)
        data = StandOnSample.clock_free(w_s.eval(t_send), w_s.eval(t_send, 1), t_lo,
                                        t_c + answer_s, cfg.standon_error_m, 0.0)
        t_c = max(request_crossing(data, cfg.standon_limits, traj, t_c + answer_s,
                                   cfg.events) - lead - FORECAST_MARGIN_S, t_c + t_min)
        if t_c > w_s.t1:
            break
        times.append(float(t_c))
        t_lo = _scheduled_lower(cfg, t_c, t)
    return tuple(times)


def _clock_now(cfg: GiveWayConfig, clock: ClockState, t: float) -> ClockEstimate:
    return clock_estimate(cfg.clock or _DEFAULT_CLOCK, clock, t)


def _observe_clock(cfg: GiveWayConfig, clock: ClockState, t_req: float, msg: StandOnData,
                   t_rx: float, last_reply: tuple[float, float], events: list[Event]
                   ) -> tuple[ClockState, tuple[float, float]]:
    """The clock state with the exchange of ``msg`` (a reply to the request sent at
    ``t_req``), and the stamps the next request echoes."""
    if math.isnan(msg.t_request_rx_s):
        return clock, (msg.t_send_s, t_rx)
    try:
        new = clock_observe(cfg.clock or _DEFAULT_CLOCK, clock, t_req, msg.t_request_rx_s,
                            msg.t_send_s, t_rx)
    except ValueError as exc:  # stamps no exchange can produce: not used, said once here
        events.append(Event(t_rx, EventType.CLOCK_STEP, {"error": str(exc)}))
        return clock, last_reply
    if new.restarts != clock.restarts:
        events.append(Event(t_rx, EventType.CLOCK_STEP, {"restarts": new.restarts}))
    return new, (msg.t_send_s, t_rx)


def _own_clock_w_s(cfg: GiveWayConfig, clock: ClockState, asked: dict[int, float],
                   msg: StandOnData, t_rx: float, w_s: Any) -> Any:
    """The communicated ``w_S`` moved onto the own clock (``w_s`` kept if it cannot be)."""
    if cfg.clock is None:
        # Common clock assumed: a reply's stamp is put at the middle of [t_req, t_rx].
        off = (0.5 * (asked[msg.reply_to] + t_rx) - msg.t_send_s if msg.reply_to in asked
               else 0.0)
        return shift_trajectory(msg.trajectory(), off)
    est = clock_estimate(cfg.clock, clock, t_rx)
    if not math.isfinite(est.bound_s):
        return w_s  # a push before any exchange: its times mean nothing on our clock yet
    return shift_trajectory(msg.trajectory(), -est.offset_s)


def believed_distance_m(p_own_m: Any, sample: StandOnSample, w_s: Any, t: float) -> float:
    """Where the give-way believes the stand-on is at ``t``, as a distance from ``p_own_m``
    [m]: on the communicated ``w_S`` within its span, else the last sample carried on at its
    velocity. It tags the radio's attempts for the delay estimator (a radio does not know
    the distance), so it needs the distance band's accuracy only (10 m by default)."""
    if w_s is not None and w_s.t0 <= t <= w_s.t1:
        p_s = np.asarray(w_s.eval(t), dtype=float)
    else:
        p_s = sample.position_m + sample.velocity_mps * (t - sample.t_hi_s)
    return float(np.linalg.norm(np.asarray(p_own_m, dtype=float) - p_s))


#: The margin is the windowed maximum rounded up to this [m]: larger, so still covering it,
#: and it changes (and re-plans) once per 5 cm of rise or fall, not every step.
TRACK_MARGIN_STEP_M = 0.05


def _track_margin_m(declared: float, window: tuple) -> float:
    if not window:
        return declared
    steps = math.ceil(window[0][1] / TRACK_MARGIN_STEP_M - 1e-9)
    return max(declared, steps * TRACK_MARGIN_STEP_M)


def _tracking_monitor(cfg: GiveWayConfig, st: GiveWayState, t: float, local: LocalState,
                      events: list[Event]) -> tuple[tuple, GiveWayConfig, bool]:
    """The window of errors beyond the declared bound, the configuration this step runs
    with, and whether its margin changed since the previous step.

    ``e_G`` (``EventConfig.own_error_m``) is a declared bound; the argument of section 6
    needs the true one. While errors beyond it were measured in the last
    ``TRACK_WINDOW_S``, the margins use the largest of them (rounded up to
    ``TRACK_MARGIN_STEP_M``); when the window has no such error left, the declared bound
    again (before, the largest error ever seen stayed the margin for good, and one
    saturated escape could keep the give-way in its hover). ``tracking_bound_exceeded``
    is raised when an excursion starts (the window was empty).
    """
    err = tracking_error_m(local, st.trajectory, t)
    declared = cfg.events.own_error_m
    if err > declared and not in_excursion(st.track_window, t):
        events.append(Event(t, EventType.TRACKING_BOUND_EXCEEDED, {
            "error_m": err, "bound_m": declared}))
    window = excess_window(st.track_window, t, err, declared)
    if not cfg.track_monitor:
        return window, cfg, False
    margin = _track_margin_m(declared, window)
    changed = margin != _track_margin_m(declared, st.track_window)
    if margin == declared:
        return window, cfg, changed
    return window, _with_own_margin(cfg, margin), changed


_LAST_MARGIN_CFG: tuple | None = None  # (cfg, margin, derived) of the last call


def _with_own_margin(cfg: GiveWayConfig, margin_m: float) -> GiveWayConfig:
    """``cfg`` with ``own_error_m = margin_m``: the same object as the last time for the same
    ``cfg`` and margin (a windy run needs it at every step of an excursion, and a replace
    re-validates the whole configuration). Frozen, so sharing it changes nothing."""
    global _LAST_MARGIN_CFG
    last = _LAST_MARGIN_CFG  # one read: another thread may replace it
    if last is not None and last[0] is cfg and last[1] == margin_m:
        return last[2]
    derived = dataclasses.replace(cfg, events=dataclasses.replace(cfg.events,
                                                                  own_error_m=margin_m))
    _LAST_MARGIN_CFG = (cfg, margin_m, derived)
    return derived


def _standon_bound(cfg: GiveWayConfig, st: GiveWayState, t: float, inbox: Sequence[Any],
                   events: list[Event]) -> tuple[tuple[float, float], GiveWayConfig]:
    """The newest stand-on tracking error told (``told_standon_bound_m``), and the
    configuration this step runs with: ``e_S`` is the larger of the declared and the
    observed (issue 12).

    Every ``S_S`` (a rate-limited push as well: the bound is a fact, not an event) states
    the stand-on's current bound and carries its measured state; the set ``P_S`` stays
    centred on the reference (only the reference obeys the limits the set assumes) and its
    radius grows to cover the measured deviation. The margins of every plan, schedule and
    contingency from this step on use it, so the give-way re-plans with the larger margin.
    """
    declared = cfg.standon_error_m
    told = told_standon_bound_m(st.standon_told, declared, t, inbox, events)
    if told[1] <= declared:
        return told, cfg
    return told, dataclasses.replace(cfg, standon_error_m=told[1])


def _standon_motion(cfg: GiveWayConfig, st: GiveWayState, inbox: Sequence[Any]
                    ) -> tuple[MotionLimits | None, GiveWayConfig]:
    """The stand-on's stated motion limits (the newest ``S_S`` stating any), and the
    configuration this step runs with: ``P_S`` is built for the agent type and limits the
    stand-on tells (issue 16: a ground robot's set is planar), the briefed ones until then.
    The stand-on is authenticated and knows its own limits; a push states them too."""
    told = st.standon_limits
    for item in inbox:
        msg = getattr(item, "msg", None)
        if isinstance(msg, StandOnData) and msg.agent_type != AGENT_UNSTATED:
            told = MotionLimits(msg.v_max_mps, msg.a_h_max_mps2, msg.a_z_min_mps2,
                                msg.a_z_max_mps2)
    if told is None or told == cfg.standon_limits:
        return told, cfg
    return told, dataclasses.replace(cfg, standon_limits=told)


def _with_compute_delay(cfg: GiveWayConfig, local: LocalState) -> GiveWayConfig:
    """The configuration with the measured compute delay in the request-answer latency.

    ``latency_s`` counts two control periods (the stand-on answers at its next step, we
    read the answer at ours); a step that takes ``c`` sends the request ``c`` late and acts
    on the answer ``c`` late, so the p99 step time enters twice (threaded guidance on a
    loaded companion finishes steps tens of ms late, issue 12).
    """
    c = float(local.compute_delay_s)
    if not c > 0.0:
        return cfg
    return dataclasses.replace(cfg, events=dataclasses.replace(
        cfg.events, latency_s=cfg.events.latency_s + 2.0 * c))


def _react(cfg: GiveWayConfig, sample: StandOnSample, t: float, traj: Any, mode: str,
           sched: Schedule, verified_until: float, events: list[Event]
           ) -> tuple[Any, float]:
    """At ``t_k``: the trajectory to switch to (``None``: keep ``traj``) and how far the
    flown plan is verified.

    An escape in flight is kept while it verifies against the current set (re-planning it
    from the current state restarted its acceleration on every reply: 22 restarts in 2.6 s
    left it at 1 m/s^2 against 6, issue 12), and replaced only by a contingency that is
    provably better, i.e. verified when it is not; while neither holds, the escape flies on
    inside its verified horizon. Otherwise the verified contingency is taken. Whenever no
    verified plan is in force, a ``no_verified_contingency`` event says so.
    """
    horizon = cfg.events.verify_horizon_s
    if mode == "reactive":
        if _escape_verifies(cfg, sample, t, traj, mode):
            return None, t + horizon
        if sched.verified:
            events.append(Event(t, EventType.REACTIVE, {"verified": True, "cause": sched.cause,
                                                        "replaces_escape": True}))
            return sched.contingency, sched.t_event_s + horizon
        if t < verified_until:
            return None, verified_until
        events.append(Event(t, EventType.NO_VERIFIED_CONTINGENCY, {"mode": mode}))
        return None, verified_until
    if sched.contingency is None:
        events.append(Event(t, EventType.NO_VERIFIED_CONTINGENCY, {"mode": mode}))
        return None, verified_until
    # An unverified escape is still flyable (the planner returns no other) and better than
    # flying on into the set; the event says it is unverified and the summary counts it.
    events.append(Event(t, EventType.REACTIVE, {"verified": sched.verified,
                                                "cause": sched.cause}))
    return sched.contingency, (sched.t_event_s + horizon) if sched.verified else -math.inf


def _escape_verifies(cfg: GiveWayConfig, sample: StandOnSample, t: float, traj: Any,
                     mode: str) -> bool:
    """An escape is in flight and this data verifies it over the whole horizon (``_react``
    would keep it): no plan without a verified contingency may replace it."""
    return mode == "reactive" and check_plan(sample, cfg.standon_limits, traj, t,
                                             t + cfg.events.verify_horizon_s,
                                             cfg.events) is None


def _adopt(cfg: GiveWayConfig, sample: StandOnSample, requests: tuple, answer_s: float,
           t: float, cand: Any, cornered: Schedule | None = None) -> Schedule | None:
    """The schedule of ``cand`` if ``cand`` may be taken, else ``None``.

    A new plan is taken only as a verified pair (method-notes section 6): it is flyable (the
    planner's hull checks, repeated here on everything ahead of ``t`` that the event
    generator looks at), the set cannot reach it before data could be renewed, and a
    contingency leaving it at ``t_k`` (not before data could be renewed) is verified
    against ``P_S`` over the whole verification horizon.
    Otherwise the current plan and its verified contingency stay in force.

    ``cornered``: the schedule of the plan in force from this data, when it has no verified
    contingency either because the airspace closed escape directions (boxed in), and no
    escape in flight verifies. A plan whose schedule is boxed in as well is equally
    degraded, and it is taken on the same conditions but the verified contingency:
    flyable, clear of the set until data could be renewed, its own ``t_k`` not before
    then nor before the plan in force's (the set reaches it no sooner: no worse in the one
    figure a degraded plan has), and an escape (unverified) at that ``t_k`` if the plan in
    force had one. Without it a cornered give-way kept the plan it had (corridor: the
    desired lane into the stand-on's swerve, or an escape 40 m down the corridor).
    """
    from onboard.planning.limits import check_limits

    if cand is None:
        return None
    t_end = min(cand.t1, t + cfg.events.horizon_s + cfg.events.verify_horizon_s)
    if t_end > t and not check_limits(cand, cfg.planner.limits, t, t_end, True).ok:
        return None
    hold = answer_s + min_inter_event_time(cfg.events, 0.5 * answer_s)
    if check_plan(sample, cfg.standon_limits, cand, t, t + hold, cfg.events) is not None:
        return None
    sched = _schedule(cfg, sample, requests, answer_s, t, cand)
    # t_k no earlier than the next data could come: a plan whose contingency is due at once
    # is no better than the escape it would end (one was taken 80 ms before t_k, and the
    # escape that followed restarted from a brake).
    taken = sched.verified or (
        cornered is not None and sched.boxed_in and sched.t_event_s >= cornered.t_event_s
        and (sched.contingency is not None or cornered.contingency is None))
    return sched if taken and sched.t_event_s >= t + hold else None


class GiveWayUnit:
    """``A_G`` (event-based): holds :class:`GiveWayState`, calls :func:`giveway_step`."""

    role = "give_way"

    def __init__(self, cfg: GiveWayConfig, t0: float = 0.0) -> None:
        self.cfg = cfg
        self.state = giveway_init(cfg, t0)
        self._speed_bound: tuple[Any, float] = (None, math.inf)

    def step(self, t: float, local: LocalState, inbox: Sequence[Any]) -> StepOutput:
        self.state, out = giveway_step(self.cfg, self.state, t, local, inbox)
        return out

    def quiet_until(self) -> tuple[float, float]:
        """``(t_s, error_bound_m)``: the steps after the last one and before ``t_s`` (own
        clock) are quiet if their inbox is empty and the tracking error within
        ``error_bound_m`` (:func:`quiet_until`); :meth:`skip_quiet` takes them."""
        traj = self.state.trajectory
        if self._speed_bound[0] is not traj:  # one bound per plan: plans change on events
            self._speed_bound = (traj, traj.max_norm_bound(1))
        return (quiet_until(self.cfg, self.state, self._speed_bound[1]),
                quiet_error_bound_m(self.cfg, self.state))

    def skip_quiet(self, t_s: Sequence[float], p_m: Any, p_ref_m: Any) -> None:
        """The quiet steps at the times ``t_s`` (own clock) taken at once, from what they
        measured: estimated positions ``p_m``, references ``p_ref_m`` (n, 3)."""
        self.state = skip_quiet(self.cfg, self.state, t_s, p_m, p_ref_m)
