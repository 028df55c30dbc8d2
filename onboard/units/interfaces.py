"""Interfaces shared by the control units (thesis Fig. 1.5): the step's input and output,
the planner and delay-estimator protocols, the null and channel-model delay sources.

The units that implement them are in :mod:`onboard.units.standon`,
:mod:`onboard.units.giveway`, :mod:`onboard.units.baselines` and :mod:`onboard.units.formation`.
"""

from __future__ import annotations

import bisect
import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol, TypeVar, runtime_checkable

import numpy as np

from onboard.link.messages import FLOAT32_REL_ERROR, StandOnData
from onboard.units.events import Event, EventType
from onboard.units.prediction import InclusionSet

# ------------------------------------------------------------------- per-step records
# The control units build a new state and a step output every control step, and the shell a
# local state per agent: six records per step at 250 Hz, 15,000 steps a relay, 10,000 relays
# a campaign (issue 14). A frozen dataclass's generated __init__ stores each field through
# object.__setattr__ looked up by name (4.3 us for 24 fields here); fast_init generates one
# that calls each slot's own descriptor (2.3 us). The signature, the defaults, the frozen
# instance and what is built on __init__ (dataclasses.replace, equality, pickling) are the
# dataclass's own.

_Cls = TypeVar("_Cls", bound=type)


def fast_init(cls: _Cls) -> _Cls:
    """Replace the generated ``__init__`` of a frozen slotted dataclass (apply below
    ``@dataclass``). Fields must be plain: positional or with a default value, no
    ``default_factory``, no ``InitVar`` or ``kw_only``, and no ``__post_init__``.

    The generated ``__init__`` stays reachable as ``cls.__dataclass_init__``: the contract
    test builds every record both ways.
    """
    params = getattr(cls, "__dataclass_params__", None)
    if params is None or not params.frozen or "__slots__" not in cls.__dict__:
        raise TypeError(f"{cls.__name__} must be a frozen dataclass with slots=True")
    if hasattr(cls, "__post_init__"):
        raise TypeError(f"{cls.__name__} has __post_init__, which fast_init does not call")
    args, body = [], []
    scope: dict[str, object] = {}
    for f in dataclasses.fields(cls):
        if not f.init or f.kw_only or f.default_factory is not dataclasses.MISSING:
            raise TypeError(f"{cls.__name__}.{f.name}: only plain fields (no init=False, "
                            "kw_only or default_factory)")
        if f.default is dataclasses.MISSING:
            args.append(f.name)
        else:
            scope[f"_d_{f.name}"] = f.default
            args.append(f"{f.name}=_d_{f.name}")
        slot = next(k.__dict__[f.name] for k in cls.__mro__ if f.name in k.__dict__)
        scope[f"_s_{f.name}"] = slot.__set__
        body.append(f"    _s_{f.name}(self, {f.name})")
    source = f"def __init__(self, {', '.join(args)}):\n" + ("\n".join(body) or "    pass")
    exec(source, scope)  # noqa: S102 - generated from the dataclass's own field names
    init = scope["__init__"]
    init.__qualname__ = f"{cls.__qualname__}.__init__"
    init.__doc__ = cls.__init__.__doc__
    cls.__dataclass_init__ = cls.__init__
    cls.__init__ = init
    return cls


# --------------------------------------------------------------------------- interfaces


@fast_init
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
    compute_delay_s : float
        p99 of the agent's measured control-step time [s] (issue 12, item 5): how late a
        step's outputs leave; the give-way's request timing includes it.
    """

    p_m: np.ndarray
    v_mps: np.ndarray
    peer_p_m: np.ndarray | None = None
    peer_v_mps: np.ndarray | None = None
    peer_trajectory: Any = None
    compute_delay_s: float = 0.0


@fast_init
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
    clock : ClockEstimate or None
        The peer's clock offset and bound, when a clock exchange renewed it this step
        (for ``/clock``).
    """

    outbox: tuple
    trajectory: Any
    trajectory_changed: bool
    events: tuple[Event, ...]
    prediction: InclusionSet | None = None
    delay_estimate: Any = None
    clock: Any = None


