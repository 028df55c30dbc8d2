"""Guidance of the onboard loop: what produces the agent's reference trajectory.

The loop body (:class:`onboard.runtime.loop.OnboardCore`) steps a :class:`Guidance` from
the mission start on with the agent's :class:`LocalState` and the peer messages received;
it gets back a :class:`GuidanceStep`.  Adapters:

* :class:`SoloGuidance` flies one desired trajectory alone (``role = "solo"``);
* :class:`UnitGuidance` wraps the thesis' control unit ``A_S`` or ``A_G``
  (:class:`onboard.units.standon.StandOnUnit`, :class:`onboard.units.giveway.GiveWayUnit`),
  the very object the lockstep simulator steps;
* :class:`ThreadedGuidance` runs either in a worker thread, for the process shell only,
  and measures how long each step takes (:class:`StepTimes`): the p99 goes to the unit
  with the next step (``LocalState.compute_delay_s``), into the request timing;
* :class:`SlowGuidance` injects ``compute_delay`` faults (``--fault``) on the bench.

The process shell (:mod:`onboard.runtime.process`) imports these from here.
"""

from __future__ import annotations

import bisect
import dataclasses
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

__all__ = [
    "LocalState",
    "Guidance",
    "GuidanceStep",
    "SoloGuidance",
    "UnitGuidance",
    "ThreadedGuidance",
    "StepTimes",
    "SlowGuidance",
]


@dataclass(frozen=True, slots=True)
class LocalState:
    """The agent's own estimated state, world frame: position [m, ENU], velocity [m/s],
    acceleration [m/s^2], attitude ``q_wxyz`` (FLU -> ENU) at time ``t`` [s]; and the p99
    of the measured guidance step time ``compute_delay_s`` [s] (0 when not measured)."""

    t: float
    p_enu_m: np.ndarray
    v_enu_mps: np.ndarray
    a_enu_mps2: np.ndarray
    q_wxyz: np.ndarray
    compute_delay_s: float = 0.0


class Guidance(Protocol):
    """What produces the agent's reference trajectory once the mission runs (``t >= 0``).

    Implemented by :class:`SoloGuidance` (fly the desired trajectory alone) and
    :class:`UnitGuidance` (the thesis' control unit ``A_S`` or ``A_G``).
    """

    def start_point(self) -> np.ndarray:
        """Position [m, ENU] the agent must be at when the mission starts (t = 0)."""

    def step(self, t: float, local: Any, inbox: Sequence[Any]) -> GuidanceStep:
        """Advance to ``t`` [s] with the local state and the peer messages received."""


@dataclass(frozen=True, slots=True)
class GuidanceStep:
    """One guidance step: the trajectory to track (``W``, ENU, flat outputs up to snap),
    messages to send to the peer, and what to log (events, prediction, delay estimate)."""

    trajectory: Any
    outbox: tuple[Any, ...] = ()
    events: tuple[tuple[str, dict], ...] = ()
    prediction: Any = None
    delay: Any = None
    trajectory_changed: bool = False
    clock: dict | None = None  # the peer's clock offset, when an exchange renewed it


class SoloGuidance:
    """Fly one desired trajectory alone (no peer, no radio): ``role = "solo"``."""

    def __init__(self, trajectory: Any) -> None:
        self.trajectory = trajectory

    def start_point(self) -> np.ndarray:
        return np.asarray(self.trajectory.flat_outputs(self.trajectory.t0)[0], dtype=float)

    def step(self, t: float, local: Any, inbox: Sequence[Any]) -> GuidanceStep:
        return GuidanceStep(trajectory=self.trajectory)


