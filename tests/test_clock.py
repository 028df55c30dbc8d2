"""The clock-offset estimator (onboard/units/clock.py) against clocks simulated here.

The reference is independent of the estimator: two clocks (own = true time, peer = true
time + offset + drift * time), one-way delays drawn per direction (asymmetric), stamps
read off those clocks. The estimator must contain the true offset at every instant, and
its bound must not exceed what one exchange can know (half the round trip minus
processing) plus the drift allowance.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from onboard.units.clock import (
    ClockConfig,
    ClockState,
    clock_estimate,
    clock_observe,
    exchange_interval,
)


def _exchanges(rng, offset_s, drift, n, up_s, down_s, t0=10.0, period_s=0.2):
    """``n`` exchanges ``(t1, t2, t3, t4)`` between own clock (true time) and a peer clock
    ``t + offset + drift * t``; delays uniform in the given ranges [s]."""
    peer = lambda t: t + offset_s + drift * t  # noqa: E731
    out = []
    for k in range(n):
        t1 = t0 + k * period_s
        a = t1 + rng.uniform(*up_s)          # true arrival at the peer
        b = a + rng.uniform(0.001, 0.02)     # peer's processing
        t4 = b + rng.uniform(*down_s)
        out.append((t1, peer(a), peer(b), t4))
    return out, peer


@pytest.mark.parametrize("offset_s", [0.0, 0.37, -2.5, 1234.5])
@pytest.mark.parametrize("up_s, down_s", [((0.005, 0.01), (0.005, 0.01)),
                                          ((0.001, 0.002), (0.05, 0.2)),    # slow back
                                          ((0.08, 0.3), (0.001, 0.003))])   # slow out
def test_true_offset_is_inside_the_bound_at_every_exchange(offset_s, up_s, down_s):
    rng = np.random.default_rng(7)
    drift = 3e-5  # within the 1e-4 allowance
    cfg = ClockConfig()
    st = ClockState()
    ex, peer = _exchanges(rng, offset_s, drift, 40, up_s, down_s)
    for t1, t2, t3, t4 in ex:
        st = clock_observe(cfg, st, t1, t2, t3, t4)
        for t in (t4, t4 + 0.5, t4 + 30.0):  # also later, as the drift allowance grows
            est = clock_estimate(cfg, st, t)
            true = peer(t) - t
            # 1e-9: float rounding of sums of stamps near 1e3 s
            assert abs(est.offset_s - true) <= est.bound_s + 1e-9
    one = min(0.5 * ((t4 - t1) - (t3 - t2)) for t1, t2, t3, t4 in ex[-cfg.window:])
    # The window is never worse than its best exchange (plus its drift since then).
    assert clock_estimate(cfg, st, ex[-1][3]).bound_s <= one + cfg.drift_max * 2.0
    assert st.restarts == 0


def test_asymmetry_is_covered_by_the_bound_not_removed():
    # All delay one way: the midpoint is off by half the round trip, the bound says so.
    st = clock_observe(ClockConfig(), ClockState(), 0.0, 0.1, 0.1, 0.1)  # theta = 0
    est = clock_estimate(ClockConfig(), st, 0.1)
    assert est.offset_s == pytest.approx(0.05) and est.bound_s == pytest.approx(0.05)


def test_bound_grows_with_age_at_the_drift_allowance():
    cfg = ClockConfig(drift_max=1e-4)
    st = clock_observe(cfg, ClockState(), 0.0, 5.004, 5.005, 0.01)
    b0 = clock_estimate(cfg, st, 0.01).bound_s
    assert clock_estimate(cfg, st, 100.01).bound_s == pytest.approx(b0 + 1e-2)


def test_no_exchange_means_an_unbounded_offset():
    est = clock_estimate(ClockConfig(), ClockState(), 3.0)
    assert math.isinf(est.bound_s) and est.samples == 0


def test_a_clock_step_restarts_the_window():
    cfg = ClockConfig()
    st = ClockState()
    for k in range(5):
        t = float(k)
        st = clock_observe(cfg, st, t, t + 1.005, t + 1.006, t + 0.011)  # theta ~ 1 s
    st = clock_observe(cfg, st, 5.0, 7.005, 7.006, 5.011)  # the peer clock stepped 1 s
    assert st.restarts == 1 and len(st.samples) == 1
    est = clock_estimate(cfg, st, 5.011, restarts_seen=0)
    assert not est.consistent and abs(est.offset_s - 2.0) <= est.bound_s


@pytest.mark.parametrize("stamps", [(1.0, 2.0, 3.0, 0.5), (0.0, 2.0, 1.0, 1.0),
                                    (0.0, math.nan, 1.0, 1.0)])
def test_impossible_stamps_are_refused(stamps):
    with pytest.raises(ValueError, match="clock stamps"):
        exchange_interval(*stamps)


def test_drift_within_the_allowance_stays_inside_the_bound_long_after_the_last_exchange():
    # Fast exchanges (bound ~1 ms) on clocks drifting at 95 ppm: a minute later the offset
    # has moved 5.7 ms, which only the drift allowance (100 ppm) covers.
    rng = np.random.default_rng(3)
    cfg = ClockConfig()
    st = ClockState()
    ex, peer = _exchanges(rng, 0.5, 9.5e-5, 8, (0.0005, 0.001), (0.0005, 0.001))
    for t1, t2, t3, t4 in ex:
        st = clock_observe(cfg, st, t1, t2, t3, t4)
    for dt in (0.0, 10.0, 60.0, 600.0):
        t = ex[-1][3] + dt
        est = clock_estimate(cfg, st, t)
        assert abs(est.offset_s - (peer(t) - t)) <= est.bound_s + 1e-9


def test_the_best_exchange_bounds_the_offset_after_many_slow_ones():
    # NTP's rule, kept soundly: one fast exchange (round trip 20 ms), then twenty slow ones
    # (retries and queues: 0.2-0.6 s each way, more than the 8-exchange window holds). The
    # bound stays half the fast round trip plus the drift since, and holds the true offset.
    rng = np.random.default_rng(11)
    cfg = ClockConfig()
    fast, peer = _exchanges(rng, 0.8, 5e-5, 1, (0.009, 0.0095), (0.009, 0.0095))
    slow, _ = _exchanges(rng, 0.8, 5e-5, 20, (0.2, 0.6), (0.2, 0.6), t0=12.0)
    st = ClockState()
    for stamps in fast + slow:
        st = clock_observe(cfg, st, *stamps)
    t1, t2, t3, t4 = fast[0]
    t = slow[-1][3]
    est = clock_estimate(cfg, st, t)
    best = 0.5 * ((t4 - t1) - (t3 - t2))
    assert est.bound_s <= best + cfg.drift_max * (t - t4) + 1e-12
    assert est.bound_s < 0.02  # the slow exchanges alone know it to 0.2 s at best
    assert abs(est.offset_s - (peer(t) - t)) <= est.bound_s + 1e-9
    assert st.restarts == 0
