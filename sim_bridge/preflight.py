"""The lockstep simulator's pre-flight phase: the give-way confirms the stand-on's start
state and measures its clock (``onboard.units.preflight``) over the simulated link, before
``t = 0``.

It runs on a radio pair and a channel of its own (own seeded streams, own sessions), so a
mission that starts flies exactly as it would without the phase, bit for bit, apart from
what the check itself decides (the retimed desired trajectory, the clock window).
Each agent reads its own clock: ``t + clock_offsets_s[agent]``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from onboard.link.messages import Codec, MessageKind
from onboard.units.events import Event, EventType
from onboard.units.preflight import (
    PREFLIGHT_SEQ0,
    PreflightConfig,
    PreflightState,
    preflight_step,
    preflight_verdict,
    standon_preflight_reply,
)

#: Pre-flight phase of the lockstep [s before t = 0]: 25 requests at the default 0.2 s
#: interval, so that a loss burst (study_loss: 30 % in bursts of 16 datagrams) cannot take
#: every exchange and refuse a mission a real pre-flight would have confirmed by asking on.
PREFLIGHT_S = 5.0


@dataclass(frozen=True, slots=True)
class PreflightOutcome:
    """``ready`` and, if not, ``reason``; the give-way's final pre-flight state; events
    ``(t_true_s, Event)``; the clock estimate at ``t = 0``; exchanges answered."""

    ready: bool
    reason: str | None
    state: PreflightState
    events: tuple[tuple[float, Event], ...]
    clock: Any
    answered: int

    def refused(self, reason: str) -> PreflightOutcome:
        """This outcome refused after the check itself passed (the start gate's last
        item, ``onboard.units.preflight.giveway_start``), with its event at ``t = 0``."""
        ev = (0.0, Event(0.0, EventType.MISSION_REFUSED, {"reason": reason}))
        return dataclasses.replace(self, ready=False, reason=reason, events=self.events + (ev,))

    def summary(self) -> dict:
        return {"ready": self.ready, "refused": self.reason,
                "clock_offset_s": self.clock.offset_s, "clock_bound_s": self.clock.bound_s,
                "exchanges_answered": self.answered}


def run_preflight(cfg: PreflightConfig, radios: Mapping[str, Any], channel: Any, dt_s: float,
                  offsets_s: Mapping[str, float], standon_id: int, standon_desired: Any,
                  standon_state: Callable[[], tuple[np.ndarray, np.ndarray]],
                  distance_m: float) -> PreflightOutcome:
    """Step the pre-flight exchange from ``-PREFLIGHT_S`` to ``0`` (true time).

    ``radios``: ``{"stand_on", "give_way"}`` RadioCores over ``channel`` (a lockstep
    ``_Channel``); ``standon_state()``: the stand-on's measured ``(p_m, v_mps)``;
    ``distance_m``: the agents' distance (for the link model). A contradicted start ends
    the phase at once."""
    peer = {"stand_on": "give_way", "give_way": "stand_on"}
    inbox: dict[str, list] = {"stand_on": [], "give_way": []}
    # The stand-on's answers are numbered in the pre-flight range, as onboard
    # (onboard.runtime.preflight.StandOnPreflight): never the mission's S_S numbers.
    st, events, seq_s, answered = PreflightState(), [], PREFLIGHT_SEQ0 - 1, 0

    def send(t: float, src: str, datagrams: list[bytes]) -> None:
        for data in datagrams:
            channel.send(t, peer[src], data, distance_m, 0.0)

    n = int(round(PREFLIGHT_S / dt_s))
    for k in range(-n, 0):
        t = k * dt_s
        local = {a: t + offsets_s.get(a, 0.0) for a in inbox}
        for ta, dst, data in channel.arrivals(t):
            got, acks = radios[dst].receive(ta + offsets_s.get(dst, 0.0), data)
            inbox[dst].extend(r for r in got if r.msg.kind is not MessageKind.ACK)
            send(t, dst, acks)
        for a in inbox:
            send(t, a, radios[a].due(local[a]))
        for item in inbox["stand_on"]:
            seq_s += 1
            p, v = standon_state()
            reply = standon_preflight_reply(standon_id, seq_s, local["stand_on"], p, v,
                                            standon_desired, item)
            send(t, "stand_on", radios["stand_on"].send(local["stand_on"], reply,
                                                         reliable=False))
        inbox["stand_on"] = []
        answered += len(inbox["give_way"])
        st, out, evs = preflight_step(cfg, st, local["give_way"], inbox["give_way"])
        inbox["give_way"] = []
        events.extend((t, e) for e in evs)
        for msg in out:
            send(t, "give_way", radios["give_way"].send(local["give_way"], msg, reliable=False))
        if st.contradiction is not None:
            break
    ready, reason, est = preflight_verdict(cfg, st, offsets_s.get("give_way", 0.0))
    if not ready:
        events.append((0.0, Event(0.0, EventType.MISSION_REFUSED, {"reason": reason})))
    return PreflightOutcome(ready, reason, st, tuple(events), est, answered)


def preflight_radios(psk: bytes, ids: Mapping[str, int], seed_seq: np.random.SeedSequence
                     ) -> dict[str, Any]:
    """A radio pair of its own for the phase: other sessions than the mission's (so its
    counters and replay windows are untouched), requests and answers sent unreliably
    (the give-way simply asks again)."""
    from onboard.link.crypto import LinkKeys
    from onboard.runtime.radio import RadioCore, RetryPolicy

    peer = {"stand_on": "give_way", "give_way": "stand_on"}
    radios = {}
    for a, child in zip(("stand_on", "give_way"), seed_seq.spawn(2), strict=True):
        codec = Codec(LinkKeys.from_psk(psk, ids[a], ids[peer[a]]),
                      session_id=_PREFLIGHT_SESSION + ids[a])
        radios[a] = RadioCore(codec, RetryPolicy(spacing_s=0.1, max_attempts=1),
                              rng=np.random.default_rng(child))
    for a in radios:
        radios[a].codec.trust_peer_session(_PREFLIGHT_SESSION + ids[peer[a]])
    return radios


_PREFLIGHT_SESSION = 1 << 32
