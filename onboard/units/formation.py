"""The give-way on a circle (formation scenario, thesis (1.3)-(1.7), method-notes section 9):
phase-interval event times, phase correction by speed change, height change.

:mod:`onboard.units.build` builds it from a scenario.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from onboard.link.messages import Request, StandOnData
from onboard.units.events import Event, EventType
from onboard.units.giveway import (
    _REQUEST_MEMORY,
    _RTT_MEMORY,
    RTT_BOUND_FACTOR,
)
from onboard.units.interfaces import (
    DELAY_REFRESH_S,
    FixedDelay,
    LinkAttempt,
    LocalState,
    StepOutput,
    _tau,
    told_standon_bound_m,
)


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
    limits : onboard.planning.limits.Limits
        The give-way's planning limits.
    omega_min_radps, omega_max_radps : float
        The give-way's angular-rate range (signed by the direction).
    standon_error_m : float
        Stand-on tracking error bound (phase error ``e / r``, height error ``e``).
    latency_s, t_min_s : float
        As in :class:`onboard.units.events.EventConfig`.
    margin_deg : float
        Requests aim to keep the phase interval this far inside the band.
    phase_gain_per_s : float
        Phase correction rate: ``omega = omega_S + gain * phase error``.
    horizon_s : float
        Look-ahead of the phase-interval search [s].
    delay : DelaySource
        The delay estimator D (``onboard.units.interfaces.ChannelDelay``), as the relay's
        give-way uses it: the answer bound is ``2 tau_max + latency``.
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
    delay: Any = FixedDelay(0.005)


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
    delay_state: Any = None
    delay: Any = None  # last delay estimate (``tau_max_s``); None before the first step
    #: ``(t_send_s, bound_m)`` of the newest stand-on tracking bound told (issue 12).
    standon_told: tuple[float, float] = (-math.inf, 0.0)

    @property
    def standon_observed_m(self) -> float:
        """The stand-on tracking error the newest ``S_S`` told [m]."""
        return self.standon_told[1]


def circle_sample(cfg: FormationConfig, p: np.ndarray, v: np.ndarray, t_lo: float,
                  t_hi: float) -> Any:
    """The stand-on's state ``p``, ``v`` (ENU) as a sample on the formation's circle (phase
    about the centre, horizontal speed, height) for the prediction unit, valid over
    ``[t_lo, t_hi]`` [s]; shared with ``onboard.units.build``, which seeds the unit with it."""
    from onboard.units.prediction import CircularSample

    c = cfg.desired.center_m
    phase = math.atan2(float(p[1]) - float(c[1]), float(p[0]) - float(c[0]))
    e = cfg.standon_error_m
    return CircularSample(phase, math.hypot(float(v[0]), float(v[1])), float(p[2]),
                          float(v[2]), t_lo, t_hi, e / cfg.desired.radius_m, e)


def _phase_event_time(cfg: FormationConfig, sample: Any, traj: Any, t: float) -> float:
    """First time (grid 0.05 s) the phase-difference interval may leave the inner band."""
    from onboard.units.prediction import predict_circular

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
    from onboard.planning.planner import CircularSpeedChange, HeightChange, plan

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


def _standon_position(cfg: FormationConfig, sample: Any, t: float) -> np.ndarray:
    """Where the give-way believes the stand-on is at ``t``: the sample carried on along the
    circle at its speed (tags the radio's attempts for the delay estimator)."""
    lim, c = cfg.standon_limits, cfg.desired.center_m
    tm = 0.5 * (sample.t_lo_s + sample.t_hi_s)
    phi = sample.phase_rad + lim.direction * sample.speed_mps / lim.radius_m * (t - tm)
    return np.array([float(c[0]) + lim.radius_m * math.cos(phi),
                     float(c[1]) + lim.radius_m * math.sin(phi), sample.z_m])


def _formation_delay(cfg: FormationConfig, st: FormationState, t: float, local: LocalState,
                     sample: Any, dstate: Any, new_data: bool, events: list[Event]
                     ) -> tuple[Any, Any]:
    """The delay estimate, refreshed on data and every ``DELAY_REFRESH_S``. The largest
    distance on the circle is its diameter plus the height band (triangle inequality)."""
    est = st.delay
    if est is not None and not new_data and t - getattr(est, "t", -math.inf) < DELAY_REFRESH_S:
        return dstate, est
    lim = cfg.standon_limits
    d_max = 2.0 * lim.radius_m + abs(lim.z_h_m - lim.z_l_m) + 2.0 * cfg.standon_error_m
    v_s = lim.direction * sample.speed_mps  # tangential: opposite sides move oppositely
    v_rel = abs(float(np.linalg.norm(np.asarray(local.v_mps, dtype=float)[:2])) + abs(v_s))
    dstate, est = cfg.delay.estimate(dstate, t, d_max, v_rel)
    if getattr(est, "recomputed", False):
        events.append(Event(t, EventType.DELAY_UPDATE, {
            "tau_max_s": float(est.tau_max_s), "distance_m": d_max,
            "reason": getattr(est, "reason", "")}))
    return dstate, est


def formation_step(cfg: FormationConfig, st: FormationState, t: float, local: LocalState,
                   inbox: Sequence[Any]) -> tuple[FormationState, StepOutput]:
    """One step of the circular give-way: receptions -> phase/height plan, requests at
    ``t_k - answer bound`` where ``t_k`` is when the phase interval may leave the band."""
    events: list[Event] = []
    out: list = []
    # e_S is the larger of the declared and the told bound, as for the relay's give-way:
    # the next sample, the phase margins and the delay's distance bound use it.
    told = told_standon_bound_m(st.standon_told, cfg.standon_error_m, t, inbox, events)
    if told[1] > cfg.standon_error_m:
        cfg = dataclasses.replace(cfg, standon_error_m=told[1])
    traj0 = traj = st.trajectory
    sample, seq, requests, outstanding = st.sample, st.seq, st.requests, st.outstanding
    t_event, rtts = st.t_event_s, st.rtts_s
    dstate = st.delay_state if st.delay is not None else cfg.delay.init()
    req = dict(requests)
    new_data = False
    for item in inbox:
        if isinstance(item, LinkAttempt):
            d_est = float(np.linalg.norm(np.asarray(local.p_m, dtype=float)
                                         - _standon_position(cfg, sample, item.t_s)))
            dstate = cfg.delay.observe_attempt(dstate, item.t_s, item.lost, d_est)
            continue
        msg = getattr(item, "msg", None)  # a ClockStep: the formation schedules nothing
        if isinstance(msg, StandOnData) and msg.reply_to in req:
            t_req = req[msg.reply_to]
            if t_req >= sample.t_lo_s:
                sample = circle_sample(cfg, msg.p_m, msg.v_mps, t_req, item.t_rx_s)
                rtts = (rtts + (item.t_rx_s - t_req,))[-_RTT_MEMORY:]
                dstate = cfg.delay.observe_round_trip(dstate, item.t_rx_s, item.t_rx_s - t_req)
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
    dstate, est = _formation_delay(cfg, st, t, local, sample, dstate, new_data, events)
    # One try's bound, as the relay's give-way (resent after it while unanswered).
    answer = max(2.0 * _tau(est) + cfg.latency_s,
                 RTT_BOUND_FACTOR * max(rtts) if rtts else 0.0)
    t_last = requests[-1][1] if requests else -math.inf
    spacing = max(cfg.t_min_s, answer) if outstanding else cfg.t_min_s
    if t >= t_event - answer and t - t_last >= spacing - 1e-9:
        seq += 1
        out.append(Request(sender_id=cfg.agent_id, seq=seq, t_send_s=t))
        events.append(Event(t, EventType.REQUEST, {"seq": seq, "retry": outstanding,
                                                   "t_event_s": t_event, "answer_s": answer}))
        requests = (requests + ((seq, t),))[-_REQUEST_MEMORY:]
        outstanding = True
    new = FormationState(traj, sample, seq, requests, outstanding, t_event, rtts, dstate, est,
                         told)
    return new, StepOutput(tuple(out), traj, traj is not traj0, tuple(events), None, est)


class FormationGiveWayUnit:
    """The give-way on a circle (formation scenario): holds :class:`FormationState`."""

    role = "give_way"

    def __init__(self, cfg: FormationConfig, initial_sample: Any) -> None:
        self.cfg = cfg
        self.state = FormationState(cfg.desired, initial_sample)

    def step(self, t: float, local: LocalState, inbox: Sequence[Any]) -> StepOutput:
        self.state, out = formation_step(self.cfg, self.state, t, local, inbox)
        return out
