"""Fault injection for the lockstep simulator (issue 12, item 8): ``KIND:AGENT@T:DURATION``.

Kinds implemented here:

* ``radio_blackout``: the agent's radio sends and receives nothing (datagrams to or from it
  are dropped, those in flight included);
* ``compute_delay``: the agent's control unit is not stepped (a stalled companion
  computer); received messages wait for it, its vehicle flies the last trajectory on.

The other kinds of the issue (``telemetry_freeze``, ``companion_freeze``, ``clock_offset``,
``tracking_disturbance``) are not implemented; asking for one is an error naming it.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass

KINDS = ("radio_blackout", "compute_delay")
AGENTS = ("stand_on", "give_way")
_SYNTAX = re.compile(r"^(?P<kind>[a-z_]+):(?P<agent>[a-z_]+)@(?P<t>[^:]+):(?P<d>.+)$")


@dataclass(frozen=True, slots=True)
class Fault:
    """One fault: ``kind`` on ``agent`` during ``[t0_s, t0_s + duration_s)``."""

    kind: str
    agent: str
    t0_s: float
    duration_s: float

    def active(self, kind: str, agent: str, t: float) -> bool:
        return (kind == self.kind and agent == self.agent
                and self.t0_s <= t < self.t0_s + self.duration_s)


def parse_fault(text: str) -> Fault:
    """``"radio_blackout:give_way@12:1.5"`` -> :class:`Fault`.

    Raises
    ------
    ValueError
        One line naming the fault and what is wrong with it.
    """
    m = _SYNTAX.match(text.strip())
    if m is None:
        raise ValueError(f"--fault {text!r}: expected KIND:AGENT@T:DURATION, e.g. "
                         f"radio_blackout:give_way@12:1.5")
    kind, agent = m["kind"], m["agent"]
    if kind not in KINDS:
        raise ValueError(f"--fault {text!r}: kind {kind!r} is not one of {', '.join(KINDS)}")
    if agent not in AGENTS:
        raise ValueError(f"--fault {text!r}: agent {agent!r} is not one of {', '.join(AGENTS)}")
    try:
        t0, dur = float(m["t"]), float(m["d"])
    except ValueError:
        raise ValueError(f"--fault {text!r}: T and DURATION must be numbers [s]") from None
    if not (math.isfinite(t0) and t0 >= 0.0 and math.isfinite(dur) and dur > 0.0):
        raise ValueError(f"--fault {text!r}: need T >= 0 and DURATION > 0 [s]")
    return Fault(kind, agent, t0, dur)


def any_active(faults: Sequence[Fault], kind: str, agent: str, t: float) -> bool:
    """Whether a fault of ``kind`` affects ``agent`` at ``t``."""
    return any(f.active(kind, agent, t) for f in faults)
