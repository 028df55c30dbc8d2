"""Delay bound and estimator D: closed forms, matrix references, Monte Carlo, event (5)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy import special

from onboard.config.channels import load_channel
from onboard.units.channel_model import (
    GilbertElliott,
    doppler_hz,
    fade_margin_db,
    pi_bad,
    received_power_dbm,
    rho_threshold,
)
from onboard.units.channel_params import ChannelParams
from onboard.units.delay import (
    DelayEstimator,
    EstimatorConfig,
    EstimatorState,
    attempts_sf,
    bound_from_chain,
    delay_bound,
    estimate,
    max_rate_bps,
    mean_attempts,
    observe_attempt,
    observe_round_trip,
    retry_chain,
    tau_max,
    tau_max_rate_based,
)

# Closed form vs recursion: the same algebra in double precision.
CLOSED_FORM_RTOL = 1e-12
# Monte Carlo comparisons: 4 binomial standard deviations (false alarm 6e-5 per comparison;
# the seed is fixed, so a pass is reproducible).
MC_SIGMAS = 4.0

PARAMS = load_channel()


def _simulate_attempts(ge: GilbertElliott, e_g: float, e_b: float, n_pkt: int, n_max: int,
                       rng: np.random.Generator) -> np.ndarray:
    """Attempts needed by independent packets (capped at n_max + 1), straight from the chain."""
    p = ge.matrix()
    bad = rng.random(n_pkt) < ge.pi_b
    need = np.full(n_pkt, n_max + 1)
    alive = np.ones(n_pkt, dtype=bool)
    for n in range(1, n_max + 1):
        if n > 1:
            u = rng.random(n_pkt)
            bad = np.where(bad, u < p[1, 1], u < p[0, 1])
        lost = rng.random(n_pkt) < np.where(bad, e_b, e_g)
        ok = alive & ~lost
        need[ok] = n
        alive &= lost
    return need


def _binomial_tol(p: float, n: int) -> float:
    return MC_SIGMAS * math.sqrt(max(p * (1 - p), 1.0 / n) / n)


# --------------------------------------------------------------------------- attempts


def test_pure_gilbert_closed_forms():
    ge = GilbertElliott.from_pi_b(0.05, 0.3)
    n = np.arange(1, 12)
    np.testing.assert_allclose(attempts_sf(n, ge), 0.05 * 0.7 ** (n - 1), rtol=CLOSED_FORM_RTOL)
    assert attempts_sf(0, ge) == 1.0
    assert mean_attempts(ge) == pytest.approx(1 + 0.05 / 0.3, rel=CLOSED_FORM_RTOL)


def test_attempts_sf_matches_matrix_product_reference():
    ge = GilbertElliott.from_pi_b(0.2, 0.25)
    e_g, e_b = 0.05, 0.9
    p, d = ge.matrix(), np.diag([e_g, e_b])
    pi0 = np.array([0.8, 0.2])
    ref = [1.0] + [float(pi0 @ d @ np.linalg.matrix_power(p @ d, n - 1) @ np.ones(2))
                   for n in range(1, 10)]
    np.testing.assert_allclose(attempts_sf(np.arange(10), ge, e_g, e_b), ref,
                               rtol=CLOSED_FORM_RTOL)
    # mean = sum of the survival function (truncated where it is negligible)
    tail = attempts_sf(np.arange(400), ge, e_g, e_b).sum()
    assert mean_attempts(ge, e_g, e_b) == pytest.approx(tail, rel=1e-9)


def test_attempts_against_monte_carlo():
    rng = np.random.default_rng(3)
    ge = GilbertElliott.from_pi_b(0.1, 0.35)
    e_g, e_b = 0.02, 1.0
    n_pkt, n_max = 400_000, 8
    need = _simulate_attempts(ge, e_g, e_b, n_pkt, n_max, rng)
    for n in range(1, n_max + 1):
        p = attempts_sf(n, ge, e_g, e_b)
        assert abs(np.mean(need > n) - p) < _binomial_tol(p, n_pkt), n
    # E[N] from the uncapped closed form: the cap at 9 cuts a tail of mass P(N > 8) ~ 1e-5
    m = mean_attempts(ge, e_g, e_b)
    sd = math.sqrt(np.var(need) / n_pkt)
    assert abs(np.mean(need) - m) < MC_SIGMAS * sd + attempts_sf(n_max, ge, e_g, e_b) * 10


def test_pi0_and_bad_inputs():
    ge = GilbertElliott.from_pi_b(0.1, 0.5)
    assert attempts_sf(1, ge, pi0=(1.0, 0.0)) == 0.0  # after an ACK in Good: first gets through
    with pytest.raises(ValueError, match="pi0"):
        attempts_sf(1, ge, pi0=(0.5, 0.6))
    with pytest.raises(ValueError, match="n must"):
        attempts_sf(-1, ge)
    with pytest.raises(ValueError, match="e_g"):
        attempts_sf(1, ge, e_g=2.0)
    assert mean_attempts(GilbertElliott(0.0, 0.0, 0.3)) == math.inf  # frozen in Bad


# --------------------------------------------------------------------------- tau_max


@pytest.mark.parametrize("d", [150.0, 300.0, 400.0, 500.0])
def test_tau_max_is_the_epsilon_quantile_of_the_attempt_law(d):
    p = PARAMS
    b = delay_bound(d, 5.0, p)
    ge = retry_chain(d, 5.0, p)
    sf = attempts_sf(np.arange(p.retry_limit + 1), ge)
    assert b.n_eps >= 1
    assert sf[b.n_eps] <= p.epsilon
    assert b.n_eps == 1 or sf[b.n_eps - 1] > p.epsilon
    assert b.tau_max_s == pytest.approx(
        p.tau_c_s + (b.n_eps - 1) * p.retry_spacing_s + p.t_success_s)
    # channel.md's closed form for the threshold model
    n_closed = 1 + math.ceil(math.log(p.epsilon / ge.pi_b) / math.log(1 - ge.p_bg))
    assert b.n_eps == max(1, n_closed)


def test_tau_max_increases_with_distance_and_is_infinite_past_the_retry_budget():
    taus = [tau_max(d, 5.0, PARAMS) for d in range(50, 800, 25)]
    assert all(b >= a for a, b in zip(taus, taus[1:], strict=False))
    assert taus[0] == pytest.approx(PARAMS.tau_c_s + PARAMS.t_success_s)
    assert taus[-1] == math.inf
    b = delay_bound(700.0, 5.0, PARAMS)
    assert b.n_eps == 0 and b.p_loss > PARAMS.epsilon


def test_tau_c_and_retry_spacing_enter_linearly():
    p0 = PARAMS
    base = tau_max(400.0, 5.0, p0)
    assert tau_max(400.0, 5.0, p0.replace(tau_c_s=p0.tau_c_s + 0.01)) == pytest.approx(base + 0.01)
    # Wider retry spacing: fewer retries needed (decorrelated) but each costs more.
    wide = delay_bound(400.0, 5.0, p0.replace(retry_spacing_s=0.02))
    assert wide.n_eps <= delay_bound(400.0, 5.0, p0).n_eps


def test_slower_fading_needs_more_retries():
    n = [delay_bound(450.0, v, PARAMS).n_eps or 99 for v in (20.0, 5.0, 1.0)]
    assert n[0] <= n[1] <= n[2] and n[0] < n[2]


def test_mean_delay_from_the_pmf():
    p = PARAMS
    b = delay_bound(500.0, 5.0, p)
    sf = attempts_sf(np.arange(p.retry_limit + 1), b.ge_retry)
    pmf = sf[:-1] - sf[1:]
    mean_n = np.dot(np.arange(1, p.retry_limit + 1), pmf) / (1 - sf[-1])
    assert b.tau_mean_s == pytest.approx(p.tau_c_s + p.t_success_s + (mean_n - 1)
                                         * p.retry_spacing_s, rel=1e-12)


def test_bound_from_chain_with_good_state_losses():
    ge = GilbertElliott.from_pi_b(0.01, 0.5)
    clean = bound_from_chain(ge, PARAMS)
    noisy = bound_from_chain(ge, PARAMS, e_g=0.3)
    assert noisy.tau_max_s > clean.tau_max_s and noisy.p_loss > clean.p_loss


# --------------------------------------------------------------------------- rate-based form


def test_rate_based_bound():
    p = PARAMS
    x = special.chndtrix(p.epsilon, 2, 2 * p.rice_k)
    q = math.sqrt(x / (2 * (p.rice_k + 1)))
    assert pi_bad(p.rice_k, q) == pytest.approx(p.epsilon, rel=1e-9)  # the epsilon-quantile
    # Short range: the top rate is available; the bound is tau_c + bits / 54 Mbit/s.
    assert max_rate_bps(5.0, p) == 54e6
    assert tau_max_rate_based(5.0, 800, p) == pytest.approx(p.tau_c_s + 800 / 54e6)
    # The rate falls with distance; beyond the 6 Mbit/s range no bound exists.
    rates = [max_rate_bps(d, p) for d in (10, 50, 100, 200, 400)]
    assert all(b <= a for a, b in zip(rates, rates[1:], strict=False))
    d_edge = 10 ** ((p.tx_power_dbm - 40.05 - p.sensitivity_dbm + 20 * math.log10(q)) / 20)
    assert max_rate_bps(d_edge * 0.99, p) == 6e6 and max_rate_bps(d_edge * 1.01, p) == 0.0
    assert tau_max_rate_based(d_edge * 1.01, 800, p) == math.inf
    assert received_power_dbm(d_edge, p) + 20 * math.log10(q) == pytest.approx(-82.0, abs=0.01)
    with pytest.raises(ValueError, match="message_bits"):
        tau_max_rate_based(10.0, 0, p)


# --------------------------------------------------------------------------- estimator


def test_estimator_recomputes_only_on_band_exit():
    est = DelayEstimator(PARAMS)
    first = est.estimate(0.0, 300.0, 5.0)
    assert first.recomputed and first.reason == "initial"
    assert first.band_m == (290.0, 310.0)
    # evaluated at the band's far edge: valid for every distance in the band
    assert first.tau_max_s == tau_max(310.0, 5.0, PARAMS)
    reasons = []
    d_path = [300, 305, 309.9, 290, 295, 310.5, 315, 320, 320.4, 280, 281]
    for i, d in enumerate(d_path):
        e = est.estimate(0.1 * (i + 1), float(d), 5.0 + 0.3 * math.sin(i))
        reasons.append(e.reason if e.recomputed else "")
    assert reasons == ["", "", "", "", "", "band_exit", "", "", "", "band_exit", ""]
    assert est.estimate(2.0, 281.0, 5.0).d_ref_m == 280.0


def test_estimator_recomputes_when_the_fading_slows():
    est = DelayEstimator(PARAMS)
    a = est.estimate(0.0, 450.0, 10.0)
    assert not est.estimate(0.1, 450.0, 6.0).recomputed  # faster than half: still conservative
    b = est.estimate(0.2, 450.0, 4.0)
    assert b.recomputed and b.reason == "speed" and b.v_ref_mps == 4.0
    assert b.tau_max_s >= a.tau_max_s


def _drive(est: DelayEstimator, rng, n_pkt: int, pi_b: float, r: float, t: float = 0.0):
    """Packets every 20 ms over a threshold-model link; returns (first, first lost, retries,
    retries through) counted exactly, for an independent blend reference."""
    n = [0, 0, 0, 0]
    for _ in range(n_pkt):
        t += 0.02
        lost = bool(rng.random() < pi_b)
        est.observe_attempt(t, lost)
        n[0] += 1
        n[1] += lost
        while lost:
            t += PARAMS.retry_spacing_s
            lost = bool(rng.random() >= r)
            est.observe_attempt(t, lost)
            n[2] += 1
            n[3] += not lost
    return t, n


NO_FORGETTING = EstimatorConfig(forget_s=1e12)


def test_estimator_learns_a_lossier_link_and_recomputes():
    est = DelayEstimator(PARAMS, NO_FORGETTING)
    e0 = est.estimate(0.0, 300.0, 5.0)
    model = retry_chain(310.0, 5.0, PARAMS)
    # The real link loses 5 % of first attempts (the model: 0.25 %), bursts of 2 retries.
    t, (n1, l1, n2, ok2) = _drive(est, np.random.default_rng(2), 3000, 0.05, 0.5)
    e1 = est.estimate(t, 300.0, 5.0)
    assert e1.recomputed and e1.reason == "model_change"
    assert e1.tau_max_s > e0.tau_max_s
    cfg = NO_FORGETTING
    pi_ref = (cfg.prior_attempts * model.pi_b + l1) / (cfg.prior_attempts + n1)
    r_ref = (cfg.prior_retries * model.p_bg + ok2) / (cfg.prior_retries + n2)
    assert e1.ge.pi_b == pytest.approx(pi_ref, rel=1e-9)
    assert e1.ge.p_bg == pytest.approx(r_ref, rel=1e-9)
    assert e1.tau_max_s == bound_from_chain(GilbertElliott.from_pi_b(pi_ref, r_ref),
                                            PARAMS).tau_max_s
    snap = est.snapshot()
    assert snap["loss_rate"] == pytest.approx(l1 / n1)
    assert snap["tau_max_s"] == e1.tau_max_s


@pytest.mark.parametrize("seed", range(5))
def test_estimator_fed_its_own_model_keeps_its_estimate(seed):
    est = DelayEstimator(PARAMS)
    est.estimate(0.0, 390.0, 5.0)
    model = retry_chain(400.0, 5.0, PARAMS)
    t, _ = _drive(est, np.random.default_rng(seed), 3000, model.pi_b, model.p_bg)
    assert not est.estimate(t, 390.0, 5.0).recomputed


def test_round_trips_slower_than_the_model_add_latency():
    est = DelayEstimator(PARAMS)
    e0 = est.estimate(0.0, 100.0, 5.0)
    for i in range(200):
        est.observe_round_trip(0.1 * i, 2 * e0.tau_mean_s + 0.010)  # 5 ms one-way unmodelled
    e1 = est.estimate(21.0, 150.0, 5.0)  # leave the band to recompute
    assert e1.latency_excess_s == pytest.approx(0.005 * 200 / 220, rel=0.05)
    assert e1.tau_max_s == pytest.approx(tau_max(160.0, 5.0, PARAMS) + e1.latency_excess_s)
    fast = DelayEstimator(PARAMS)
    fast.observe_round_trip(0.0, 1e-4)
    assert fast.estimate(0.0, 100.0, 5.0).latency_excess_s == 0.0  # never made smaller


def test_forgetting():
    cfg = EstimatorConfig(forget_s=10.0)
    s = observe_attempt(EstimatorState(), 0.0, True, PARAMS, cfg)
    s = observe_attempt(s, 10.0, False, PARAMS, cfg)
    assert s.first_w == pytest.approx(1 + math.exp(-1))
    assert s.first_lost_w == pytest.approx(math.exp(-1))


def test_class_is_the_pure_functions():
    """The class only holds the state: same inputs, same states (filterpy's procedure-form test)."""
    rng = np.random.default_rng(9)
    cls = DelayEstimator(PARAMS)
    state = EstimatorState()
    for i in range(300):
        t = 0.05 * i
        op = rng.integers(3)
        if op == 0:
            lost = bool(rng.random() < 0.2)
            cls.observe_attempt(t, lost)
            state = observe_attempt(state, t, lost, PARAMS)
        elif op == 1:
            rtt = float(rng.uniform(0.005, 0.05))
            cls.observe_round_trip(t, rtt)
            state = observe_round_trip(state, t, rtt)
        else:
            d, v = float(rng.uniform(50, 500)), float(rng.uniform(0, 10))
            e_cls = cls.estimate(t, d, v)
            state, e_fn = estimate(state, t, d, v, PARAMS)
            assert e_cls == e_fn
    assert cls.state == state


def test_estimator_is_pure_of_its_inputs():
    s0 = EstimatorState()
    s1, e1 = estimate(s0, 1.0, 300.0, 5.0, PARAMS)
    s2, e2 = estimate(s0, 1.0, 300.0, 5.0, PARAMS)
    assert e1 == e2 and s1 == s2 and s0 == EstimatorState()
    assert dataclasses.is_dataclass(e1)
    with pytest.raises(dataclasses.FrozenInstanceError):
        e1.tau_max_s = 0.0  # type: ignore[misc]


@pytest.mark.parametrize(
    ("kw", "match"),
    [({"t": math.nan}, "t must"), ({"d_max_m": -1.0}, "d_max_m"),
     ({"v_rel_mps": math.inf}, "v_rel_mps")],
)
def test_estimator_rejects_bad_input(kw, match):
    args = {"t": 0.0, "d_max_m": 100.0, "v_rel_mps": 1.0} | kw
    with pytest.raises(ValueError, match=match):
        DelayEstimator(PARAMS).estimate(**args)


def test_estimator_config_and_params_checked():
    with pytest.raises(ValueError, match="change_factor"):
        EstimatorConfig(change_factor=1.0)
    with pytest.raises(TypeError, match="ChannelParams"):
        DelayEstimator({"epsilon": 0.1})  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="rtt_s"):
        DelayEstimator(ChannelParams()).observe_round_trip(0.0, -1.0)


