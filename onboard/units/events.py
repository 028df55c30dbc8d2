"""Event generator E of the give-way agent (thesis Problem 1.3, method.md section 4).

Events (the ``/events`` topic's ``type``):

1. ``request``: send ``R_G`` at ``t_c,k = t_k - tau_rt`` with ``tau_rt = 2 tau_max +
   latency`` the request-answer bound (``tau_max`` bounds each direction); retry when no
   answer came within ``tau_rt`` (method.md: ``2 tau_max``);
2. ``reception``: new ``S_S`` arrived; the set ``P_S`` restarts small;
3. ``proactive_change``: the communicated ``w_S`` conflicts with ``w_G`` in the future;
4. ``reactive_change``: ``t_k`` came without data; switch to the verified contingency;
5. ``delay_update``: the distance left the band of the current channel statistics;

plus ``return`` (back to ``w_G,d``), and on the stand-on ``desired_change`` (its desired
trajectory changed and it replanned) or ``desired_change_refused`` (a change it could not
join within its limits: it keeps its trajectory).

**Scheduling** (:func:`schedule_next`). From the last data, ``t_k`` is the latest time at
which (a) the give-way's planned ``w_G`` keeps ``dist_min(w_G, P_S) > s_min + e_G +
delta`` up to ``t_k``, and (b) a *contingency* trajectory that leaves ``w_G`` at ``t_k``
(an evasive manoeuvre at up to ``1.5 v_max``) is **verified** against the very same set over
a horizon. If no data arrives by ``t_k``, the give-way switches to that contingency; since
the set only assumes the stand-on's limits, the contingency keeps ``s >= s_min`` for every
stand-on motion the set allows. ``t_k`` also moves earlier when ``P_S`` reaches beyond
``s_max - e_G - delta`` (no fallback exists for the upper bound: it may be breached when both
cannot hold, and ``s_min`` has priority), except when even the nearest position of ``P_S`` is
already beyond it: then the plan itself breaches ``s_max`` and no data can help.

**Minimum inter-event time** (:func:`min_inter_event_time`): requests are spaced at least
``T_min = max(t_min_s, tau_max)`` apart (time regularisation). Receptions answer requests,
and proactive/return/reactive changes only follow receptions or ``t_k`` (at most one per
request), so every event type is bounded by a constant number per ``T_min``: no Zeno
behaviour. The margin-based lower bound of the time between a reception and the next event,
``(m_0) / (v_G + v_S)``, is reported by :func:`margin_time_bound`.

Pure functions: time, data and planners are passed in.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from onboard.units.prediction import (
    GridPath,
    MotionLimits,
    StandOnSample,
    first_crossing,
    predict,
)


class EventType(enum.StrEnum):
    """Event types as written to the ``/events`` topic (docs/run-folder.md)."""

    REQUEST = "request"
    RECEPTION = "reception"
    PROACTIVE = "proactive_change"
    REACTIVE = "reactive_change"
    DELAY_UPDATE = "delay_update"
    RETURN = "return"
    #: The stand-on's own desired trajectory changed and it replanned (its only event).
    DESIRED_CHANGE = "desired_change"
    #: A change of the stand-on's desired trajectory it could not join within its limits:
    #: it keeps its current trajectory (scenario loading refuses such a change up front).
    DESIRED_CHANGE_REFUSED = "desired_change_refused"
    #: ``t_k`` came and no verified contingency was in force (issue 12): the separation
    #: guarantee does not hold from here and the aircraft says so (counted in summary.json
    #: as ``unverified_contingencies`` with reactive changes onto unverified escapes).
    NO_VERIFIED_CONTINGENCY = "no_verified_contingency"
    #: The agent's measured tracking error exceeds its declared bound (issue 12): the
    #: give-way's margins use the observed error from then on.
    TRACKING_BOUND_EXCEEDED = "tracking_bound_exceeded"
    #: The give-way was told (``S_S``) of a stand-on tracking error above the declared
    #: ``e_S``, or of a larger one than before: its margins use the larger from then on.
    PEER_TRACKING_BOUND = "peer_tracking_bound"
    #: A clock exchange contradicted the window of earlier ones (a clock stepped or drifted
    #: beyond the allowance: the estimate restarts), or its stamps were impossible.
    CLOCK_STEP = "clock_step"
    #: Before take-off: the stand-on's answer agrees with the briefed start state.
    START_CONFIRMED = "start_confirmed"
    #: Before take-off: the stand-on's answer contradicts the briefed start state.
    START_CONTRADICTED = "start_contradicted"
    #: The mission does not start (start state contradicted or unconfirmed, or the clock
    #: offset's bound above the limit when the mission was due): ``reason`` says which.
    MISSION_REFUSED = "mission_refused"
    #: No escape verifies and the airspace (obstacles, flight volume) has closed some
    #: escape directions (issue 19): the give-way is cornered. Its requests lead by the
    #: closed share; if ``t_k`` still comes without data, ``no_verified_contingency``
    #: follows and it keeps its plan, which is clear of the airspace, never a wall.
    BOXED_IN = "boxed_in"


@dataclass(frozen=True, slots=True)
class Event:
    """One event: time [s, own clock], type and JSON-able details."""

    t_s: float
    type: EventType
    details: Mapping[str, Any] = field(default_factory=dict)


class PathLike(Protocol):
    """A trajectory: ``eval(t, order)`` -> ``(3,)`` [m, m/s, ...] in ENU."""

    def eval(self, t, order: int = 0): ...


@dataclass(frozen=True, slots=True)
class EventConfig:
    """Thresholds and search parameters of the event generator.

    Attributes
    ----------
    s_min_m, s_max_m : float
        Separation band (1.1)-(1.2) [m].
    own_error_m : float
        ``e_G``: bound on the give-way's own deviation from ``w_G`` (tracking plus
        estimation) [m].
    delta_m : float
        ``delta``: extra margin for requests on top of the contingency check [m].
    v_own_max_mps : float
        Bound on the give-way's reference speed on any plan (reactive: ``1.5 v_max``)
        [m/s]; used for the between-samples slack of the sound window checks.
    horizon_s : float
        Look-ahead for ``t_k`` [s]; without a crossing ``t_k = t + horizon_s``.
    verify_horizon_s : float
        Horizon over which a contingency is verified [s].
    scan_dt_s, scan_dt_max_s : float
        Smallest and largest window of the sound crossing search [s].
    backoff_s : float
        Step by which ``t_k`` moves earlier while no contingency verifies [s].
    t_min_s : float
        Floor of the minimum inter-event time (with ``tau_max``) [s].
    latency_s : float
        Processing latency of one request-answer exchange on top of the two transmissions
        [s]: the stand-on answers at its next control step and the answer is read at ours
        (two control periods), so the answer to a request sent at ``t`` arrives by
        ``t + 2 tau_max + latency_s`` with probability ``>= 1 - epsilon``.
    """

    s_min_m: float
    s_max_m: float
    own_error_m: float
    v_own_max_mps: float
    delta_m: float = 0.2
    horizon_s: float = 10.0
    verify_horizon_s: float = 8.0
    scan_dt_s: float = 0.04
    scan_dt_max_s: float = 0.5
    backoff_s: float = 0.2
    t_min_s: float = 0.1
    latency_s: float = 0.01

    def __post_init__(self) -> None:
        if not (0.0 < self.s_min_m < self.s_max_m):
            raise ValueError(f"EventConfig needs 0 < s_min_m < s_max_m, got {self.s_min_m}, "
                             f"{self.s_max_m}")
        for name in ("own_error_m", "delta_m", "latency_s"):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"EventConfig.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("v_own_max_mps", "horizon_s", "verify_horizon_s", "scan_dt_s",
                     "scan_dt_max_s", "backoff_s", "t_min_s"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"EventConfig.{name} must be > 0, got {getattr(self, name)}")

    @property
    def safe_lower_m(self) -> float:
        """``s_min + e_G``: a reference this far from ``P_S`` keeps the true ``s >= s_min``."""
        return self.s_min_m + self.own_error_m

    @property
    def request_lower_m(self) -> float:
        """``s_min + e_G + delta``: the threshold that defines ``t_k`` on the lower side."""
        return self.safe_lower_m + self.delta_m

    @property
    def request_upper_m(self) -> float:
        """``s_max - e_G - delta``: the threshold that defines ``t_k`` on the upper side."""
        return self.s_max_m - self.own_error_m - self.delta_m


def answer_time(cfg: EventConfig, tau_max_s: float) -> float:
    """Bound [s] on request-to-answer time: ``2 tau_max + latency`` (both directions)."""
    return 2.0 * float(tau_max_s) + cfg.latency_s


def min_inter_event_time(cfg: EventConfig, tau_max_s: float) -> float:
    """``T_min = max(t_min_s, tau_max)`` [s]: enforced spacing of requests.

    A request answered within ``tau_max`` is resolved before the next may be sent; with the
    other event types tied to requests and receptions, event counts per ``T_min`` are
    bounded (no Zeno behaviour).
    """
    return max(cfg.t_min_s, float(tau_max_s))


def margin_time_bound(margin_m: float, v_own_mps: float, v_other_mps: float) -> float:
    """Least time [s] for a margin ``m_0`` to close at speeds ``v_G + v_S``: ``m_0/(v_G+v_S)``."""
    rate = v_own_mps + v_other_mps
    return math.inf if rate <= 0 else max(margin_m, 0.0) / rate


#: Grid step [s] of the sampled path used by the crossing searches.
PATH_GRID_S = 0.02


def _path_fn(traj: PathLike, v_bound: float, t0: float, t1: float) -> GridPath:
    """``path(t) -> (p, v_bound, err)`` read from a grid evaluated in one vectorised call.

    The nearest grid point is at most ``PATH_GRID_S / 2`` away in time, so at most
    ``v_bound * PATH_GRID_S / 2`` away in space: returned as ``err`` and added to the sound
    slack (the searches stay sound). One batched evaluation replaces hundreds of scalar ones.
    """
    n = max(int(math.ceil((t1 - t0) / PATH_GRID_S)), 1)
    grid = traj.eval(t0 + PATH_GRID_S * np.arange(n + 1))
    return GridPath(traj, grid, t0, t1, PATH_GRID_S, v_bound)


def check_plan(sample: StandOnSample, limits: MotionLimits, traj: PathLike, t0: float,
               t1: float, cfg: EventConfig) -> float | None:
    """First time on ``[t0, t1]`` where ``traj`` may come within ``s_min + e_G`` of ``P_S``.

    ``None`` means the plan is verified: the true separation stays ``>= s_min`` on the
    interval for every stand-on motion within ``limits`` (sound window bounds).
    """
    return first_crossing(sample, limits, _path_fn(traj, cfg.v_own_max_mps, t0, t1), t0, t1,
                          cfg.scan_dt_s, cfg.safe_lower_m, math.inf, cfg.scan_dt_max_s)


@dataclass(frozen=True, slots=True)
class Schedule:
    """The next communication and event times and the verified contingency.

    Attributes
    ----------
    t_event_s : float
        ``t_k``: if no new data has arrived by then, switch to ``contingency``.
    t_request_s : float
        ``t_c,k = t_k - (2 tau_max + latency)``: the answer arrives by ``t_k`` (not
        earlier than now, not before ``T_min`` after the previous request).
    cause : str
        ``"s_min"``, ``"s_max"`` or ``"horizon"``: which bound defined ``t_k``.
    contingency : object or None
        Trajectory leaving ``w_G`` at ``t_k`` (the reactive plan), or None if the planner
        found none.
    verified : bool
        True if ``contingency`` passed :func:`check_plan` over ``verify_horizon_s``.
    margin_bound_s : float
        :func:`margin_time_bound` at the time of scheduling (for the MIET report).
    kept : bool
        True if new data verified no contingency and the previous schedule's verified one
        (and its ``t_k``) stays in force: the set it was checked against is still sound.
    escape_room : float
        Share of the escape directions the airspace leaves room in at ``t_k`` (1: open
        space); the request leads by ``(2 - escape_room)`` answer bounds.
    request_lead_s : float
        How far the request time, before it is held to ``now`` and ``T_min``, leads the
        first crossing of a request threshold that ``t_k`` was searched back from (the
        contingency's back-off, and the lead of the tries): what the article's flow
        applies to its forecast communication times. NaN when not computed.
    """

    t_event_s: float
    t_request_s: float
    cause: str
    contingency: Any
    verified: bool
    margin_bound_s: float
    kept: bool = False
    escape_room: float = 1.0
    request_lead_s: float = math.nan

    @property
    def boxed_in(self) -> bool:
        """No verified escape, and the airspace has closed some directions."""
        return not self.verified and self.escape_room < 1.0


ContingencyPlanner = Callable[[float, Any], Any]
"""``plan(t_switch, w_G)``: a trajectory leaving ``w_G`` at ``t_switch``, ``None``, or an
iterable of such trajectories, preferred first (the escape search in a bounded airspace)."""

EscapeRoom = Callable[[float, Any], float]
"""``room(t_switch, w_G)``: share in [0, 1] of escape directions the airspace leaves open."""


def _options(found: Any) -> Iterable[Any]:
    if found is None:
        return ()
    return found if isinstance(found, Iterator | list | tuple) else (found,)


def _crossings(sample: StandOnSample, limits: MotionLimits, traj: PathLike, t0: float,
               t1: float, cfg: EventConfig) -> tuple[float | None, float | None]:
    """First times on ``[t0, t1]`` at which ``P_S`` may come within the request threshold
    of ``traj`` (lower side) and reach beyond it (upper side); ``None``: not on it."""
    path = _path_fn(traj, cfg.v_own_max_mps, t0, t1)
    return (first_crossing(sample, limits, path, t0, t1, cfg.scan_dt_s, cfg.request_lower_m,
                           math.inf, cfg.scan_dt_max_s),
            first_crossing(sample, limits, path, t0, t1, cfg.scan_dt_s, -math.inf,
                           cfg.request_upper_m, cfg.scan_dt_max_s))


def request_crossing(sample: StandOnSample, limits: MotionLimits, traj: PathLike, t0: float,
                     cfg: EventConfig) -> float:
    """The first time after ``t0`` at which ``P_S`` from ``sample`` reaches either request
    threshold of ``traj`` (``t0 + horizon_s`` if none does): what the next communication
    time is counted back from, without the contingency search (the article's schedule
    of future communication times, ``onboard.units.giveway``)."""
    t_lo, t_hi = _crossings(sample, limits, traj, t0, t0 + cfg.horizon_s, cfg)
    return min(t for t in (t_lo, t_hi, t0 + cfg.horizon_s) if t is not None)


def schedule_next(sample: StandOnSample, limits: MotionLimits, traj: PathLike, t_now: float,
                  tau_max_s: float, t_last_request_s: float, cfg: EventConfig,
                  plan_contingency: ContingencyPlanner,
                  escape_room: EscapeRoom | None = None) -> Schedule:
    """Compute ``t_k``, ``t_c,k`` and the verified contingency from the current data.

    Parameters
    ----------
    sample, limits
        Last stand-on data and its limits (the set ``P_S``).
    traj
        The give-way's current plan ``w_G``.
    t_now : float
        Current time [s].
    tau_max_s : float
        Current delay bound ``tau_max`` [s] (estimator D).
    t_last_request_s : float
        Send time of the last request [s] (``-inf`` if none), for ``T_min``.
    cfg : EventConfig
    plan_contingency : callable
        ``plan(t_switch, traj)``: the evasive plan from ``traj``'s state at ``t_switch``
        (``None``, one trajectory, or several preferred first: the first verified is taken).
    escape_room : callable or None
        ``room(t_switch, traj)`` in [0, 1]; a cornered give-way (room < 1) requests
        ``(1 - room)`` answer bounds earlier, so that one more request fits before ``t_k``
        when few escapes remain. ``None``: open space.
    """
    t_end = t_now + cfg.horizon_s
    t_lo, t_hi = _crossings(sample, limits, traj, t_now, t_end, cfg)
    s_now = predict(sample, limits, t_now)
    w_now = np.asarray(traj.eval(t_now), dtype=float)
    margin = min(s_now.min_distance(w_now) - cfg.request_lower_m,
                 cfg.request_upper_m - s_now.max_distance(w_now))
    bound = margin_time_bound(margin, cfg.v_own_max_mps, limits.v_max_mps)
    if t_hi is not None and s_now.min_distance(w_now) > cfg.request_upper_m:
        # Even the nearest position the set allows is beyond s_max now: the plan itself
        # breaches it, and no data can change that (only a new plan can). Requests driven by
        # s_max would then come every T_min for nothing.
        t_hi = None

    # Latest switch time with a verified contingency, searching back from the crossing.
    t_first = t_end if t_lo is None else t_lo

    tried: dict[float, tuple[Any, bool]] = {}  # each switch time planned once

    def attempt(t_sw: float) -> tuple[Any, bool]:
        """The escape leaving at ``t_sw``: the first that verifies, else the preferred."""
        if t_sw not in tried:
            preferred, ok = None, False
            for i, cand in enumerate(_options(plan_contingency(t_sw, traj))):
                if i == 0:
                    preferred = cand  # the preferred escape, should none verify
                if check_plan(sample, limits, cand, t_sw, t_sw + cfg.verify_horizon_s,
                              cfg) is None:
                    preferred, ok = cand, True
                    break
            tried[t_sw] = (preferred, ok)
        return tried[t_sw]

    t_sw = t_first
    contingency, verified = attempt(t_sw)
    cornered = escape_room is not None and float(escape_room(t_first, traj)) < 1.0
    degraded = False
    if not verified and cornered and t_sw > t_now:
        # Cornered (the airspace closed directions): try leaving now before backing off
        # step by step. A later switch meets a larger set grown from the same data, so
        # where leaving now does not verify, leaving later rarely does (corridor: 50 switch
        # times of 15-24 escapes each, every step, and none verified). The search stops
        # there, and the plan in force is flown on until it is itself due (t_k at its own
        # crossing), with the preferred escape, unverified, should no data come by then:
        # escaping at once, unverified, bought a few metres along the wall and ran the
        # give-way 40 m down the corridor, beyond s_max for good.
        degraded = not attempt(t_now)[1]
        if not degraded:
            # Leaving now verifies: bisect between now and the crossing for the latest
            # switch that does (to backoff_s), assuming as above that verification is lost
            # once with the switch time; ~6 attempts instead of the back-off's up to 50.
            lo, hi = t_now, t_sw
            while hi - lo > cfg.backoff_s:
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if attempt(mid)[1] else (lo, mid)
            t_sw = lo
            contingency, verified = attempt(lo)
    while not (verified or degraded or t_sw <= t_now):
        t_sw = max(t_sw - cfg.backoff_s, t_now)
        contingency, verified = attempt(t_sw)
    cause = "horizon" if t_lo is None else "s_min"
    t_event = t_sw
    if t_hi is not None and t_hi < t_event:
        # The upper bound only moves the request earlier; the switch stays at t_sw because
        # the contingency (moving away) would not help s_max anyway.
        cause = "s_max"
    t_comm = min(t_event, t_hi) if t_hi is not None else t_event
    t_min = min_inter_event_time(cfg, tau_max_s)
    room = 1.0 if escape_room is None else float(escape_room(t_sw, traj))
    lead = (2.0 - room) * answer_time(cfg, tau_max_s)
    t_req = max(t_comm - lead, t_now, t_last_request_s + t_min)
    t_cross = t_first if t_hi is None else min(t_first, t_hi)
    return Schedule(t_event_s=t_event, t_request_s=t_req, cause=cause, contingency=contingency,
                    verified=verified, margin_bound_s=bound, escape_room=room,
                    request_lead_s=t_cross - (t_comm - lead))
