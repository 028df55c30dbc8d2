"""The onboard process: one per agent, the same code on the bench and in flight.

``giveway onboard --config FILE`` connects to the autopilot, waits for its heartbeat,
arms, streams setpoints, requests OFFBOARD, takes off to the mission's start point and
then runs, at a fixed rate, telemetry -> filter -> control unit -> controller ->
SET_ATTITUDE_TARGET, talking to the peer agent over the radio and writing the run
folder (the same MCAP topics as the lockstep simulator).

Split in two:

* :class:`OnboardCore` is the loop body as a deterministic object over injected inputs:
  ``step(t, telemetry, inbox, stop_requested) -> CoreOutput``.  It never reads a clock
  or a socket; tests drive it with synthetic telemetry on a simulated clock.
* :class:`Runtime` is the shell: sockets, deadline scheduling, period-jitter and overrun
  measurement (``/loop``), signals, the flight log.

Time base
---------
``t`` [s] is common to both agents: ``t = 0`` is the mission start, the UNIX time
``run_epoch_unix_s`` of the config (the bench passes one epoch to both agents; in flight
the companions' clocks are NTP/chrony-synchronised).  It is read from the monotonic
clock, offset once at start-up, so a clock step during the flight does not jump ``t``.
Pre-flight (connect, arm, OFFBOARD, take-off) happens at ``t < 0``; the run folder holds
the mission, ``t >= 0``, and the pre-flight milestones as one ``preflight`` event at the
first logged step.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from onboard import autopilot as ap
from onboard.bezier import BezierCurve
from onboard.trajectory import Trajectory

# Pre-OFFBOARD proof-of-life setpoint: level, idle thrust (what MAVSDK's examples send).
IDLE_THRUST_NORM = 0.05
# Take-off: rest-to-rest degree-9 segment (zero a, j, s at both ends, Assumption 1.4).
# Its peak speed is 9 * C(8, 4) / 2**8 = 2.461 times the mean speed D / T, its peak
# acceleration 9.372 D / T**2 (max of the second derivative of the 0,0,0,0,0,1,1,1,1,1
# Bernstein polynomial, at u = 0.311, found by dense sampling with numpy).
_REST_TO_REST_PEAK_V = 9 * 70 / 256
_REST_TO_REST_PEAK_A = 9.372
TAKEOFF_V_MAX_MPS = 1.5
TAKEOFF_A_MAX_MPS2 = 1.5
PREFLIGHT_DEFAULT_S = 15.0


def rest_to_rest(p0: np.ndarray, p1: np.ndarray, t0: float, t1: float) -> Trajectory:
    """Degree-9 Bézier from rest at ``p0`` (time ``t0``) to rest at ``p1`` (``t1``) [m, s]."""
    pts = np.vstack([np.tile(p0, (5, 1)), np.tile(p1, (5, 1))])
    return Trajectory([BezierCurve(pts, t0, t1)])


def takeoff_duration_s(distance_m: float) -> float:
    """Shortest rest-to-rest duration [s] within the take-off speed and acceleration caps."""
    by_v = _REST_TO_REST_PEAK_V * distance_m / TAKEOFF_V_MAX_MPS
    by_a = math.sqrt(_REST_TO_REST_PEAK_A * distance_m / TAKEOFF_A_MAX_MPS2)
    return max(by_v, by_a, 1.0)


# ----------------------------------------------------------------------- the pure core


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


@dataclass(frozen=True, slots=True)
class LogRecord:
    """A record for the run folder: ``topic`` of docs/run-folder.md, time ``t`` [s]."""

    topic: str
    t: float
    fields: dict


@dataclass(frozen=True, slots=True)
class CoreOutput:
    """What the shell must do after one :meth:`OnboardCore.step`.

    ``setpoint`` is None when nothing may be streamed (before the autopilot is found,
    after control was lost or taken away).  ``done`` ends the process.
    """

    commands: tuple[ap.CommandRequest, ...]
    setpoint: ap.AttitudeTarget | None
    outbox: tuple[Any, ...]
    records: tuple[LogRecord, ...]
    done: bool
    phase: ap.Phase


@dataclass(slots=True)
class _Milestones:
    """Pre-flight times [s, common base, negative before the mission] for the log."""

    items: dict = field(default_factory=dict)
    logged: bool = False