class UnitGuidance:
    """The thesis' control unit ``A_S`` or ``A_G`` (``onboard.units.standon``,
    ``onboard.units.giveway``) as guidance.

    The unit is the very object the lockstep simulator steps; this adapter only changes
    the shapes: our :class:`LocalState` to the unit's, received datagrams without the
    radio's ACKs (the radio consumes them), the unit's events to log records.
    """

    def __init__(self, unit: Any) -> None:
        self.unit = unit

    def start_point(self) -> np.ndarray:
        return np.asarray(self.unit.cfg.desired.eval(0.0), dtype=float)

    def step(self, t: float, local: LocalState, inbox: Sequence[Any]) -> GuidanceStep:
        from onboard.link.messages import MessageKind
        from onboard.units.interfaces import LocalState as UnitLocal
        from onboard.units.interfaces import per_try_tau_s

        # the radio's attempt reports (no .msg) go to the unit with the messages
        items = [r for r in inbox
                 if getattr(r, "msg", None) is None or r.msg.kind is not MessageKind.ACK]
        out = self.unit.step(t, UnitLocal(local.p_enu_m, local.v_enu_mps,
                                          compute_delay_s=local.compute_delay_s), items)
        events = tuple((str(ev.type), _plain(ev.details)) for ev in out.events)
        tau = getattr(out.delay_estimate, "tau_max_s", None)
        delay = None if tau is None else {
            "tau_max_s": tau, "tau_try_s": per_try_tau_s(out.delay_estimate)}
        return GuidanceStep(
            trajectory=out.trajectory, outbox=tuple(out.outbox), events=events,
            prediction=out.prediction, delay=delay,
            trajectory_changed=bool(out.trajectory_changed),
            clock=None if out.clock is None else out.clock.to_log())


def _plain(details: Any) -> dict:
    """Event details as JSON-able values (numpy arrays to lists) for the log."""
    if not isinstance(details, dict):
        return {"value": str(details)}
    return {str(k): (v.tolist() if isinstance(v, np.ndarray) else v)
            for k, v in details.items()}


def filtered_state(position_filter: Any, attitude: Any, t: float) -> LocalState:
    """The position filter predicted to ``t`` (never back before its last fix) with the
    last attitude (level without one), as the trackers hand it to the guidance."""
    est = position_filter.predict(max(t, position_filter.t))
    q = attitude.q_wxyz if attitude is not None else np.array([1.0, 0.0, 0.0, 0.0])
    return LocalState(t=t, p_enu_m=est.p_m, v_enu_mps=est.v_mps, a_enu_mps2=est.a_mps2,
                      q_wxyz=q)


class StepTimes:
    """The last ``window`` measured step times [s] and their 99th percentile.

    256 steps: 2.5 s at 100 Hz, so a slow spell shows within three slow steps (1 % of the
    window) and is forgotten a few seconds after it ends.

    The window is also kept sorted (one insertion and one removal per step), so the p99 is
    an index, not a sort: the lockstep asks for it at every step of every agent, and
    ``np.percentile`` there was a fifth of a campaign's CPU. The interpolation is numpy's
    default ("linear", with its two-sided lerp), so the value is the same to the bit.
    """

    def __init__(self, window: int = 256) -> None:
        self._times: deque[float] = deque(maxlen=window)
        self._sorted: list[float] = []

    def add(self, step_s: float) -> None:
        step_s = float(step_s)
        if len(self._times) == self._times.maxlen:
            del self._sorted[bisect.bisect_left(self._sorted, self._times[0])]
        self._times.append(step_s)
        bisect.insort(self._sorted, step_s)

    def p99_s(self) -> float:
        a = self._sorted
        if not a:
            return 0.0
        virtual = 0.99 * (len(a) - 1)
        lo = int(virtual)
        hi = min(lo + 1, len(a) - 1)
        frac = virtual - lo
        diff = a[hi] - a[lo]
        return a[hi] - diff * (1.0 - frac) if frac >= 0.5 else a[lo] + diff * frac


class SlowGuidance:
    """``inner`` with the ``compute_delay`` faults of this agent: a step that starts at a
    mission time ``t`` inside a fault's window takes ``extra_s(t)`` [s] longer (it sleeps:
    the worker thread is late as a loaded companion is)."""

    def __init__(self, inner: Guidance, extra_s: Callable[[float], float]) -> None:
        self.inner = inner
        self._extra_s = extra_s

    def start_point(self) -> np.ndarray:
        return self.inner.start_point()

    def step(self, t: float, local: Any, inbox: Sequence[Any]) -> GuidanceStep:
        out = self.inner.step(t, local, inbox)
        extra = self._extra_s(t)
        if extra > 0.0:
            time.sleep(extra)
        return out


