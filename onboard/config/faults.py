"""Fault specs, one model for every shell (issue 12, item 8): ``KIND:AGENT@T:VALUE[:AMOUNT]``.

``giveway sim`` and ``giveway bench`` take the same ``--fault`` specs, parsed here (config:
the onboard process parses the ones given to it too, and ``onboard`` imports nothing from
the simulation side); the lockstep (``sim_bridge.lockstep``) applies them in-process, the
bench routes each to the process where it happens (the vehicle, the onboard process or the
radio emulator; ``offboard.bench``); ``sim_bridge.faults`` holds the simulated push. The
table and the monitors are in docs/faults.md. ``T`` is mission time [s] (``t = 0`` at the
mission start), ``AGENT`` ``stand_on`` or ``give_way``. For every kind but ``clock_offset``
``VALUE`` is the duration [s] of the window ``[T, T + VALUE)``.

========================  =====================================================  =========
kind                      what happens during the window                         AMOUNT
========================  =====================================================  =========
``telemetry_freeze``      the autopilot's position telemetry stops reaching the   --
                          onboard process; the vehicle flies on (lockstep: no
                          position fix reaches the agent's filter; bench: the
                          vehicle sends no position or attitude stream)
``companion_freeze``      the onboard process stalls: its control unit is not     --
                          stepped (lockstep: the vehicle flies its last
                          trajectory on; bench: the process is SIGSTOPped, so the
                          autopilot gets no setpoints either)
``radio_blackout``        the agent's radio sends and receives nothing            --
                          (lockstep: datagrams in flight to it are lost too;
                          bench: the emulator drops every datagram sent then)
``compute_delay``         every step of the control unit takes AMOUNT [s] more    0.05 s
                          (its outputs are late by that; the step time is
                          measured and its p99 enters the request timing)
``tracking_disturbance``  a push: a horizontal acceleration of AMOUNT [m/s^2]     5 m/s^2
                          towards the peer's start point, applied to the vehicle
                          as a gust (beyond the 0.2-m tracking bound for ~0.5 s
                          or more; lockstep quadrotor and bench: a wind force,
                          kinematic model: the closed loop's response to it)
``clock_offset``          from ``T`` to the end of the run the agent's clock      --
                          reads ``VALUE`` [s] more (a clock step; ``VALUE`` is
                          the offset, not a duration, and may be negative)
========================  =====================================================  =========

Bad specs raise ``ValueError`` with one line naming the spec and what is wrong.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

#: Kind -> default AMOUNT (None: the kind takes none).
DEFAULT_AMOUNTS: dict[str, float | None] = {
    "telemetry_freeze": None,
    "companion_freeze": None,
    "radio_blackout": None,
    "compute_delay": 0.05,
    "tracking_disturbance": 5.0,
    "clock_offset": None,
}
KINDS = tuple(DEFAULT_AMOUNTS)
AGENTS = ("stand_on", "give_way")
#: Largest clock offset [s] and compute delay [s] accepted: beyond them the fault is no
#: longer a fault of the flight stack but a wrong configuration.
CLOCK_OFFSET_MAX_S = 10.0
COMPUTE_DELAY_MAX_S = 2.0
PUSH_MAX_MPS2 = 20.0
#: Run-time monitors of issue 12 that ``--disable-monitor`` may switch off, for tests and
#: campaigns only (to show that the monitor is what keeps a faulted run safe); no flight or
#: agent config can name them.
MONITORS: dict[str, str] = {
    "stale_telemetry": "telemetry older than the stale bound is held, not extrapolated, "
                       "and flown level at hover thrust (onboard.runtime.loop)",
    "compute_delay": "the p99 of the measured step time enters the request timing "
                     "(onboard.units.giveway)",
    "tracking_bound": "the give-way's margins use the larger of its declared and its "
                      "measured tracking error (onboard.units.giveway)",
    "start_gate": "a mission whose give-way has no verified contingency at its start is "
                  "refused (onboard.units.preflight.giveway_start)",
}
_SYNTAX = re.compile(r"^(?P<kind>[a-z_]+):(?P<agent>[a-z_]+)@(?P<t>[^:]+):(?P<v>[^:]+)"
                     r"(?::(?P<a>[^:]+))?$")


@dataclass(frozen=True, slots=True)
class Fault:
    """One fault: ``kind`` on ``agent`` during ``[t0_s, t0_s + duration_s)``.

    ``amount`` is the kind's magnitude (compute delay [s], push [m/s^2], clock offset [s];
    None for the others); a clock offset lasts to the end of the run (``duration_s`` inf).
    ``spec`` is the text it was parsed from (recorded in the run folder).
    """

    kind: str
    agent: str
    t0_s: float
    duration_s: float
    amount: float | None = None
    spec: str = field(default="", compare=False)

    def active(self, kind: str, agent: str, t: float) -> bool:
        return (kind == self.kind and agent == self.agent
                and self.t0_s <= t < self.t0_s + self.duration_s)

    def record(self) -> dict[str, Any]:
        """What the run folder records of this fault (docs/run-folder.md)."""
        return {"spec": self.spec, "kind": self.kind, "agent": self.agent, "t0_s": self.t0_s,
                "duration_s": None if math.isinf(self.duration_s) else self.duration_s,
                "amount": self.amount}


def parse_fault(text: str) -> Fault:
    """``"radio_blackout:give_way@12:1.5"`` -> :class:`Fault`.

    Raises
    ------
    ValueError
        One line naming the fault and what is wrong with it.
    """
    spec = text.strip()
    m = _SYNTAX.match(spec)
    if m is None:
        raise ValueError(f"--fault {text!r}: expected KIND:AGENT@T:DURATION[:AMOUNT], e.g. "
                         f"radio_blackout:give_way@12:1.5")
    kind, agent = m["kind"], m["agent"]
    if kind not in KINDS:
        raise ValueError(f"--fault {text!r}: kind {kind!r} is not one of {', '.join(KINDS)}")
    if agent not in AGENTS:
        raise ValueError(f"--fault {text!r}: agent {agent!r} is not one of {', '.join(AGENTS)}")
    try:
        t0, value = float(m["t"]), float(m["v"])
        amount = None if m["a"] is None else float(m["a"])
    except ValueError:
        raise ValueError(f"--fault {text!r}: T, DURATION and AMOUNT must be numbers") from None
    if not (math.isfinite(t0) and t0 >= 0.0 and math.isfinite(value)):
        raise ValueError(f"--fault {text!r}: need T >= 0 [s] and a finite value")
    if kind == "clock_offset":
        if amount is not None:
            raise ValueError(f"--fault {text!r}: clock_offset takes KIND:AGENT@T:OFFSET "
                             f"(the offset [s] holds to the end of the run), no AMOUNT")
        if not (value != 0.0 and abs(value) <= CLOCK_OFFSET_MAX_S):
            raise ValueError(f"--fault {text!r}: the clock offset must be nonzero and within "
                             f"+-{CLOCK_OFFSET_MAX_S:g} s")
        return Fault(kind, agent, t0, math.inf, value, spec)
    if value <= 0.0:
        raise ValueError(f"--fault {text!r}: need DURATION > 0 [s]")
    default = DEFAULT_AMOUNTS[kind]
    if default is None and amount is not None:
        raise ValueError(f"--fault {text!r}: {kind} takes no AMOUNT")
    amount = default if amount is None else amount
    limit = {"compute_delay": COMPUTE_DELAY_MAX_S, "tracking_disturbance": PUSH_MAX_MPS2}
    if kind in limit and not (math.isfinite(amount) and 0.0 < amount <= limit[kind]):
        raise ValueError(f"--fault {text!r}: AMOUNT of {kind} must be in (0, "
                         f"{limit[kind]:g}]")
    return Fault(kind, agent, t0, value, amount, spec)


def parse_faults(texts: Sequence[str]) -> list[Fault]:
    """Every ``--fault`` of a command line (see :func:`parse_fault`)."""
    return [parse_fault(t) for t in texts]


def any_active(faults: Sequence[Fault], kind: str, agent: str, t: float) -> bool:
    """Whether a fault of ``kind`` affects ``agent`` at ``t``."""
    # Most runs have no faults and the lockstep asks every step: no generator for none.
    return bool(faults) and any(f.active(kind, agent, t) for f in faults)


def amount_at(faults: Sequence[Fault], kind: str, agent: str, t: float) -> float:
    """Sum of the amounts of the ``kind`` faults active on ``agent`` at ``t`` (0 if none)."""
    if not faults:
        return 0.0
    return sum(float(f.amount or 0.0) for f in faults if f.active(kind, agent, t))


def clock_offset_s(faults: Sequence[Fault], agent: str, t: float) -> float:
    """How far ``agent``'s clock is ahead of mission time at mission time ``t`` [s]."""
    return amount_at(faults, "clock_offset", agent, t)


