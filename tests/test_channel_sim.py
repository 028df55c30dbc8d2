"""The sampled link against the analytic model it is meant to realise."""

from __future__ import annotations

import math

import numpy as np
import pytest

from onboard.config.channels import load_channel
from onboard.units.channel_model import GilbertElliott, ge_params
from onboard.units.delay import DelayEstimator, attempts_sf, delay_bound
from sim_bridge.radio.channel_sim import (
    Delivery,
    GilbertElliottLink,
    LinkState,
    LossOverride,
    transmit,
)

PARAMS = load_channel()
# Monte Carlo tolerance: 4 binomial standard deviations (seeded, so reproducible; a false
# alarm would have probability 6e-5 per comparison with a fresh seed).
MC_SIGMAS = 4.0
# Packets 1 s apart: the per-slot chain decorrelates as lambda^1000 ~ 1e-100, so packets are
# independent and binomial tolerances hold.
INDEPENDENT_SPACING_S = 1.0


def _tol(p: float, n: int) -> float:
    return MC_SIGMAS * math.sqrt(max(p * (1 - p), 1.0 / n) / n)


def _send(link: GilbertElliottLink, n: int, d: float, v: float, dt: float) -> list[Delivery]:
    return [link.transmit(i * dt, d, v) for i in range(n)]


@pytest.mark.parametrize("d", [300.0, 450.0, 560.0])
def test_sampled_attempts_loss_and_delay_match_the_model(d):
    n = 60_000
    link = GilbertElliottLink(PARAMS, np.random.default_rng(int(d)))
    out = _send(link, n, d, 5.0, INDEPENDENT_SPACING_S)
    attempts = np.array([o.attempts for o in out])
    delivered = np.array([o.delivered for o in out])
    bound = delay_bound(d, 5.0, PARAMS)
    sf = attempts_sf(np.arange(PARAMS.retry_limit + 1), bound.ge_retry)
    for k in (1, 2, 3):
        assert abs(np.mean(attempts > k) - sf[k]) < _tol(sf[k], n), k
    loss = 1.0 - delivered.mean()
    assert abs(loss - bound.p_loss) < _tol(bound.p_loss, n)
    delays = np.array([o.delay_s for o in out if o.delivered])
    assert np.all(np.isinf([o.delay_s for o in out if not o.delivered]))
    # mean delay: CLT on the delivered packets
    sd = delays.std() / math.sqrt(delays.size)
    assert abs(delays.mean() - bound.tau_mean_s) < MC_SIGMAS * sd + 1e-12
    # delays lie on the ARQ grid tau_c + T_succ + (N - 1) Delta
    grid = (delays - PARAMS.tau_c_s - PARAMS.t_success_s) / PARAMS.retry_spacing_s
    np.testing.assert_allclose(grid, np.round(grid), atol=1e-9)


@pytest.mark.parametrize("d", [150.0, 300.0, 400.0, 500.0])
def test_share_later_than_tau_max_is_at_most_epsilon(d):
    n = 50_000
    link = GilbertElliottLink(PARAMS, np.random.default_rng(7 + int(d)))
    bound = delay_bound(d, 5.0, PARAMS)
    late = sum(o.delay_s > bound.tau_max_s for o in _send(link, n, d, 5.0, 0.05))
    # P(late) is bounded by epsilon in the model; the sample may exceed it by noise only.
    assert late / n <= PARAMS.epsilon + _tol(PARAMS.epsilon, n)


