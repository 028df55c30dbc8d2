"""Delay estimator D: the delay bound ``tau_max(d)`` of the link and its online refinement.

The thesis' delay estimator D (method.md section 5): from the largest distance ``d`` expected
over the next interval, the fade margin gives the Gilbert-Elliott chain of the link
(:mod:`onboard.units.channel_model`), the chain the distribution of the number of attempts ``N`` a
packet needs under ACK/retry, and that the delay

    ``tau = tau_c + (N - 1) Delta + T_succ``      (``tau = inf`` if ``N > M``: lost)

with ``Delta`` the retry spacing, ``T_succ`` the delay of the attempt that gets through and
``tau_c`` the computation delay. The bound ``tau_max = tau_c + (n_eps - 1) Delta + T_succ``,
``n_eps`` the least ``n <= M`` with ``P(N > n) <= epsilon``, gives
``P(tau > tau_max) <= epsilon``; it is infinite when even ``M`` attempts leave more than
``epsilon`` of the packets lost (no finite bound holds: the event generator must then plan
reactively). Between retries the chain advances ``Delta / T`` slots, ``P^(Delta/T)``.

:class:`DelayEstimator` recomputes the bound only on event (5): the distance has left the band
``[d_ref - delta_d, d_ref + delta_d]`` in which the statistics are taken as constant
(Assumption 8.1; the bound is evaluated at the band's far edge so it holds over the whole band),
the relative speed fell below half the one used (slower fading, longer bursts), or the online
loss statistics moved away from the ones used. The pure functions :func:`estimate`,
:func:`observe_attempt`, :func:`observe_round_trip` on :class:`EstimatorState` are the core;
the class only holds the state (``tests/test_delay.py`` pins the two together).

The channel maths is in :mod:`onboard.units.channel_model`, the channel file's dataclass in
:mod:`onboard.units.channel_params` and its loader in :func:`onboard.config.channels.load_channel`;
import each name from there.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import special
from scipy.optimize import minimize_scalar  # at import: its first import took 0.3 s in flight

from onboard.units.channel_model import (
    GilbertElliott,
    check_nonnegative,
    fade_margin_db,
    ge_params,
    pi_bad,
    received_power_dbm,
    rho_threshold,
)
from onboard.units.channel_params import ChannelParams

__all__ = [
    "DelayBound",
    "DelayEstimate",
    "DelayEstimator",
    "EstimatorConfig",
    "EstimatorState",
    "attempts_sf",
    "delay_bound",
    "estimate",
    "learned_offset_db",
    "resend_plan",
    "max_rate_bps",
    "mean_attempts",
    "observe_attempt",
    "observe_round_trip",
    "retry_chain",
    "tau_max",
    "tau_max_rate_based",
]


# ---------------------------------------------------------------------------------------------
# Attempt-count distribution under ACK/retry
# ---------------------------------------------------------------------------------------------


def _start(ge: GilbertElliott, pi0: tuple[float, float] | None) -> tuple[float, float]:
    if pi0 is None:
        return 1.0 - ge.pi_b, ge.pi_b
    g, b = float(pi0[0]), float(pi0[1])
    if not (g >= 0.0 and b >= 0.0 and abs(g + b - 1.0) <= 1e-9):
        raise ValueError(f"pi0 must be a distribution (Good, Bad) summing to 1, got {pi0!r}")
    return g, b


def _check_loss(e_g: float, e_b: float) -> None:
    if not (0.0 <= e_g <= 1.0 and 0.0 <= e_b <= 1.0):
        raise ValueError(f"e_g, e_b are loss probabilities in [0, 1], got {e_g!r}, {e_b!r}")


def attempts_sf(
    n: ArrayLike,
    ge: GilbertElliott,
    e_g: float = 0.0,
    e_b: float = 1.0,
    pi0: tuple[float, float] | None = None,
) -> NDArray[np.float64] | float:
    """Survival function ``P(N > n)`` of the number of attempts a packet needs.

    ``P(N > n) = pi0 D (P D)^(n-1) 1`` for ``n >= 1`` and 1 for ``n = 0``, with ``P`` the
    chain between consecutive attempts (:func:`retry_chain`) and ``D = diag(e_G, e_B)`` the
    per-state loss probabilities (threshold model: 0 and 1; then
    ``P(N > n) = pi_B (1 - r)^(n-1)``, pure Gilbert).

    Parameters
    ----------
    n : int or array_like of int
        Attempt counts, ``>= 0``.
    ge : GilbertElliott
        Chain per retry interval.
    e_g, e_b : float
        Loss probability of an attempt in Good and in Bad.
    pi0 : (float, float), optional
        State distribution (Good, Bad) at the first attempt; default stationary.

    Returns
    -------
    float or ndarray
        Same shape as ``n``.
    """
    _check_loss(e_g, e_b)
    n_arr = np.asarray(n)
    if n_arr.size and (np.any(n_arr < 0) or np.any(n_arr != np.round(n_arr))):
        raise ValueError(f"n must be integers >= 0, got {n!r}")
    n_max = int(n_arr.max()) if n_arr.size else 0
    sf = _sf_table(n_max, ge, e_g, e_b, _start(ge, pi0))
    out = sf[n_arr.astype(int)]
    return float(out) if out.ndim == 0 else out


def _sf_table(
    n_max: int, ge: GilbertElliott, e_g: float, e_b: float, pi0: tuple[float, float]
) -> NDArray[np.float64]:
    """``[P(N > 0), ..., P(N > n_max)]`` by the forward recursion (scalar maths: M is small)."""
    p, r = ge.p_gb, ge.p_bg
    x_g, x_b = pi0[0] * e_g, pi0[1] * e_b  # row vector pi0 D: lost on attempt 1, by state
    sf = [1.0]
    for _ in range(n_max):
        sf.append(x_g + x_b)
        # x <- x P D: move one retry interval, then lose again.
        x_g, x_b = (x_g * (1.0 - p) + x_b * r) * e_g, (x_g * p + x_b * (1.0 - r)) * e_b
    return np.array(sf)


def mean_attempts(
    ge: GilbertElliott,
    e_g: float = 0.0,
    e_b: float = 1.0,
    pi0: tuple[float, float] | None = None,
) -> float:
    """Mean number of attempts ``E[N] = pi0 (I - D P)^(-1) 1`` without a retry limit.

    Pure Gilbert (``e_G = 0``, ``e_B = 1``): ``E[N] = 1 + pi_B / r``. Infinite when a packet
    can be lost forever (``e_B = 1`` and ``r = 0`` with ``pi_B > 0``, or ``e_G = e_B = 1``).
    """
    _check_loss(e_g, e_b)
    g0, b0 = _start(ge, pi0)
    dp = np.diag([e_g, e_b]) @ ge.matrix()
    a = np.eye(2) - dp
    if abs(np.linalg.det(a)) < 1e-300:
        return math.inf
    return float(np.array([g0, b0]) @ np.linalg.solve(a, np.ones(2)))


# ---------------------------------------------------------------------------------------------
# The delay bound
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class DelayBound:
    """Delay statistics of one link geometry under ACK/retry.

    Attributes
    ----------
    tau_max_s : float
        ``tau_max`` [s] with ``P(tau > tau_max) <= epsilon``; ``inf`` when no ``n <= M``
        achieves it.
    tau_mean_s : float
        ``E[tau | delivered]`` [s].
    n_eps : int
        Attempts within which a packet arrives with probability ``>= 1 - epsilon``; 0 if none.
    p_loss : float
        ``P(N > M)``: probability that the packet is lost after all ``M`` attempts.
    ge_retry : GilbertElliott
        The chain between consecutive attempts used.
    """

    tau_max_s: float
    tau_mean_s: float
    n_eps: int
    p_loss: float
    ge_retry: GilbertElliott


def retry_chain(d_m: float, v_rel_mps: float, params: ChannelParams) -> GilbertElliott:
    """Chain between consecutive attempts: the per-slot chain advanced ``Delta / T`` slots."""
    return ge_params(d_m, v_rel_mps, params).advanced(params.retry_spacing_s / params.slot_s)


def fragment_spread_s(params: ChannelParams, fragments: int) -> float:
    """Extra time [s] a message of ``fragments`` radio packets of the MTU takes over one.

    With an air rate every further packet takes ``8 mtu / air_rate`` of air; with TDM only
    ``floor(W / airtime)`` fit the sender's window, and each further window costs a frame
    ``2 W``. Without an air rate the packets go back to back in slots of ``slot_s``.
    """
    if fragments <= 1:
        return 0.0
    if params.air_rate_bps <= 0.0:
        return (fragments - 1) * params.slot_s
    air = params.airtime_s(params.mtu_bytes)
    w = params.tdm_window_s
    if w <= 0.0:
        return (fragments - 1) * air
    per_window = max(int(w // air), 1)
    frames, rest = divmod(fragments - 1, per_window)
    return frames * 2.0 * w + rest * air


def bound_from_chain(
    ge_retry: GilbertElliott,
    params: ChannelParams,
    e_g: float = 0.0,
    e_b: float = 1.0,
    pi0: tuple[float, float] | None = None,
    fragments: int = 1,
) -> DelayBound:
    """:class:`DelayBound` of a per-retry chain with the ARQ timing of ``params``.

    ``fragments`` > 1: the bound of a message sent as that many packets, which arrives
    only when all do (union bound: each packet gets ``epsilon / fragments``, the message
    is lost with at most ``fragments P(N > M)``) and whose last packet leaves
    :func:`fragment_spread_s` after the first.
    """
    _check_loss(e_g, e_b)
    m = params.retry_limit
    sf = _sf_table(m, ge_retry, e_g, e_b, _start(ge_retry, pi0)).tolist()
    eps = params.epsilon / fragments
    n_eps = next((n for n in range(1, m + 1) if sf[n] <= eps), 0)
    base = params.tau_c_s + params.t_success_s + fragment_spread_s(params, fragments)
    delta = params.retry_spacing_s
    tau_max_s = base + (n_eps - 1) * delta if n_eps else math.inf
    delivered = 1.0 - sf[m]
    if delivered > 0.0:
        # E[N - 1 | N <= M] = sum_n (n - 1) P(N = n) / P(N <= M), P(N = n) = sf[n-1] - sf[n].
        mean_retries = sum((n - 1) * (sf[n - 1] - sf[n]) for n in range(2, m + 1)) / delivered
        tau_mean_s = base + mean_retries * delta
    else:
        tau_mean_s = math.inf
    return DelayBound(tau_max_s, tau_mean_s, n_eps, min(1.0, fragments * sf[m]), ge_retry)


def delay_bound(d_m: float, v_rel_mps: float, params: ChannelParams) -> DelayBound:
    """:class:`DelayBound` at distance ``d_m`` [m] and relative speed ``v_rel_mps`` [m/s]."""
    return bound_from_chain(retry_chain(d_m, v_rel_mps, params), params)


def tau_max(d_m: float, v_rel_mps: float, params: ChannelParams) -> float:
    """Delay bound ``tau_max(d)`` [s], ``P(tau > tau_max) <= epsilon``, ``tau_c`` included.

    Parameters
    ----------
    d_m : float
        Largest antenna distance expected over the interval [m].
    v_rel_mps : float
        Relative speed of the agents [m/s] (Doppler; floored at ``v_rel_floor_mps``).
    params : ChannelParams

    Returns
    -------
    float
        Seconds; ``inf`` when ``P(N > M) > epsilon`` (the link cannot meet ``epsilon``).
    """
    return delay_bound(d_m, v_rel_mps, params).tau_max_s


def max_rate_bps(d_m: float, params: ChannelParams) -> float:
    """Largest PHY rate ``R_max(d)`` [bit/s] available with probability ``>= 1 - epsilon``.

    The received power exceeds its ``epsilon``-quantile under Rice fading,
    ``P_r(d) + 20 log10(q_eps)`` with ``P(|h| < q_eps) = epsilon``, with probability
    ``1 - epsilon``; ``R_max`` is the fastest rate whose sensitivity that quantile meets
    (the authors' ``p_g(d) = P(R_s < sqrt(2 S_rs))`` with ``nu^2 = K V / (1 + K)``,
    ``sigma^2 = V / (2 (1 + K))``, ``V = P_r(d)``). 0 when no rate is available.
    """
    k = params.rice_k
    # P(|h| < q) = chndtr(2 (K+1) q^2; 2, 2K): invert for q^2.
    x_eps = float(special.chndtrix(params.epsilon, 2.0, 2.0 * k))
    q_eps_db = 10.0 * math.log10(x_eps / (2.0 * (k + 1.0)))
    p_eps_dbm = float(received_power_dbm(d_m, params)) + q_eps_db
    ok = [r for r, s in zip(params.rates_bps, params.rate_sensitivities_dbm, strict=True)
          if p_eps_dbm >= s]
    return max(ok) if ok else 0.0


def tau_max_rate_based(d_m: float, message_bits: float, params: ChannelParams) -> float:
    """The authors' bound ``tau_max = tau_c + M / R_max(d)`` [s] (Schwung & Lunze 2022).

    ``M`` = ``message_bits`` to send; ``R_max`` from :func:`max_rate_bps`. It assumes the rate
    adapts so that no retry is needed; the ARQ bound :func:`tau_max` instead fixes the rate
    and pays for fades with retries. ``docs/channel.md`` compares the two. ``inf`` when no
    rate is available at ``d_m``.
    """
    if not (math.isfinite(message_bits) and message_bits > 0):
        raise ValueError(f"message_bits must be > 0, got {message_bits!r}")
    rate = max_rate_bps(d_m, params)
    return params.tau_c_s + message_bits / rate if rate > 0.0 else math.inf


# ---------------------------------------------------------------------------------------------
# The estimator: pure core on a frozen state
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class EstimatorConfig:
    """Tuning of the online refinement (not channel physics, so not in the channel file).

    Attributes
    ----------
    forget_s : float
        Time constant [s] of the exponential forgetting of observations.
    prior_attempts : float
        Weight of the model's ``pi_B`` in first attempts (pseudo-count).
    prior_retries : float
        Weight of the model's per-retry ``r`` in retry pairs (pseudo-count).
    prior_rtts : float
        Weight of the model's mean round trip in observed round trips (pseudo-count).
    change_factor : float
        Recompute when the blended ``pi_B`` or ``r`` moves by more than this factor from the
        values of the last estimate (``> 1``) ...
    surprise_sigmas : float
        ... and the observed count is that many binomial standard deviations away from what
        the values of the last estimate predict (so that a handful of observations cannot
        trigger it by chance).
    speed_factor : float
        Recompute when the relative speed falls below ``v_ref / speed_factor`` (``> 1``).
    offset_prior_db : float
        Standard deviation [dB] of the Gaussian prior (mean 0) on the link-budget offset
        learned from distance-tagged attempts: how far the channel file may be off.
    offset_max_db : float
        Largest offset [dB] searched (the offset is ``>= 0``: observations only ever make
        the link worse than its file, as slow round trips only lengthen the bound).
    offset_change_db : float
        Recompute when the learned offset moved by more than this [dB] from the one in use
        (and the move is a ``surprise_sigmas`` surprise: twice the log-posterior ratio above
        ``surprise_sigmas^2``).
    offset_batch : int
        Distance-tagged attempts between two evaluations of the offset (each costs a
        bounded 1-D search, ~1 ms).
    message_fragments : int
        Radio packets of the largest message the bound must cover (an ``S_S`` above the
        radio's MTU goes in fragments: ``onboard.link.fragments``); 1: one packet.
    """

    forget_s: float = 60.0
    prior_attempts: float = 500.0
    prior_retries: float = 20.0
    prior_rtts: float = 20.0
    change_factor: float = 1.5
    speed_factor: float = 2.0
    surprise_sigmas: float = 3.0
    offset_prior_db: float = 6.0
    offset_max_db: float = 40.0
    offset_change_db: float = 1.0
    offset_batch: int = 10
    message_fragments: int = 1

    def __post_init__(self) -> None:
        for name in ("offset_batch", "message_fragments"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"EstimatorConfig.{name} must be an integer >= 1, got {v!r}")
        for name in ("forget_s", "prior_attempts", "prior_retries", "prior_rtts",
                     "surprise_sigmas", "offset_prior_db", "offset_max_db",
                     "offset_change_db"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"EstimatorConfig.{name} must be finite and > 0, got {v!r}")
        for name in ("change_factor", "speed_factor"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 1.0):
                raise ValueError(f"EstimatorConfig.{name} must be finite and > 1, got {v!r}")


@dataclass(frozen=True, slots=True)
class DelayEstimate:
    """Output of the delay estimator D at time ``t``.

    Attributes
    ----------
    t : float
        Time of the call [s] (the state keeps the estimate of the last recompute).
    d_ref_m : float
        Distance [m] at the last recompute (centre of the band).
    band_m : (float, float)
        ``(lo, hi)`` [m]: the estimate holds while ``lo <= d_max <= hi``; ``tau_max`` is
        evaluated at ``hi``.
    tau_max_s : float
        ``tau_max`` [s], ``inf`` if the link cannot meet ``epsilon``.
    tau_mean_s : float
        Mean delay of delivered packets [s].
    ge : GilbertElliott
        Chain between consecutive attempts used (model blended with observations).
    recomputed : bool
        True when this call recomputed (event type 5).
    reason : str
        Why it recomputed: ``"initial"``, ``"band_exit"``, ``"speed"``, ``"model_change"``;
        ``""`` when it did not.
    t_computed : float
        Time of the last recompute [s].
    v_ref_mps : float
        Relative speed used [m/s].
    p_loss : float
        Probability that a packet is lost after all attempts.
    latency_excess_s : float
        Added to the model's delays because observed round trips were slower [s].
    offset_db : float
        Link-budget offset [dB] learned from distance-tagged attempts and applied (extra
        path loss over the channel file's).
    tau_try_s : float
        Bound [s] on the delay of one try of a message that arrives: ``tau_max`` when it is
        finite, else the slowest delivery within the retry budget, ``tau_c + (M-1) Delta +
        T_succ``. The application resends after ``2 tau_try + latency`` (the article's
        resend at ``2 tau_max``).
    tries : int
        Tries (sends of the request, each answered with probability ``(1 - P(N > M))^2``)
        after which an answer has come with probability ``>= 1 - epsilon``; 1 when
        ``tau_max`` is finite.
    """

    t: float
    d_ref_m: float
    band_m: tuple[float, float]
    tau_max_s: float
    tau_mean_s: float
    ge: GilbertElliott
    recomputed: bool
    reason: str = ""
    t_computed: float = 0.0
    v_ref_mps: float = 0.0
    p_loss: float = 0.0
    latency_excess_s: float = 0.0
    offset_db: float = 0.0
    tau_try_s: float = math.nan
    tries: int = 1


#: Most application-level tries a bound counts (beyond, the link is as good as down: the
#: event generator relies on its contingency).
MAX_TRIES = 20


def resend_plan(bound: DelayBound, params: ChannelParams, excess_s: float = 0.0,
                fragments: int = 1) -> tuple[float, int]:
    """``(tau_try_s, tries)`` of a bound: see :class:`DelayEstimate`.

    With ``tau_max`` finite one try suffices. Otherwise each try (request and answer) gets
    through with ``q = (1 - P(N > M))^2`` (tries ``2 tau_try`` apart are taken as
    independent: a retry budget spans several coherence times) and ``tries`` is the least
    ``k`` with ``(1 - q)^k <= epsilon``, at most :data:`MAX_TRIES`.
    """
    if math.isfinite(bound.tau_max_s):
        return bound.tau_max_s + excess_s, 1
    tau_try = (params.tau_c_s + (params.retry_limit - 1) * params.retry_spacing_s
               + params.t_success_s + excess_s + fragment_spread_s(params, fragments))
    fail = 1.0 - (1.0 - bound.p_loss) ** 2
    if fail <= params.epsilon:
        return tau_try, 1
    if fail >= 1.0:
        return tau_try, MAX_TRIES
    return tau_try, min(MAX_TRIES, math.ceil(math.log(params.epsilon) / math.log(fail)))


@dataclass(frozen=True, slots=True)
class EstimatorState:
    """Everything the estimator remembers (frozen; the pure functions return new states).

    Weights are forgotten exponentially with ``forget_s``; ``*_w`` are weighted counts.
    """

    t_obs: float | None = None  # time the weights refer to [s]
    first_w: float = 0.0  # first attempts
    first_lost_w: float = 0.0  # ... of which lost (Bad at the first attempt)
    retry_w: float = 0.0  # retries that followed a lost attempt (pairs starting Bad)
    retry_ok_w: float = 0.0  # ... that got through (Bad -> Good over one retry interval)
    rtt_w: float = 0.0
    rtt_sum_s: float = 0.0
    t_last_attempt: float | None = None
    last_lost: bool = False
    current: DelayEstimate | None = None
    used_model: GilbertElliott | None = None  # model per-retry chain of ``current``
    used_pi_b: float = 0.0  # blended statistics of ``current``
    used_r: float = 0.0
    # First attempts tagged with the distance, per distance bin (bin index = round(d / bin
    # width), weight, lost weight): the learned link-budget offset generalises across them.
    bins: tuple[tuple[int, float, float], ...] = ()
    new_tagged: int = 0  # tagged attempts since the offset was last evaluated
    offset_db: float = 0.0  # last evaluated MAP offset [dB]


def _check_time(t: float) -> float:
    if isinstance(t, bool) or not isinstance(t, numbers.Real) or not math.isfinite(t):
        raise ValueError(f"t must be a finite time in s, got {t!r}")
    return float(t)


def _forgotten(state: EstimatorState, t: float, cfg: EstimatorConfig) -> EstimatorState:
    """Weights decayed to time ``t`` (never grown: an out-of-order ``t`` keeps them)."""
    if state.t_obs is None:
        return dataclasses.replace(state, t_obs=t)
    dt = t - state.t_obs
    if dt <= 0.0:
        return state
    f = math.exp(-dt / cfg.forget_s)
    return dataclasses.replace(
        state, t_obs=t, first_w=state.first_w * f, first_lost_w=state.first_lost_w * f,
        retry_w=state.retry_w * f, retry_ok_w=state.retry_ok_w * f,
        rtt_w=state.rtt_w * f, rtt_sum_s=state.rtt_sum_s * f,
        bins=tuple((k, w * f, lw * f) for k, w, lw in state.bins if w * f > _BIN_DROP_W),
    )


#: A distance bin whose forgotten weight fell below this is dropped (it no longer informs).
_BIN_DROP_W = 1e-3


def observe_attempt(
    state: EstimatorState,
    t: float,
    lost: bool,
    params: ChannelParams,
    cfg: EstimatorConfig = EstimatorConfig(),
    d_m: float | None = None,
) -> EstimatorState:
    """Count one transmission attempt seen by the sender (``lost``: no ACK in ``T_to``).

    An attempt within ``1.5 Delta`` after a lost one is a retry of the same packet: it counts
    towards ``r`` over one retry interval (threshold model: lost means Bad). Any other attempt
    is a first attempt and counts towards ``pi_B``. Those are exactly the two numbers of
    ``P(N > n) = pi_B (1 - r)^(n-1)``.

    With ``d_m`` (the distance [m] the sender believes the agents were apart), a first
    attempt is also counted in its distance bin (width ``distance_band_m``): from those the
    estimator learns a link-budget offset (:func:`learned_offset_db`) that moves the model's
    ``pi_B`` at every distance, instead of blending a distance-blind loss rate.
    """
    t = _check_time(t)
    if d_m is not None:
        d_m = check_nonnegative("d_m", d_m, "distance >= 0 m")
    s = _forgotten(state, t, cfg)
    lost_f = 1.0 if lost else 0.0
    is_retry = (
        s.t_last_attempt is not None
        and s.last_lost
        and 0.0 <= t - s.t_last_attempt <= 1.5 * params.retry_spacing_s
    )
    if is_retry:
        s = dataclasses.replace(s, retry_w=s.retry_w + 1.0, retry_ok_w=s.retry_ok_w + 1 - lost_f)
    else:
        s = dataclasses.replace(
            s, first_w=s.first_w + 1.0, first_lost_w=s.first_lost_w + lost_f
        )
        if d_m is not None:
            s = dataclasses.replace(s, bins=_add_to_bin(s.bins, round(d_m / params.distance_band_m),
                                                        lost_f),
                                    new_tagged=s.new_tagged + 1)
    return dataclasses.replace(s, t_last_attempt=t, last_lost=bool(lost))


def _add_to_bin(bins: tuple[tuple[int, float, float], ...], key: int, lost_f: float
                ) -> tuple[tuple[int, float, float], ...]:
    out = dict((k, (w, lw)) for k, w, lw in bins)
    w, lw = out.get(key, (0.0, 0.0))
    out[key] = (w + 1.0, lw + lost_f)
    return tuple(sorted((k, w, lw) for k, (w, lw) in out.items()))


def _log_posterior(offset_db: float, bins: tuple[tuple[int, float, float], ...],
                   params: ChannelParams, cfg: EstimatorConfig) -> float:
    """Weighted Bernoulli log-likelihood of the binned first attempts under the model with
    ``offset_db`` of extra path loss, plus the Gaussian prior on the offset."""
    d = np.array([max(k, 0.5) * params.distance_band_m for k, _, _ in bins])
    w = np.array([b[1] for b in bins])
    lw = np.array([b[2] for b in bins])
    f = np.asarray(fade_margin_db(d, params), dtype=float) - offset_db
    pb = np.clip(np.asarray(pi_bad(params.rice_k, rho_threshold(f)), dtype=float),
                 1e-12, 1.0 - 1e-12)
    ll = float(np.sum(lw * np.log(pb) + (w - lw) * np.log1p(-pb)))
    return ll - 0.5 * (offset_db / cfg.offset_prior_db) ** 2


def learned_offset_db(bins: tuple[tuple[int, float, float], ...], params: ChannelParams,
                      cfg: EstimatorConfig = EstimatorConfig()) -> float:
    """MAP link-budget offset [dB] in ``[0, offset_max_db]`` from binned first attempts.

    Each bin (centre ``k * distance_band_m``) holds forgotten counts of first attempts and
    of those lost; under the threshold model a first attempt is lost with the stationary
    ``pi_B(d)`` of the fade margin ``F(d) - offset``. The offset is the posterior mode with
    a Gaussian prior of sd ``offset_prior_db``: no data, or data that fits the file, gives
    0. The posterior is unimodal in practice (a monotone Bernoulli link); a bounded scalar
    search finds its mode.
    """
    if not bins:
        return 0.0
    res = minimize_scalar(lambda x: -_log_posterior(x, bins, params, cfg),
                          bounds=(0.0, cfg.offset_max_db), method="bounded",
                          options={"xatol": 0.05})
    best = float(res.x)
    # The bounded search never evaluates the bound itself: compare with 0 explicitly.
    if _log_posterior(0.0, bins, params, cfg) >= _log_posterior(best, bins, params, cfg):
        return 0.0
    return best


def _offset_changed(s: EstimatorState, new_db: float, used_db: float, params: ChannelParams,
                    cfg: EstimatorConfig) -> bool:
    """The offset moved by ``offset_change_db``: back towards the file (the evidence for the
    offset in use has been forgotten or contradicted), or away from it by a surprise."""
    if abs(new_db - used_db) <= cfg.offset_change_db:
        return False
    if new_db < used_db:
        return True
    gain = _log_posterior(new_db, s.bins, params, cfg) - _log_posterior(used_db, s.bins, params,
                                                                        cfg)
    return 2.0 * gain > cfg.surprise_sigmas ** 2


def _offset_params(params: ChannelParams, offset_db: float) -> ChannelParams:
    if offset_db == 0.0:
        return params
    return params.replace(path_loss_excess_db=min(params.path_loss_excess_db + offset_db, 80.0))


def observe_round_trip(
    state: EstimatorState,
    t: float,
    rtt_s: float,
    cfg: EstimatorConfig = EstimatorConfig(),
) -> EstimatorState:
    """Count one measured round trip ``rtt_s`` [s] (request sent to answer received)."""
    t = _check_time(t)
    if not (math.isfinite(rtt_s) and rtt_s >= 0.0):
        raise ValueError(f"rtt_s must be a finite duration >= 0 s, got {rtt_s!r}")
    s = _forgotten(state, t, cfg)
    return dataclasses.replace(s, rtt_w=s.rtt_w + 1.0, rtt_sum_s=s.rtt_sum_s + rtt_s)


def _blend(
    s: EstimatorState, model: GilbertElliott, cfg: EstimatorConfig
) -> tuple[float, float]:
    """(pi_B, r) of the model blended with the observations: Beta-prior posterior means."""
    pi_b = (cfg.prior_attempts * model.pi_b + s.first_lost_w) / (cfg.prior_attempts + s.first_w)
    r = (cfg.prior_retries * model.p_bg + s.retry_ok_w) / (cfg.prior_retries + s.retry_w)
    return pi_b, r


def _changed(
    blended: float, used: float, hits_w: float, n_w: float, cfg: EstimatorConfig
) -> bool:
    """Blended probability moved by ``change_factor`` and the hit count is a surprise for it."""
    lo, hi = min(blended, used), max(blended, used)
    moved = hi > cfg.change_factor * lo if lo > 0.0 else hi > 0.0
    # Binomial z-score of the (forgotten) hit count under the used probability; the +1 keeps
    # it finite for used = 0 or 1.
    sd = math.sqrt(n_w * used * (1.0 - used) + 1.0)
    return moved and abs(hits_w - n_w * used) > cfg.surprise_sigmas * sd


def estimate(
    state: EstimatorState,
    t: float,
    d_max_m: float,
    v_rel_mps: float,
    params: ChannelParams,
    cfg: EstimatorConfig = EstimatorConfig(),
) -> tuple[EstimatorState, DelayEstimate]:
    """The delay estimate at ``t`` for the largest expected distance ``d_max_m``.

    Parameters
    ----------
    state : EstimatorState
    t : float
        Present time [s].
    d_max_m : float
        Largest distance between the agents expected over the next interval [m].
    v_rel_mps : float
        Relative speed of the agents [m/s] (sets the fading rate).
    params : ChannelParams
    cfg : EstimatorConfig

    Returns
    -------
    (EstimatorState, DelayEstimate)
        The new state and the estimate; ``recomputed`` says whether event (5) fired.
    """
    t = _check_time(t)
    d_max_m = check_nonnegative("d_max_m", d_max_m, "distance >= 0 m")
    v_rel_mps = check_nonnegative("v_rel_mps", v_rel_mps, "speed >= 0 m/s")
    # Forgetting composes (exp(-a) exp(-b) = exp(-(a+b))), so the decayed weights are a view
    # for this call only and the state keeps its own time base: a call that does not
    # recompute returns the state unchanged, which keeps the per-step call cheap.
    has_obs = state.first_w > 0.0 or state.retry_w > 0.0 or state.rtt_w > 0.0
    s = _forgotten(state, t, cfg) if has_obs else state
    cur = s.current
    v_eff = max(float(v_rel_mps), params.v_rel_floor_mps)
    reason = ""
    offset_db = s.offset_db
    if s.new_tagged >= cfg.offset_batch or (cur is None and s.bins):
        offset_db = learned_offset_db(s.bins, params, cfg)
        state = s = dataclasses.replace(s, offset_db=offset_db, new_tagged=0)
    used_offset = cur.offset_db if cur is not None else 0.0
    if cur is None:
        reason = "initial"
    elif not cur.band_m[0] <= d_max_m <= cur.band_m[1]:
        reason = "band_exit"
    elif v_eff < cur.v_ref_mps / cfg.speed_factor:
        reason = "speed"
    elif s.bins and _offset_changed(s, offset_db, used_offset, params, cfg):
        reason = "model_change"
    elif s.first_w > 0.0 or s.retry_w > 0.0:
        assert s.used_model is not None
        pi_b, r = _blend(s, s.used_model, cfg)
        first_changed = not s.bins and _changed(pi_b, s.used_pi_b, s.first_lost_w, s.first_w,
                                                cfg)
        if first_changed or _changed(r, s.used_r, s.retry_ok_w, s.retry_w, cfg):
            reason = "model_change"
    if not reason:
        assert cur is not None
        return state, dataclasses.replace(cur, t=t, recomputed=False, reason="")
    if reason in ("initial", "band_exit"):
        d_ref, v_ref = float(d_max_m), v_eff
    else:
        assert cur is not None
        d_ref, v_ref = cur.d_ref_m, min(v_eff, cur.v_ref_mps)
    band = (max(0.0, d_ref - params.distance_band_m), d_ref + params.distance_band_m)
    model = retry_chain(band[1], v_ref, _offset_params(params, offset_db))
    pi_b, r = _blend(s, model, cfg)
    if s.bins:
        pi_b = model.pi_b  # the distance-tagged first attempts are in the offset already
    bound = bound_from_chain(GilbertElliott.from_pi_b(pi_b, r), params,
                             fragments=cfg.message_fragments)
    excess = _latency_excess(s, bound.tau_mean_s, cfg)
    tau_try, tries = resend_plan(bound, params, excess, cfg.message_fragments)
    est = DelayEstimate(
        t=t, d_ref_m=d_ref, band_m=band, tau_max_s=bound.tau_max_s + excess,
        tau_mean_s=bound.tau_mean_s + excess, ge=bound.ge_retry, recomputed=True,
        reason=reason, t_computed=t, v_ref_mps=v_ref, p_loss=bound.p_loss,
        latency_excess_s=excess, offset_db=offset_db, tau_try_s=tau_try, tries=tries,
    )
    return dataclasses.replace(
        state, current=est, used_model=model, used_pi_b=pi_b, used_r=r
    ), est


def _latency_excess(s: EstimatorState, tau_mean_s: float, cfg: EstimatorConfig) -> float:
    """Latency the model misses: half the excess of the blended mean round trip over the model's.

    A round trip is two one-way deliveries, mean ``2 E[tau]`` by the model. Only an excess is
    applied (the bound is never made smaller by fast round trips): it shifts the delay
    distribution by a fixed latency the model lacks (stack, queueing, a slower radio).
    """
    if s.rtt_w <= 0.0 or not math.isfinite(tau_mean_s):
        return 0.0
    model_rtt = 2.0 * tau_mean_s
    blended = (cfg.prior_rtts * model_rtt + s.rtt_sum_s) / (cfg.prior_rtts + s.rtt_w)
    return max(0.0, 0.5 * (blended - model_rtt))


class DelayEstimator:
    """Delay estimator D: holds an :class:`EstimatorState` and calls the pure functions.

    Parameters
    ----------
    params : ChannelParams
    config : EstimatorConfig, optional

    Examples
    --------
    >>> est = DelayEstimator(load_channel())
    >>> e = est.estimate(0.0, d_max_m=300.0, v_rel_mps=5.0)
    >>> e.recomputed, e.reason
    (True, 'initial')
    >>> est.estimate(0.1, d_max_m=305.0, v_rel_mps=5.0).recomputed  # inside the 10 m band
    False
    """

    def __init__(self, params: ChannelParams, config: EstimatorConfig | None = None) -> None:
        if not isinstance(params, ChannelParams):
            raise TypeError(f"params must be ChannelParams, got {type(params).__name__}")
        self.params = params
        self.config = config if config is not None else EstimatorConfig()
        self._state = EstimatorState()

    @property
    def state(self) -> EstimatorState:
        """The current state (frozen)."""
        return self._state

    def estimate(self, t: float, d_max_m: float, v_rel_mps: float) -> DelayEstimate:
        """See :func:`estimate`."""
        self._state, est = estimate(self._state, t, d_max_m, v_rel_mps, self.params, self.config)
        return est

    def observe_attempt(self, t: float, lost: bool, d_m: float | None = None) -> None:
        """See :func:`observe_attempt`."""
        self._state = observe_attempt(self._state, t, lost, self.params, self.config, d_m)

    def observe_round_trip(self, t: float, rtt_s: float) -> None:
        """See :func:`observe_round_trip`."""
        self._state = observe_round_trip(self._state, t, rtt_s, self.config)

    def snapshot(self) -> dict[str, Any]:
        """Fields for the ``/delay`` log topic (docs/run-folder.md); JSON-ready."""
        s, cur = self._state, self._state.current
        out: dict[str, Any] = {
            "first_attempts": s.first_w,
            "retries": s.retry_w,
            "loss_rate": (s.first_lost_w / s.first_w) if s.first_w > 0 else None,
            "rtt_s": (s.rtt_sum_s / s.rtt_w) if s.rtt_w > 0 else None,
        }
        if cur is not None:
            out.update(
                tau_max_s=cur.tau_max_s, tau_mean_s=cur.tau_mean_s, distance_m=cur.d_ref_m,
                band_lo_m=cur.band_m[0], band_hi_m=cur.band_m[1], v_ref_mps=cur.v_ref_mps,
                p_loss=cur.p_loss, pi_b=cur.ge.pi_b, r_retry=cur.ge.p_bg,
                latency_excess_s=cur.latency_excess_s, t_computed=cur.t_computed,
                reason=cur.reason, offset_db=cur.offset_db, tau_try_s=cur.tau_try_s,
                tries=cur.tries,
            )
        return out