@dataclass(frozen=True, slots=True)
class ClockStep:
    """A step of this agent's own clock, as the shell knows it: the clock the unit runs on
    moved by ``jump_s`` against the monotonic one at ``t_s`` (the onboard ``RunClock``
    when its offset changes, the lockstep's ``clock_offset`` fault; a Linux process sees
    it as ``CLOCK_REALTIME`` against ``CLOCK_MONOTONIC``). It travels in the unit's inbox
    next to the messages. A loop that is late is not a step: both clocks moved alike.

    Attributes
    ----------
    t_s : float
        Own time after the step [s].
    jump_s : float
        How far the clock moved [s]; positive forward.
    """

    t_s: float
    jump_s: float


def split_inbox(inbox: Sequence[Any]) -> tuple[list, list, Sequence[Any]]:
    """A unit's inbox as ``(attempts, clock_steps, messages)``: the radio's
    :class:`LinkAttempt` reports, the shell's :class:`ClockStep` reports, the received
    messages (the inbox itself when it holds nothing else, the common step)."""
    if not inbox:
        return [], [], inbox
    attempts = [i for i in inbox if isinstance(i, LinkAttempt)]
    steps = [i for i in inbox if isinstance(i, ClockStep)]
    if not attempts and not steps:
        return attempts, steps, inbox
    return attempts, steps, [i for i in inbox if not isinstance(i, (LinkAttempt, ClockStep))]


def schedule_after_clock_steps(armed: tuple, steps: Sequence[ClockStep], t: float,
                               events: list[Event]) -> tuple:
    """The schedule ``armed`` (the article's flow) after this step's ``steps`` of the own
    clock: cancelled with a ``clock_step`` event when there is one. Either agent counts its
    schedule on its clock; a step would send (stand-on) or expect (give-way) a scheduled
    ``S_S`` early, with data older than the give-way's set assumes. Without a schedule the
    give-way asks when its data is next needed, so nothing else is lost."""
    if not steps:
        return armed
    events.append(Event(t, EventType.CLOCK_STEP, {
        "jump_s": float(sum(s.jump_s for s in steps)), "schedule_cancelled": len(armed)}))
    return ()


@dataclass(frozen=True, slots=True)
class LinkAttempt:
    """One transmission attempt of this agent's radio and its outcome, as the radio reports
    it (a Wi-Fi driver's tx status: ACKed or not). It travels in the unit's inbox next to
    the received messages, so the delay estimator learns from every attempt.

    Attributes
    ----------
    t_s : float
        Time of the attempt [s] (own clock).
    lost : bool
        No acknowledgement came back within the ACK timeout.
    delay_s : float or None
        One-way delay of a delivered attempt [s] when the radio knows it (the bench's UDP
        radio: half the round trip); None otherwise.
    """

    t_s: float
    lost: bool
    delay_s: float | None = None


def link_attempts(t_s: float, attempts: int, delivered: bool, spacing_s: float
                  ) -> tuple[LinkAttempt, ...]:
    """The attempts of one packet sent at ``t_s``: all lost but the last, which is lost only
    if the packet was (retries ``spacing_s`` apart)."""
    return tuple(LinkAttempt(t_s + i * spacing_s, i < attempts - 1 or not delivered)
                 for i in range(attempts))


#: Beyond its declared bound, the stand-on pushes again when its error has grown by this
#: share over the bound it last sent, and the give-way says so again (``peer_tracking_bound``):
#: a disturbance that keeps pushing it off is reported while it grows (at most once per
#: ``T_min``), not for every millimetre it adds.
BOUND_GROWTH_PUSH = 0.2


#: Errors beyond an agent's declared tracking bound are remembered this long [s]: the
#: give-way's contingency guarantee (``EventConfig.verify_horizon_s``, 8 s), so that a
#: contingency taken during or because of an excursion is checked with a margin covering it
#: for as long as its guarantee runs; after that much tracking within the declared bound the
#: vehicle is back to the nominal flight its bound was calibrated on (method-notes
#: section 11). Both agents window their errors the same way.
TRACK_WINDOW_S = 8.0


def excess_window(window: tuple, t: float, err_m: float, declared_m: float) -> tuple:
    """The errors beyond ``declared_m`` measured in the last ``TRACK_WINDOW_S`` after one at
    ``t`` of ``err_m``, as ``(t_s, error_m)`` pairs with times increasing and errors
    decreasing (a running maximum: ``window[0][1]`` is the largest).

    Both orders hold by construction, so the pairs kept (within the window's time, above
    ``err_m``) are one slice, found by bisection: a window of a slowly falling error holds
    up to 2,000 pairs, and both units update theirs every step."""
    lo = bisect.bisect_right(window, t - TRACK_WINDOW_S, key=_time_of)
    hi = bisect.bisect_left(window, -err_m, key=_minus_error_of)
    kept = window[lo:max(lo, hi)]
    return kept + ((t, err_m),) if err_m > declared_m else kept