# --------------------------------------------------------------------------- non-Markov channel


def _jakes_losses(d: float, v: float, n_pkt: int, rng: np.random.Generator,
                  n_sin: int = 16) -> np.ndarray:
    """Loss of each attempt (n_pkt, M) on a Rice channel whose scatter is Zheng & Xiao's (2003)
    sum-of-sinusoids Clarke model: Jakes' Doppler spectrum, correlation J0 at every lag, not
    Markov. Attempts Delta apart from a random start; an independent channel per packet."""
    p = PARAMS
    k = p.rice_k
    mu, s = math.sqrt(k / (k + 1)), math.sqrt(1 / (k + 1))
    fd = doppler_hz(v, p.carrier_hz)
    rho = rho_threshold(float(fade_margin_db(d, p)))
    tt = rng.uniform(0, 100, (n_pkt, 1)) + np.arange(p.retry_limit) * p.retry_spacing_s
    m = np.arange(1, n_sin + 1)
    alpha = (2 * math.pi * m - math.pi + rng.uniform(-math.pi, math.pi, (n_pkt, 1))) / (4 * n_sin)
    parts = []
    for trig in (np.cos, np.sin):
        w = 2 * math.pi * fd * trig(alpha)[:, :, None]
        phase = rng.uniform(-math.pi, math.pi, (n_pkt, n_sin, 1))
        parts.append(np.cos(w * tt[:, None, :] + phase).sum(axis=1) * math.sqrt(2 / n_sin))
    z = (parts[0] + 1j * parts[1]) * s / math.sqrt(2)
    return np.abs(mu + z) < rho


@pytest.mark.parametrize(("d", "v"), [(450.0, 5.0), (450.0, 2.0), (400.0, 20.0)])
def test_markov_retry_model_is_conservative_on_a_jakes_channel(d, v):
    """The P^(Delta/T) chain between retries is an approximation; on a channel with the true
    Jakes correlation (fades have a typical length, the chain's tail is geometric) the
    attempt law lies below the model's at every n, so tau_max stays conservative.
    Measured at 450 m, 5 m/s: P(N>3) 3.9e-4 (Jakes) vs 4.2e-3 (model)."""
    n_pkt = 30_000
    lost = _jakes_losses(d, v, n_pkt, np.random.default_rng(int(d + v)))
    emp = np.cumprod(lost, axis=1).mean(axis=0)  # P(N > n), n = 1..M
    model = attempts_sf(np.arange(1, PARAMS.retry_limit + 1), retry_chain(d, v, PARAMS))
    assert abs(emp[0] - model[0]) < _binomial_tol(model[0], n_pkt)  # pi_B: same marginal
    assert np.all(emp <= model + np.array([_binomial_tol(m, n_pkt) for m in model]))
