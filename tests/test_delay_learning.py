"""The delay estimator learns from every attempt: a link worse than its channel file, that
degrades with distance and recovers, is tracked through a link-budget offset with forgetting.
"""

from __future__ import annotations

import numpy as np
import pytest

from onboard.config.channels import load_channel
from onboard.units.delay import (
    DelayEstimator,
    EstimatorConfig,
    EstimatorState,
    learned_offset_db,
    observe_attempt,
)
from sim_bridge.radio.channel_sim import GilbertElliottLink

FILE = load_channel()  # what the estimator is told: the optimistic default link
TRUE = load_channel("wifi_a2a")  # what the radio is: 14 dB more loss, K 6 dB
V_MPS = 1.0
PACKET_S = 0.1


def _fly(est: DelayEstimator | None, link: GilbertElliottLink, d_of_t, t0: float, t1: float,
         learn: bool = True):
    """Packets every 0.1 s at distance d(t); every attempt's outcome goes to the estimator
    (when ``learn``); the estimate is refreshed every second. Returns (t, d, tau_max) rows
    and the late share of packets against the bound in force."""
    rows, late, n = [], 0, 0
    e = est.estimate(t0, d_of_t(t0), V_MPS)
    for k in range(int(round((t1 - t0) / PACKET_S))):
        t = t0 + k * PACKET_S
        d = d_of_t(t)
        dl = link.transmit(t, d, V_MPS)
        if learn:
            for i in range(dl.attempts):
                lost = i < dl.attempts - 1 or not dl.delivered
                est.observe_attempt(t + i * FILE.retry_spacing_s, lost, d)
        n += 1
        late += dl.delay_s > e.tau_max_s
        if k % 10 == 0:
            e = est.estimate(t, d, V_MPS)
            rows.append((t, d, e.tau_max_s))
    return rows, late / n


def _triangle(t: float) -> float:
    """10 m -> 90 m -> 10 m over 400 s (0.4 m/s)."""
    return 10.0 + 80.0 * (1.0 - abs(t - 200.0) / 200.0)


def test_estimator_tracks_a_link_degrading_with_distance_and_recovering():
    link = GilbertElliottLink(TRUE, np.random.default_rng(4))
    learner = DelayEstimator(FILE)
    rows, late = _fly(learner, link, _triangle, 0.0, 400.0)
    blind = DelayEstimator(FILE)
    rows_blind, late_blind = _fly(blind, GilbertElliottLink(TRUE, np.random.default_rng(4)),
                                  _triangle, 0.0, 400.0, learn=False)
    tau = np.array([r[2] for r in rows])
    d = np.array([r[1] for r in rows])
    near_start, near_end = tau[(d < 20) & (np.arange(len(d)) < len(d) // 2)], tau[-5:]
    far = tau[d > 70]
    # Without the attempts the file's bound stays at one attempt (4.4 ms) all the way out.
    assert max(r[2] for r in rows_blind) == pytest.approx(FILE.tau_c_s + FILE.t_success_s)
    # With them, the bound grows with distance (>= 3x, up to inf where the link cannot meet
    # epsilon), and comes back to one attempt on the way in.
    assert np.min(far) >= 3.0 * np.max(near_start)
    assert np.all(near_end == pytest.approx(FILE.tau_c_s + FILE.t_success_s))
    # The learned offset explains the truth: 14 dB more loss (and a K of 6 dB, not 10,
    # which the offset absorbs: a few dB more).
    off = learner.snapshot()["offset_db"]
    assert 10.0 <= off <= 24.0, off
    # The bound in force is met far more often with learning (the blind estimator is late on
    # every packet that needed a retry).
    assert late < 0.5 * late_blind


def test_forgetting_brings_the_offset_back_when_the_link_recovers():
    """A bad spell (the wifi_a2a radio) at 60 m, then the link of the file again: with
    forget_s = 60 s the offset decays to the prior within a few minutes."""
    cfg = EstimatorConfig(forget_s=60.0)
    est = DelayEstimator(FILE, cfg)
    _fly(est, GilbertElliottLink(TRUE, np.random.default_rng(1)), lambda t: 60.0, 0.0, 120.0)
    bad = est.estimate(120.0, 60.0, V_MPS)
    assert bad.offset_db > 8.0 and bad.tau_max_s > 3.0 * (FILE.tau_c_s + FILE.t_success_s)
    _fly(est, GilbertElliottLink(FILE, np.random.default_rng(2)), lambda t: 60.0, 120.0, 600.0)
    good = est.estimate(600.0, 60.0, V_MPS)
    assert good.offset_db < 3.0
    assert good.tau_max_s == pytest.approx(FILE.tau_c_s + FILE.t_success_s)


@pytest.mark.parametrize("seed", range(3))
def test_attempts_that_fit_the_file_learn_no_offset(seed):
    """Fed the file's own link at 300 m (losses ~0.2 %), the offset stays 0 and the
    estimate is never recomputed for a model change."""
    est = DelayEstimator(FILE)
    link = GilbertElliottLink(FILE, np.random.default_rng(seed))
    rows, _ = _fly(est, link, lambda t: 300.0, 0.0, 200.0)
    assert est.state.current.reason == "initial"
    assert est.snapshot()["offset_db"] < 1.0


def test_learned_offset_is_the_posterior_mode():
    # 1000 first attempts at 50 m of which 10 % lost: the file says pi_B ~ 1e-6 there.
    s = EstimatorState()
    for i in range(1000):
        s = observe_attempt(s, 0.1 * i, i % 10 == 0, FILE, EstimatorConfig(forget_s=1e9),
                            d_m=50.0)
    off = learned_offset_db(s.bins, FILE, EstimatorConfig(forget_s=1e9))
    p = FILE.replace(path_loss_excess_db=off)
    from onboard.units.channel_model import ge_params

    # The prior pulls it a little below the likelihood's 10 %.
    assert 0.07 <= ge_params(50.0, V_MPS, p).pi_b <= 0.1
    assert learned_offset_db((), FILE) == 0.0


def test_the_formation_runs_its_delay_estimator_and_learns():
    """The formation's give-way asks its estimator (not a fixed 5 ms) and learns from the
    radio's attempts: lost attempts raise the bound it answers with."""
    from onboard.config.scenarios import load_scenario
    from onboard.units.build import build_units
    from onboard.units.interfaces import LinkAttempt, LocalState

    gw = build_units(load_scenario("formation"), "event", FILE, 0.2)["give_way"]
    w = gw.cfg.desired

    def step(t, inbox=()):
        return gw.step(t, LocalState(w.eval(t), w.eval(t, 1)), list(inbox))

    first = step(0.0).delay_estimate
    assert first.tau_max_s == pytest.approx(FILE.tau_c_s + FILE.t_success_s)
    # Half the first attempts lost for 30 s (the file says none at a few metres).
    for k in range(1, 300):
        t = 0.1 * k
        step(t, [LinkAttempt(t, k % 2 == 0)])
    later = step(30.0).delay_estimate
    assert later.offset_db > 10.0 and later.tau_max_s > 3.0 * first.tau_max_s
