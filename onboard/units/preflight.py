"""Before take-off: the stand-on's start state is confirmed and the clocks are measured.

The give-way was briefed with the stand-on's start state (the scenario). Before take-off
it asks (a :class:`Request` with a sequence number from :data:`PREFLIGHT_SEQ0`), and the
stand-on answers with its *measured* state and its planned trajectory ``w_S`` (its own
copy of the mission). Each exchange is also a clock exchange (:mod:`onboard.units.clock`).
The mission may start only when

* the stand-on's answer agrees with the briefing: its measured position horizontally
  (before take-off it stands below its start point) and its planned start point in 3-D,
  each within ``start_tolerance_m`` -- otherwise the briefing is wrong and the mission
  is refused at once (``start_contradicted``, ``mission_refused``), and
* the stand-on's clock offset is known to within ``clock_bound_max_s`` -- until then the
  gate stays closed, and a mission whose start time comes first is refused. The gate waits
  for ``min_exchanges`` answers while there is time (the bound is half the smallest round
  trip seen, :mod:`onboard.units.clock`, so one slow first answer does not set it), and
* the give-way, retimed by that estimate, has a verified contingency at its first step
  (:func:`giveway_start`): a start the set ``P_S`` of the confirmed start state leaves no
  verified escape from would fly its first escape unverified (the safety campaign: 21 of
  200 tight starts, the start time known to +-0.3 s only), so it is refused
  (``mission_refused``, the give-way is never launched).

:func:`giveway_at_start` then moves the give-way's desired trajectory and briefed sample
onto its own clock by the measured offset (the mission's times are the stand-on's), so
only the bound is left, and the margins carry it (``giveway.standon_margin_m``).

Pure: times, messages and states in, states, messages and events out.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from onboard.link.messages import Request, StandOnData
from onboard.units.clock import (
    ClockConfig,
    ClockEstimate,
    ClockState,
    clock_estimate,
    clock_observe,
)
from onboard.units.events import Event, EventType
from onboard.units.giveway import GiveWayConfig, GiveWayState, giveway_init, start_schedule
from onboard.units.interfaces import shift_trajectory

__all__ = [
    "PREFLIGHT_SEQ0",
    "PreflightConfig",
    "PreflightState",
    "giveway_at_start",
    "giveway_start",
    "is_preflight",
    "preflight_step",
    "preflight_verdict",
    "standon_preflight_reply",
]

#: Pre-flight requests count from here, so no flight request (its unit counts from 1)
#: ever shares a sequence number with one, and a late pre-flight reply is never taken for
#: the answer to a flight request.
PREFLIGHT_SEQ0 = 0xF0000000


def is_preflight(msg: Any) -> bool:
    """A pre-flight request, or the stand-on's answer to one."""
    if isinstance(msg, Request):
        return msg.seq >= PREFLIGHT_SEQ0
    return isinstance(msg, StandOnData) and msg.reply_to >= PREFLIGHT_SEQ0


@dataclass(frozen=True, slots=True)
class PreflightConfig:
    """Settings of the give-way's pre-flight check.

    Attributes
    ----------
    agent_id : int
    briefed_p_m : numpy.ndarray, shape (3,)
        The stand-on's briefed start position [m, ENU].
    clock_bound_max_s : float
        The gate opens only when the offset bound is at most this [s].
    start_tolerance_m : float
        Largest disagreement of the stand-on's answer with the briefing [m].
    request_interval_s : float
        Requests this far apart [s] until the gate opens (lost ones are simply re-asked;
        each answered one narrows the clock bound).
    min_exchanges : int
        Answered exchanges (since the last clock step) the gate waits for while there is
        time (``preflight_verdict(final=False)``); at the deadline fewer do.
    clock : ClockConfig
    """

    agent_id: int
    briefed_p_m: np.ndarray
    clock_bound_max_s: float = 1.0
    start_tolerance_m: float = 1.0
    request_interval_s: float = 0.2
    min_exchanges: int = 5
    clock: ClockConfig = ClockConfig()