def _time_of(pair: tuple[float, float]) -> float:
    return pair[0]


def _minus_error_of(pair: tuple[float, float]) -> float:
    return -pair[1]


def in_excursion(window: tuple, t: float) -> bool:
    """Whether ``window`` still holds an error beyond the bound measured within
    ``TRACK_WINDOW_S`` of ``t`` (an excursion in progress, or not yet forgotten): its
    newest pair, times increasing."""
    return bool(window) and window[-1][0] > t - TRACK_WINDOW_S


def told_standon_bound_m(told: tuple[float, float], declared_m: float, t: float,
                         inbox: Sequence[Any], events: list) -> tuple[float, float]:
    """``(t_send_s, bound_m)``: the stand-on tracking error told by the newest ``S_S`` so far,
    from ``told`` and the ``S_S`` in ``inbox``: the bound it states (its windowed largest
    error, ``standon_step``), or the distance of its measured position from its reference,
    whichever is larger (issue 12). An older ``S_S`` than one applied (reordered) changes
    nothing. A ``peer_tracking_bound`` event goes into ``events`` when it first passes
    ``declared_m`` and again per growth by ``BOUND_GROWTH_PUSH``.

    Every ``S_S`` counts (a rate-limited push as well: the bound is a fact, not an event).
    The newest, not the largest ever: the stand-on states what its last ``TRACK_WINDOW_S``
    measured, so the bound falls back once an excursion is over (before, one gust kept the
    give-way's set wide for the rest of the mission). Both give-way units (relay and
    formation) use the larger of declared and told as ``e_S``.
    """
    t_told, before = told
    bound = before
    for item in inbox:
        msg = getattr(item, "msg", None)  # a LinkAttempt is the radio's report, no message
        if isinstance(msg, StandOnData) and msg.t_send_s >= t_told:
            deviation = (float(np.linalg.norm(msg.p_meas_m - msg.p_m))
                         if msg.t_meas_s == msg.t_send_s else 0.0)
            # float32 on the wire rounds a declared 0.2 m up by 3 nm: not an exceedance.
            stated = msg.tracking_bound_m * (1.0 - 2.0 * FLOAT32_REL_ERROR)
            t_told, bound = float(msg.t_send_s), max(stated, deviation)
    if bound > declared_m and (before <= declared_m
                               or bound > (1.0 + BOUND_GROWTH_PUSH) * before):
        events.append(Event(t, EventType.PEER_TRACKING_BOUND, {
            "error_m": bound, "bound_m": declared_m}))
    return t_told, bound


def tracking_error_m(local: LocalState, traj: Any, t: float) -> float:
    """Measured tracking error [m]: the estimated position against the plan in force
    (what each agent monitors against its declared bound, issue 12)."""
    # The flat outputs' position: the controller just asked for them at t (memoised).
    return _norm(np.asarray(local.p_m, dtype=float) - traj.flat_outputs(t)[0])


def _norm(d: np.ndarray) -> float:
    return math.sqrt(d.dot(d))  # np.linalg.norm's own sum, without its dispatch


def window_after_quiet_steps(window: tuple, t_s: Sequence[float], p_m: np.ndarray,
                             p_ref_m: np.ndarray, declared_m: float) -> tuple:
    """The excess window (:func:`excess_window`) after steps at the times ``t_s`` whose
    estimated positions ``p_m`` and references ``p_ref_m`` (each (len(t_s), 3)) were what
    :func:`tracking_error_m` measures. Only a step whose error passes ``declared_m`` adds
    to the window (each computed as :func:`tracking_error_m` does); the others only age it,
    which the last step does for all of them."""
    d = p_m - p_ref_m
    near = np.sqrt(np.einsum("ij,ij->i", d, d)) > declared_m * (1.0 - 1e-6)
    for j in np.flatnonzero(near).tolist():
        window = excess_window(window, t_s[j], _norm(d[j]), declared_m)
    return excess_window(window, t_s[-1], 0.0, declared_m)