def test_share_late_against_the_estimator_on_moving_agents():
    """Agents drifting apart and back (100-540 m, 5 m/s), packets every 20 ms, the bound from
    DelayEstimator on the exact current distance: late share <= epsilon + tolerance."""
    n_late = n_pkt = 0
    for seed in range(6):
        rng = np.random.default_rng(100 + seed)
        link = GilbertElliottLink(PARAMS, rng)
        est = DelayEstimator(PARAMS)
        t = 0.0
        while t < 176.0:
            d = 320.0 + 220.0 * math.sin(2 * math.pi * t / 176.0 + seed)
            tau = est.estimate(t, d, 5.0).tau_max_s
            n_late += link.transmit(t, d, 5.0).delay_s > tau
            n_pkt += 1
            t += 0.02
    # Packets 20 ms apart: lambda^20 ~ 0.005, practically independent; binomial tolerance.
    assert n_late / n_pkt <= PARAMS.epsilon + _tol(PARAMS.epsilon, n_pkt)


def test_markov_state_carries_between_packets():
    # One attempt per packet, one slot apart: P(lost | last lost) = 1 - p_BG of the slot chain.
    p = PARAMS.replace(retry_limit=1)
    d, v = 500.0, 5.0
    ge = ge_params(d, v, p)
    link = GilbertElliottLink(p, np.random.default_rng(4))
    lost = np.array([not o.delivered for o in _send(link, 200_000, d, v, p.slot_s)])
    n_pairs = int(lost[:-1].sum())
    stay = np.mean(lost[1:][lost[:-1]])
    assert abs(stay - (1 - ge.p_bg)) < _tol(1 - ge.p_bg, n_pairs)
    assert abs(lost.mean() - ge.pi_b) < 0.1 * ge.pi_b  # correlated samples: loose, 10 %


def _runs(lost: np.ndarray) -> np.ndarray:
    edges = np.diff(np.concatenate(([0], lost.astype(int), [0])))
    return np.nonzero(edges == -1)[0] - np.nonzero(edges == 1)[0]


@pytest.mark.parametrize("replace", [True, False])
def test_loss_override_rate_and_burst_length(replace):
    p = PARAMS.replace(retry_limit=1)
    ov = LossOverride(p_loss=0.5, mean_burst_len=3.0, replace=replace)
    link = GilbertElliottLink(p, np.random.default_rng(8), override=ov)
    # 50 m: the physical channel loses ~1e-8 of attempts, so both modes show the override.
    lost = np.array([not o.delivered for o in _send(link, 100_000, 50.0, 5.0, 0.02)])
    runs = _runs(lost)
    # Bursts of a GE chain are geometric: mean 3, sd sqrt(6); ~17k bursts.
    assert abs(runs.mean() - 3.0) < MC_SIGMAS * math.sqrt(6.0 / runs.size)
    # Correlated samples (mean burst 3): the variance of the mean is ~ (1+lambda)/(1-lambda)
    # = 5 times binomial, lambda = 1 - p - r = 1/3.
    assert abs(lost.mean() - 0.5) < MC_SIGMAS * math.sqrt(5 * 0.25 / lost.size)


def test_override_replace_ignores_the_physical_channel():
    far = 2000.0  # physical channel: lost practically always
    ov = LossOverride(p_loss=0.0, mean_burst_len=1.0, replace=True)
    link = GilbertElliottLink(PARAMS, np.random.default_rng(1), override=ov)
    assert all(o.delivered and o.attempts == 1 for o in _send(link, 100, far, 5.0, 0.1))
    ov_extra = LossOverride(p_loss=0.0, mean_burst_len=1.0, replace=False)
    link2 = GilbertElliottLink(PARAMS, np.random.default_rng(1), override=ov_extra)
    assert not any(o.delivered for o in _send(link2, 100, far, 5.0, 0.1))


def test_extra_and_computation_delay():
    kw = {"distance_resolution_m": 0.0}
    a = GilbertElliottLink(PARAMS, np.random.default_rng(3), **kw)
    b = GilbertElliottLink(PARAMS, np.random.default_rng(3), extra_delay_s=0.05,
                           include_computation_delay=False, **kw)
    for i in range(200):
        da, db = a.transmit(0.3 * i, 450.0, 5.0), b.transmit(0.3 * i, 450.0, 5.0)
        assert da.attempts == db.attempts
        if da.delivered:
            assert db.delay_s == pytest.approx(da.delay_s + 0.05 - PARAMS.tau_c_s)