def of_agent(faults: Sequence[Fault], agent: str, kinds: Sequence[str] = KINDS) -> list[Fault]:
    """The faults of ``kinds`` on ``agent``."""
    return [f for f in faults if f.agent == agent and f.kind in kinds]


#: What a campaign samples per kind: duration [s] and amount ranges (uniform). Durations
#: and pushes stay within what the monitors are meant to handle: a freeze of a few
#: telemetry periods to a second, a push a few times the 0.2-m tracking bound.
SAMPLE_RANGES: dict[str, tuple[tuple[float, float], tuple[float, float] | None]] = {
    "telemetry_freeze": ((0.2, 1.0), None),
    "companion_freeze": ((0.2, 1.0), None),
    "radio_blackout": ((0.5, 3.0), None),
    "compute_delay": ((1.0, 4.0), (0.02, 0.2)),
    "tracking_disturbance": ((0.3, 1.0), (2.0, 5.0)),
    "clock_offset": ((-0.1, 0.1), None),  # the offset [s] itself (no duration)
}


def fault_agents(kind: str, ground_robots: Sequence[str] = ()) -> tuple[str, ...]:
    """The agents a fault of ``kind`` can act on, given which are ``ground_robots``: a push
    (``tracking_disturbance``) is a force of the air on an aircraft; every other kind acts
    on any agent."""
    if kind == "tracking_disturbance":
        return tuple(a for a in AGENTS if a not in ground_robots)
    return AGENTS