class ThreadedGuidance:
    """Runs a :class:`Guidance` in a worker thread, so that a slow step (a planning or
    prediction event can take tens of milliseconds in Python) never stalls the 100-250 Hz
    tracking loop.

    Each loop tick submits ``(t, local, inbox)`` when the worker is idle and waits for it at
    most ``budget_s``: a fast step (the usual case, ~1 ms) is used in the same tick; a slow
    one is picked up at a later tick while the controller keeps tracking the last
    trajectory. Every finished step's outbox and events are handed out exactly once. The
    unit runs on the times it was given, so a late result is a computation delay, which the
    thesis' delay bound includes: each step's wall time in the worker is measured
    (``step_times``; waits for the interpreter lock included), and its p99 is handed to the
    next step in
    ``LocalState.compute_delay_s``, from which the give-way times its requests. Peer
    messages arriving while the worker is busy are queued for its next step. The first step
    is always waited for. The lockstep and the tests use guidance synchronously
    (deterministic); only the process shell wraps it.

    Parameters
    ----------
    inner : Guidance
    budget_s : float
        Longest wait [s] for a step within the tick that submitted it.
    """

    def __init__(self, inner: Guidance, budget_s: float) -> None:
        self.inner = inner
        self.budget_s = float(budget_s)
        self._cv = threading.Condition()
        self._request: tuple[float, Any, list] | None = None
        self._done: list[GuidanceStep] = []
        self._error: BaseException | None = None
        self._queued: list[Any] = []
        self._last: GuidanceStep | None = None
        self._thread: threading.Thread | None = None
        self.late_steps = 0  # steps not finished within their tick's budget
        self.step_times = StepTimes()

    def start_point(self) -> np.ndarray:
        return self.inner.start_point()

    def _work(self) -> None:
        while True:
            with self._cv:
                while self._request is None:
                    self._cv.wait()
                t, local, inbox = self._request
            t0 = time.perf_counter()
            try:
                result = self.inner.step(t, local, inbox)
            except BaseException as exc:  # re-raised in the loop thread, never swallowed
                with self._cv:
                    self._error, self._request = exc, None
                    self._cv.notify_all()
                return
            with self._cv:
                self.step_times.add(time.perf_counter() - t0)
                self._done.append(result)
                self._request = None
                self._cv.notify_all()

    def step(self, t: float, local: Any, inbox: Sequence[Any]) -> GuidanceStep:
        if self._thread is None:
            self._thread = threading.Thread(target=self._work, name="guidance", daemon=True)
            self._thread.start()
        with self._cv:
            self._queued.extend(inbox)
            submitted = self._request is None and self._error is None
            if submitted:
                if isinstance(local, LocalState):
                    local = dataclasses.replace(local, compute_delay_s=self.step_times.p99_s())
                self._request, self._queued = (t, local, self._queued), []
                self._cv.notify_all()
                budget = None if self._last is None else self.budget_s
                finished = self._cv.wait_for(
                    lambda: self._request is None or self._error is not None, budget)
                self.late_steps += not finished
            if self._error is not None:
                raise self._error
            done, self._done = self._done, []
        if not done:
            return GuidanceStep(trajectory=self._last.trajectory)
        self._last = done[-1]
        if len(done) == 1:
            return done[0]
        return GuidanceStep(
            trajectory=done[-1].trajectory,
            outbox=tuple(m for d in done for m in d.outbox),
            events=tuple(e for d in done for e in d.events),
            prediction=done[-1].prediction, delay=done[-1].delay,
            trajectory_changed=any(d.trajectory_changed for d in done),
            clock=next((d.clock for d in reversed(done) if d.clock is not None), None))