def test_deterministic_by_seed_and_class_is_the_pure_function():
    p = PARAMS.replace(ge_model="lcr")  # a new chain at every packet: the cheap form

    def run(seed):
        link = GilbertElliottLink(p, np.random.default_rng(seed), distance_resolution_m=0)
        return [link.transmit(0.013 * i, 400 + 50 * math.sin(i / 50), 3.0) for i in range(2000)]

    assert run(5) == run(5)
    assert run(5) != run(6)
    rng = np.random.default_rng(5)
    state = LinkState()
    ref = run(5)
    for i, expected in enumerate(ref):
        d = 400 + 50 * math.sin(i / 50)
        state, got = transmit(state, 0.013 * i, ge_params(d, 3.0, p), p, rng)
        assert got == expected


def test_overlapping_transmissions_share_the_fade():
    # A packet sent while an earlier one is still retrying through a Bad spell samples the
    # channel at its own time, next to the earlier attempts: it meets the same fade. (Before,
    # it took the earlier packet's end state, from the future and usually Good: D measured
    # 4.5 % loss against the model's 17.6 % at 4 ms spacing.) Slow chain: a Bad spell lasts
    # 1 / r = 100 slots, so half a slot away the state is still Bad with P ~ 0.995.
    ge = GilbertElliott.from_pi_b(0.01, 0.01)
    busy = LinkState(samples=((10.0, True),))
    lost_first = 0
    for seed in range(50):
        state, out = transmit(busy, 10.0 - 0.5 * PARAMS.slot_s, ge, PARAMS,
                              np.random.default_rng(seed))
        lost_first += out.attempts >= 2
        assert state.t_s >= 10.0  # history keeps the latest sample
        assert list(state.samples) == sorted(state.samples)
    assert lost_first >= 45
    # long after (>> 1/(p+r) slots) the state is re-drawn from the chain: mostly Good
    firsts = [transmit(busy, 20.0, ge, PARAMS, np.random.default_rng(s))[1].attempts == 1
              for s in range(50)]
    assert sum(firsts) >= 45


def test_back_to_back_packets_keep_the_marginal_loss():
    # Packets 4 ms apart overlap each other's retries. Each one's marginal loss must still be
    # the model's (correlation changes the variance, not the mean). Tolerance: 25 % relative,
    # since neighbouring packets share fades (effective sample size ~ packets / burst length).
    d_m, v_mps = 900.0, 30.0
    bound = delay_bound(d_m, v_mps, PARAMS)
    link = GilbertElliottLink(PARAMS, np.random.default_rng(11))
    n = 20000
    lost = sum(not link.transmit(0.004 * i, d_m, v_mps).delivered for i in range(n))
    assert bound.p_loss > 0.05  # the geometry is lossy enough to test anything
    assert abs(lost / n - bound.p_loss) <= 0.25 * bound.p_loss


def test_bad_inputs():
    with pytest.raises(TypeError, match="Generator"):
        GilbertElliottLink(PARAMS, np.random.RandomState(0))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="extra_delay_s"):
        GilbertElliottLink(PARAMS, np.random.default_rng(0), extra_delay_s=-1.0)
    with pytest.raises(ValueError, match="p_loss"):
        LossOverride(p_loss=1.0, mean_burst_len=5.0)
    with pytest.raises(ValueError, match="mean_burst_len"):
        LossOverride(p_loss=0.9, mean_burst_len=2.0)  # needs >= 9
    link = GilbertElliottLink(PARAMS, np.random.default_rng(0))
    with pytest.raises(ValueError, match="d_m"):
        link.transmit(0.0, -5.0, 1.0)
    with pytest.raises(ValueError, match="t must"):
        link.transmit(math.nan, 5.0, 1.0)
