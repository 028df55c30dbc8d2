"""Clock offset of the peer and its bound, from four-stamp exchanges (as NTP measures).

One exchange gives four stamps: ``t1`` our request sent, ``t2`` the peer received it,
``t3`` the peer's reply sent, ``t4`` we received it (``t1, t4`` on our clock, ``t2, t3`` on
the peer's). With the offset ``theta = peer clock - own clock`` and non-negative one-way
delays, ``t2 - t1 = theta + d_up`` and ``t4 - t3 = d_down - theta``, so

    theta in [t3 - t4, t2 - t1],  centre ((t2 - t1) + (t3 - t4)) / 2,
    half-width (round trip - processing) / 2 = ((t4 - t1) - (t3 - t2)) / 2,

whatever the asymmetry of the two delays. This interval is sound, not a statistic.

Over a window of exchanges the intervals are combined as NTP's clock filter prefers the
sample of least delay, but soundly: each interval is widened by the drift allowance
``drift_max * age`` (the two clocks may have run apart since), and the estimate is their
intersection (it holds every sample's constraint, so it is at most as wide as the best
one). Besides the window the state keeps the *best* exchange seen, the one whose interval,
widened by its drift since, is narrowest now: the bound is then never more than half the
smallest round trip (minus processing) plus ``drift_max`` times its age, however many slow
exchanges (retries, queues, a congested link) followed it. An empty intersection means a
clock stepped or drifted beyond the allowance; the window and the best exchange then
restart from the newest sample, and the estimate says ``consistent=False`` once.

Pure: the stamps and ``t`` come in as arguments, nothing reads a clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = [
    "ClockConfig",
    "ClockEstimate",
    "ClockState",
    "DRIFT_MAX_DEFAULT",
    "clock_estimate",
    "clock_observe",
    "exchange_interval",
]

#: Relative drift allowed between two clocks [s/s]: NTP's PHI of 15 ppm plus a margin for
#: the cheap oscillators of companion computers (tens of ppm), 100 ppm.
DRIFT_MAX_DEFAULT = 1e-4


@dataclass(frozen=True, slots=True)
class ClockConfig:
    """Settings of the estimator.

    Attributes
    ----------
    window : int
        Exchanges combined (NTP's clock filter keeps 8).
    drift_max : float
        Relative drift allowance between the clocks [s/s].
    """

    window: int = 8
    drift_max: float = DRIFT_MAX_DEFAULT

    def __post_init__(self) -> None:
        if not (isinstance(self.window, int) and 1 <= self.window <= 64):
            raise ValueError(f"ClockConfig.window must be an int in 1..64, got {self.window!r}")
        if not (math.isfinite(self.drift_max) and 0.0 <= self.drift_max < 0.01):
            raise ValueError(f"ClockConfig.drift_max must be in [0, 0.01), got "
                             f"{self.drift_max!r}")


@dataclass(frozen=True, slots=True)
class ClockState:
    """Recent exchanges as ``(t4_s, lo_s, hi_s)``: own receive time and the offset
    interval of that exchange [s]; oldest first. ``best``: the exchange whose interval,
    widened by the drift since, was narrowest when the newest one came (None before any),
    kept after it leaves the window."""

    samples: tuple[tuple[float, float, float], ...] = ()
    restarts: int = 0
    best: tuple[float, float, float] | None = None


@dataclass(frozen=True, slots=True)
class ClockEstimate:
    """``theta = peer clock - own clock`` lies in ``offset_s +- bound_s`` at ``t_s``.

    ``bound_s`` is infinite before the first exchange; ``samples`` counts the exchanges
    combined; ``consistent`` is False when the last exchange contradicted the window."""

    t_s: float
    offset_s: float
    bound_s: float
    samples: int
    consistent: bool = True

    def to_log(self) -> dict:
        return {"offset_s": self.offset_s, "bound_s": self.bound_s, "samples": self.samples,
                "consistent": self.consistent}


def exchange_interval(t1: float, t2: float, t3: float, t4: float) -> tuple[float, float]:
    """The offset interval ``[t3 - t4, t2 - t1]`` of one exchange; ValueError if the stamps
    cannot come from one (a reply before its request on either clock, or not finite)."""
    if not all(math.isfinite(x) for x in (t1, t2, t3, t4)):
        raise ValueError(f"clock stamps must be finite, got {(t1, t2, t3, t4)}")
    if t4 < t1 or t3 < t2:
        raise ValueError(f"clock stamps out of order: t1={t1} t4={t4} (own), "
                         f"t2={t2} t3={t3} (peer)")
    return t3 - t4, t2 - t1


def _width_at(cfg: ClockConfig, sample: tuple[float, float, float], t: float) -> float:
    t4, lo, hi = sample
    return hi - lo + 2.0 * cfg.drift_max * max(t - t4, 0.0)


def _with_best(samples: tuple, best: tuple | None) -> tuple:
    return samples if best is None or best in samples else (best, *samples)


def _window_interval(cfg: ClockConfig, samples: tuple, t: float) -> tuple[float, float]:
    lo, hi = -math.inf, math.inf
    for t4, s_lo, s_hi in samples:
        grow = cfg.drift_max * max(t - t4, 0.0)
        lo, hi = max(lo, s_lo - grow), min(hi, s_hi + grow)
    return lo, hi


def clock_observe(cfg: ClockConfig, st: ClockState, t1: float, t2: float, t3: float,
                  t4: float) -> ClockState:
    """``st`` with the exchange ``(t1, t2, t3, t4)`` added (ValueError on impossible stamps)."""
    lo, hi = exchange_interval(t1, t2, t3, t4)
    new = (t4, lo, hi)
    samples = (st.samples + (new,))[-cfg.window:]
    w_lo, w_hi = _window_interval(cfg, _with_best(samples, st.best), t4)
    if w_lo > w_hi:
        # A step or a drift beyond the allowance: the old intervals no longer hold.
        return ClockState((new,), st.restarts + 1, new)
    best = new if st.best is None or _width_at(cfg, new, t4) <= _width_at(
        cfg, st.best, t4) else st.best
    return ClockState(samples, st.restarts, best)


def clock_estimate(cfg: ClockConfig, st: ClockState, t: float,
                   restarts_seen: int | None = None) -> ClockEstimate:
    """The offset interval at ``t`` [s, own clock]: the intersection of the window and the
    best exchange, each widened by the drift since it was taken. ``restarts_seen``: the
    restart count the caller saw last; a higher one makes ``consistent`` False."""
    if not st.samples:
        return ClockEstimate(t, 0.0, math.inf, 0)
    lo, hi = _window_interval(cfg, _with_best(st.samples, st.best), t)
    consistent = restarts_seen is None or st.restarts <= restarts_seen
    return ClockEstimate(t, 0.5 * (lo + hi), 0.5 * (hi - lo), len(st.samples), consistent)