@runtime_checkable
class ControlUnit(Protocol):
    """A control unit: ``role`` and the pure-by-contract ``step``."""

    role: str

    def step(self, t: float, local: LocalState, inbox: Sequence[Any]) -> StepOutput: ...


class GiveWayPlanner(Protocol):
    """The planning unit T as the give-way uses it (``onboard.planning.planner`` behind it).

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
    """The delay estimator D in pure form (``onboard.units.delay``): state in, state out.

    ``estimate`` returns ``(state, estimate)`` where the estimate has ``tau_max_s`` and
    ``recomputed`` (event type 5); ``observe_round_trip`` and ``observe_attempt`` refine the
    model online.
    """

    def init(self) -> Any: ...

    def estimate(self, state: Any, t: float, d_max_m: float, v_rel_mps: float
                 ) -> tuple[Any, Any]: ...

    def observe_round_trip(self, state: Any, t: float, rtt_s: float) -> Any: ...

    def observe_attempt(self, state: Any, t: float, lost: bool, d_m: float | None) -> Any: ...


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

    def observe_attempt(self, state: Any, t: float, lost: bool, d_m: float | None) -> Any:
        return None


#: A delay estimate (estimator D) is refreshed at least this often [s], and on every
#: reception, attempt report or departure from its distance band: its cost is ~0.1 ms and
#: it changes slowly. The give-way's, the formation's and the stand-on's alike.
DELAY_REFRESH_S = 1.0
#: A span of quiet steps (a unit's ``quiet_until``) ends this long before the first time at
#: which a predicate of the full step could hold [s]: far above the rounding of the steps'
#: time comparisons (1e-9 s), far below a control period.
QUIET_MARGIN_S = 1e-6

@dataclass(frozen=True, slots=True)
class ChannelDelay:
    """The channel-model estimator D of ``onboard.units.delay`` (pure functions on its state)."""

    params: Any
    config: Any = None

    def _cfg(self):
        from onboard.units.delay import EstimatorConfig

        return self.config if self.config is not None else EstimatorConfig()

    def init(self) -> Any:
        from onboard.units.delay import EstimatorState

        return EstimatorState()

    def estimate(self, state: Any, t: float, d_max_m: float, v_rel_mps: float
                 ) -> tuple[Any, Any]:
        from onboard.units.delay import estimate

        return estimate(state, t, d_max_m, v_rel_mps, self.params, self._cfg())

    def observe_round_trip(self, state: Any, t: float, rtt_s: float) -> Any:
        from onboard.units.delay import observe_round_trip

        return observe_round_trip(state, t, rtt_s, self._cfg())

    def observe_attempt(self, state: Any, t: float, lost: bool, d_m: float | None) -> Any:
        from onboard.units.delay import observe_attempt

        return observe_attempt(state, t, lost, self.params, self._cfg(), d_m)


#: Cap [s] on the delay bound used for retry spacing and ``T_min`` when the estimator
#: reports that no finite bound meets epsilon (``tau_max = inf``): requests keep going, and
#: safety rests on the contingency, which does not depend on delivery.
TAU_CAP_S = 1.0


def per_try_tau_s(est: Any) -> float:
    """The delay bound of one try [s] (``tau_try_s``, else ``tau_max_s``), capped at
    :data:`TAU_CAP_S`: what retry spacing and ``T_min`` use. A link that cannot meet
    epsilon in one try is met by resending after ``2 tau_try + latency`` (the estimate's
    ``tries`` says how many resends epsilon needs), not by waiting longer."""
    tau = getattr(est, "tau_try_s", math.nan)
    return min(float(est.tau_max_s) if math.isnan(tau) else float(tau), TAU_CAP_S)


def tries(est: Any) -> int:
    """Tries (sends of a request) within which an answer comes with probability
    ``>= 1 - epsilon`` (``est.tries``; 1 for estimates that do not say)."""
    return int(getattr(est, "tries", 1))


def _tau(est: Any) -> float:
    return per_try_tau_s(est)


def shift_trajectory(traj: Any, offset_s: float) -> Any:
    """``traj`` with every segment moved by ``offset_s`` [s] (sender clock -> own clock)."""
    if offset_s == 0.0:
        return traj
    from onboard.trajectories.bezier import BezierCurve
    from onboard.trajectories.trajectory import Trajectory

    return Trajectory([BezierCurve(s.points, s.t0 + offset_s, s.t1 + offset_s)
                       for s in traj.segments])