@dataclass(frozen=True, slots=True)
class PreflightState:
    """``seq`` last used; ``requests`` ``(seq, t_send)``; ``contradiction``: why the
    stand-on's answer contradicts the briefing (None: no contradiction yet);
    ``confirmed_p_m``: the stand-on's planned start point once an answer agreed."""

    seq: int = PREFLIGHT_SEQ0 - 1
    requests: tuple[tuple[int, float], ...] = ()
    clock: ClockState = ClockState()
    t_request_s: float = -math.inf
    contradiction: str | None = None
    confirmed_p_m: np.ndarray | None = None
    last_reply_s: tuple[float, float] = (math.nan, math.nan)


def _contradiction(cfg: PreflightConfig, msg: StandOnData) -> tuple[str | None, dict]:
    brief = np.asarray(cfg.briefed_p_m, dtype=float)
    d_h = float(np.hypot(*(msg.p_m[:2] - brief[:2])))
    details = {"measured_p_m": msg.p_m.tolist(), "briefed_p_m": brief.tolist(),
               "horizontal_m": d_h, "tolerance_m": cfg.start_tolerance_m}
    if d_h > cfg.start_tolerance_m:
        return (f"the stand-on stands {d_h:.2f} m (horizontally) from its briefed start "
                f"{brief.round(2).tolist()}, more than {cfg.start_tolerance_m:g} m"), details
    if msg.segments:
        plan0 = msg.segments[0].points_m[0]
        d_plan = float(np.linalg.norm(plan0 - brief))
        details.update(planned_start_m=plan0.tolist(), planned_m=d_plan)
        if d_plan > cfg.start_tolerance_m:
            return (f"the stand-on plans to start at {plan0.round(2).tolist()}, {d_plan:.2f} m "
                    f"from its briefed start, more than {cfg.start_tolerance_m:g} m"), details
    return None, details


def preflight_step(cfg: PreflightConfig, st: PreflightState, t: float,
                   inbox: Sequence[Any]) -> tuple[PreflightState, tuple, tuple[Event, ...]]:
    """One pre-flight step of the give-way: answers in, the next request out."""
    events: list[Event] = []
    req = dict(st.requests)
    clock, contradiction, confirmed, last = (st.clock, st.contradiction, st.confirmed_p_m,
                                             st.last_reply_s)
    for item in inbox:
        msg = item.msg
        if not (isinstance(msg, StandOnData) and msg.reply_to in req):
            continue
        try:
            clock = clock_observe(cfg.clock, clock, req[msg.reply_to], msg.t_request_rx_s,
                                  msg.t_send_s, item.t_rx_s)
            last = (msg.t_send_s, item.t_rx_s)
        except ValueError as exc:
            events.append(Event(t, EventType.CLOCK_STEP, {"error": str(exc)}))
        if contradiction is not None or confirmed is not None:
            continue
        why, details = _contradiction(cfg, msg)
        if why is not None:
            contradiction = why
            events.append(Event(t, EventType.START_CONTRADICTED, {"reason": why, **details}))
        else:
            confirmed = (msg.segments[0].points_m[0] if msg.segments
                         else np.asarray(cfg.briefed_p_m, dtype=float))
            events.append(Event(t, EventType.START_CONFIRMED, details))
    seq, requests, t_req = st.seq, st.requests, st.t_request_s
    out: tuple = ()
    if contradiction is None and t - t_req >= cfg.request_interval_s - 1e-9:
        seq += 1
        out = (Request(cfg.agent_id, seq, t, echo_t_sent_s=last[0], echo_t_rx_s=last[1]),)
        requests, t_req = (requests + ((seq, t),))[-32:], t
    return (PreflightState(seq, requests, clock, t_req, contradiction, confirmed, last),
            out, tuple(events))


def preflight_verdict(cfg: PreflightConfig, st: PreflightState, t: float, final: bool = True
                      ) -> tuple[bool, str | None, ClockEstimate]:
    """``(ready, why_not, clock)``: the mission may start; else the reason, in words.

    ``final``: no time is left to ask on (the mission is due); before that, the gate also
    waits for ``cfg.min_exchanges`` answered exchanges, each a chance of a shorter round
    trip and so of a smaller bound."""
    est = clock_estimate(cfg.clock, st.clock, t)
    if st.contradiction is not None:
        return False, st.contradiction, est
    if st.confirmed_p_m is None:
        return False, "the stand-on has not confirmed its start state (no answer yet)", est
    if not est.bound_s <= cfg.clock_bound_max_s:
        return False, (f"the stand-on's clock offset is known to +-{est.bound_s:.3f} s only, "
                       f"the limit is {cfg.clock_bound_max_s:g} s "
                       f"(preflight.clock_bound_max_s)"), est
    if not final and est.samples < cfg.min_exchanges:
        return False, (f"{est.samples} of {cfg.min_exchanges} clock exchanges answered "
                       f"(the offset bound is +-{est.bound_s:.3f} s so far)"), est
    return True, None, est