def sample_fault(rng: np.random.Generator, kinds: Sequence[str], t_window_s: tuple[float, float],
                 ground_robots: Sequence[str] = ()) -> str:
    """One random fault spec: a kind of ``kinds``, an agent it can act on
    (:func:`fault_agents`), a start in ``t_window_s`` and the kind's :data:`SAMPLE_RANGES`
    (a spec string, so a run records what it flew). The draws are the same in number
    whatever the agents, so an aircraft pair's stream is what it was before robots."""
    kind = str(kinds[int(rng.integers(len(kinds)))])
    agents = fault_agents(kind, ground_robots)
    if not agents:
        raise ValueError(f"fault kind {kind}: acts on no agent here (both are ground robots)")
    agent = agents[int(rng.integers(len(agents)))]
    t0 = float(rng.uniform(*t_window_s))
    (lo, hi), amount = SAMPLE_RANGES[kind]
    value = float(rng.uniform(lo, hi))
    if kind == "clock_offset" and abs(value) < 1e-3:
        value = 1e-3 if value >= 0 else -1e-3
    spec = f"{kind}:{agent}@{t0:.3f}:{value:.4f}"
    if amount is not None:
        spec += f":{float(rng.uniform(*amount)):.4f}"
    parse_fault(spec)  # the sampled spec is one a user could type
    return spec
