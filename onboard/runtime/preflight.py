"""The onboard process' side of the pre-flight check (:mod:`onboard.units.preflight`).

:class:`GiveWayPreflight` asks the stand-on for its start state until the gate opens (with
``min_exchanges`` answers, or fewer once ``final`` says the vehicle must take off), checks
that the give-way unit, moved onto its own clock, has a verified contingency at its start
(``giveway_start``), and hands that unit state over at the go; :class:`StandOnPreflight`
answers with the measured state. :class:`onboard.runtime.loop.OnboardCore` steps either one from
the first tick on (before take-off) and keeps the give-way on the ground while the gate is
closed. Both hold state between ticks; neither reads a clock or a socket.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from onboard.units.preflight import (
    PREFLIGHT_SEQ0,
    PreflightConfig,
    PreflightState,
    giveway_start,
    preflight_step,
    preflight_verdict,
    standon_preflight_reply,
)

__all__ = ["GiveWayPreflight", "StandOnPreflight"]


class GiveWayPreflight:
    """The give-way's check; ``unit`` is its ``GiveWayUnit`` (retimed at the go)."""

    gates = True

    def __init__(self, cfg: PreflightConfig, unit: Any) -> None:
        self.cfg = cfg
        self.unit = unit
        self.state = PreflightState()
        self.started = False
        #: Why the start gate refused once the check itself passed (None: it did not).
        self.no_contingency: str | None = None
        self._start: Any = None

    def step(self, t: float, local: Any, inbox: Sequence[Any]
             ) -> tuple[tuple, tuple[tuple[str, dict], ...]]:
        """Requests to send and events ``(type, details)`` of this tick."""
        if self.started:
            return (), ()
        self.state, out, events = preflight_step(self.cfg, self.state, t, inbox)
        return out, tuple((str(e.type), dict(e.details)) for e in events)

    def verdict(self, t: float, final: bool = True) -> tuple[bool, str | None, Any]:
        """``(ready, why_not, clock)``; ready only with a verified contingency at the
        mission start (its first step comes at ``t = 0`` at the earliest)."""
        if self.no_contingency is not None:
            return False, self.no_contingency, None
        ready, why, clock = preflight_verdict(self.cfg, self.state, t, final)
        if ready:
            why, self._start = giveway_start(self.cfg, self.state, self.unit.cfg,
                                             self.unit.state, max(t, 0.0))
            if why is not None:
                self.no_contingency = why
                return False, why, clock
        return ready, why, clock

    @property
    def contradicted(self) -> bool:
        """The check failed for good: the briefing is contradicted, or the start has no
        verified contingency (asking on cannot change either)."""
        return self.state.contradiction is not None or self.no_contingency is not None

    def start(self, t: float) -> None:
        """The go at ``t``, after a ready :meth:`verdict`: the unit takes the start state
        that verdict checked (its mission times on the own clock, once)."""
        if not self.started and self._start is not None:
            self.unit.cfg, self.unit.state = self._start
        self.started = True


class StandOnPreflight:
    """The stand-on's answers: its measured state and the start of its plan ``w_S``."""

    gates = False

    def __init__(self, agent_id: int, desired: Any) -> None:
        self.agent_id = agent_id
        self.desired = desired
        # Answers are numbered in the pre-flight range too: numbered 1, 2, ... they took the
        # mission's first S_S numbers, and the give-way's radio dropped those S_S as
        # duplicates (5 lost replies and a reactive change at 1.5 s on the bench, once the
        # gate waited for 5 exchanges).
        self._seq = PREFLIGHT_SEQ0 - 1

    def step(self, t: float, local: Any, inbox: Sequence[Any]
             ) -> tuple[tuple, tuple[tuple[str, dict], ...]]:
        if local is None:
            return (), ()  # no fix yet: the give-way asks again
        out = []
        for item in inbox:
            self._seq += 1
            out.append(standon_preflight_reply(self.agent_id, self._seq, t, local.p_enu_m,
                                               local.v_enu_mps, self.desired, item))
        return tuple(out), ()

    def verdict(self, t: float, final: bool = True) -> tuple[bool, str | None, Any]:
        return True, None, None

    contradicted = False

    def start(self, t: float) -> None:
        pass