def giveway_at_start(cfg: GiveWayConfig, pre: PreflightConfig, st: PreflightState, t: float
                     ) -> tuple[GiveWayConfig, GiveWayState]:
    """The give-way's configuration and state for its first step at ``t`` [s, own clock].

    The mission's times (``w_G,d``, the briefed sample) are the stand-on's: they move by
    ``-offset``; the briefed sample's time widens by the bound and its position error by
    the confirmed start's distance from the briefing. A sample instant after ``t`` (the
    stand-on's clock is behind) becomes ``t``: a relay starts at rest at its first
    waypoint (the scenario loader checks it), where the stand-on waits until its own
    start. The clock window carries on."""
    est = clock_estimate(pre.clock, st.clock, t)
    off, b = -est.offset_s, est.bound_s
    s0 = cfg.initial_sample
    gap = float(np.linalg.norm(np.asarray(st.confirmed_p_m) - np.asarray(pre.briefed_p_m)))
    sample = dataclasses.replace(s0, t_lo_s=min(s0.t_lo_s + off - b, t),
                                 t_hi_s=min(s0.t_hi_s + off + b, t),
                                 position_error_m=s0.position_error_m + gap)
    new = dataclasses.replace(cfg, desired=shift_trajectory(cfg.desired, off),
                              initial_sample=sample)
    state = dataclasses.replace(giveway_init(new, t), clock=st.clock,
                                last_reply_s=st.last_reply_s)
    return new, state


def giveway_start(pre: PreflightConfig, st: PreflightState, cfg: GiveWayConfig,
                  state: GiveWayState, t: float
                  ) -> tuple[str | None, tuple[GiveWayConfig, GiveWayState]]:
    """The start gate's last item: the give-way unit for its first step at ``t`` [s, own
    clock] (retimed by :func:`giveway_at_start` when it estimates the clock), and why it
    may not start (``None``: it may).

    It may not when the schedule of that first step has no verified contingency in open
    space: with no data before it, the unit would take an unverified escape at once (a
    start too tight for the set ``P_S`` of the confirmed start state, whose time the clock
    bound widens). A boxed-in start (``Schedule.boxed_in``) is let through.
    Refusing is safe; flying on an unverified escape is what the argument of
    method-notes section 6 excludes."""
    if cfg.clock is not None:
        cfg, state = giveway_at_start(cfg, pre, st, t)
    sched = start_schedule(cfg, state, t)
    if sched.verified or sched.boxed_in:
        # Boxed in (obstacles or the flight volume closed escape directions): the
        # airspace's own degraded mode (method-notes section 14), which no refusal here
        # can mend; corridor and relay_obstacles start so and fly on it (known, section 11).
        return None, (cfg, state)
    b = clock_estimate(pre.clock, st.clock, t).bound_s if cfg.clock is not None else 0.0
    return (f"no verified contingency for the give-way at its start (t = {t:g} s): no escape "
            f"keeps s_min from the stand-on's confirmed start state, its time known to "
            f"+-{b:.3f} s (clock offset bound)"), (cfg, state)


def standon_preflight_reply(agent_id: int, seq: int, t: float, p_m: Any, v_mps: Any,
                            desired: Any, request: Any, max_segments: int = 8) -> StandOnData:
    """The stand-on's answer to a pre-flight request: its measured state (not its
    reference) and the start of its planned ``w_S``, with the clock stamps."""
    segs = StandOnData.segments_from(desired)[:max_segments] if hasattr(
        desired, "segments") else ()
    return StandOnData(agent_id, seq, t, p_m, v_mps, np.zeros(3), segs,
                       reply_to=request.msg.seq, t_request_rx_s=request.t_rx_s)
