"""Channel model of the inter-agent radio link: path loss, Rice fading, Gilbert-Elliott chain.

The link is the thesis' unreliable network (Problem 1.1, Part IV). A packet is lost while the
normalised Rice envelope ``|h|`` of the channel is below the threshold ``rho`` set by the fade
margin (threshold model, Zorzi, Rao & Milstein 1998): loss probability ``e_G = 0`` in the Good
state, ``e_B = 1`` in Bad. Sampled once per slot of length ``T`` (``slot_s``), the Good/Bad
process is approximated by a two-state Markov chain (Gilbert-Elliott) with per-slot
transition probabilities ``p = p_GB`` and ``r = p_BG`` and stationary ``pi_B = p / (p + r)``.

Chain of computations (``docs/channel.md`` has the formulas and the worked example)::

    d --path_loss_db--> PL(d) --fade_margin_db--> F(d) --rho_threshold--> rho
    (K, rho) --pi_bad--> pi_B ;  (K, rho, f_D) --level_crossing_rate--> N_R
    (pi_B, N_R, T) --ge_params_lcr--> GilbertElliott     (valid for f_D T <~ 0.02)
    (K, rho, J0(2 pi f_D T)) --ge_params_exact--> GilbertElliott   (any f_D T)

The channel file's dataclass :class:`ChannelParams` is in :mod:`onboard.units.channel_params`;
the file is read by :func:`onboard.config.channels.load_channel`. Every function here is pure:
parameters in, numbers out; no clock, file or RNG. The attempt-count
distribution and the delay bound built on this chain are in :mod:`onboard.units.delay`.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import special

from onboard.units.channel_params import (
    SPEED_OF_LIGHT_MPS,
    ChannelParams,
)

__all__ = [
    "GilbertElliott",
    "bad_to_good_joint",
    "check_nonnegative",
    "doppler_hz",
    "fade_margin_db",
    "ge_params",
    "ge_params_exact",
    "ge_params_lcr",
    "level_crossing_rate",
    "marcum_q1",
    "path_loss_db",
    "pi_bad",
    "received_power_dbm",
    "rho_threshold",
]


def check_nonnegative(name: str, value: Any, what: str = "number") -> float:
    """``value`` as a float if it is a finite real ``>= 0`` (numpy scalars too), else ValueError.

    ``what`` completes the message, e.g. ``"distance >= 0 m"``.
    """
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name} must be a finite {what}, got {value!r}")
    v = float(value)
    if not (math.isfinite(v) and v >= 0.0):
        raise ValueError(f"{name} must be a finite {what}, got {value!r}")
    return v


# ---------------------------------------------------------------------------------------------
# Gilbert-Elliott chain
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class GilbertElliott:
    """Two-state Markov chain Good/Bad per step (one slot, or one retry interval).

    Parameters
    ----------
    p_gb : float
        ``p``: probability Good -> Bad in one step, in [0, 1].
    p_bg : float
        ``r``: probability Bad -> Good in one step, in [0, 1]; ``1 / r`` is the mean Bad
        sojourn in steps.
    pi_b : float
        Stationary Bad probability ``pi_B``, in [0, 1]. Equals ``p / (p + r)`` when
        ``p + r > 0``; it is carried explicitly because a frozen channel (``f_D = 0``,
        ``p = r = 0``) still has a Bad probability.

    Notes
    -----
    Transition matrix (rows from, columns to; state order Good, Bad)::

        P = [[1 - p, p],
             [r, 1 - r]]
    """

    p_gb: float
    p_bg: float
    pi_b: float

    def __post_init__(self) -> None:
        for name in ("p_gb", "p_bg", "pi_b"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0.0 <= v <= 1.0):
                raise ValueError(f"GilbertElliott.{name} must be in [0, 1], got {v!r}")
        s = self.p_gb + self.p_bg
        # 1e-9 absolute: the constructors below derive pi_b and p from each other in double
        # precision; anything larger is an inconsistent hand-made chain.
        if s > 0.0 and abs(self.p_gb / s - self.pi_b) > 1e-9:
            raise ValueError(
                f"GilbertElliott.pi_b={self.pi_b!r} is not p_gb/(p_gb+p_bg)={self.p_gb / s!r}"
            )

    @classmethod
    def from_pi_b(cls, pi_b: float, p_bg: float) -> GilbertElliott:
        """Chain with stationary Bad probability ``pi_b`` and exit rate ``r = p_bg``.

        ``p = r pi_B / (1 - pi_B)`` follows from stationarity; it is clipped to 1, in which
        case ``r`` is reduced so that ``pi_B`` still holds (bursts then as short as possible).
        """
        if not 0.0 <= pi_b <= 1.0:
            raise ValueError(f"pi_b must be in [0, 1], got {pi_b!r}")
        if not 0.0 <= p_bg <= 1.0:
            raise ValueError(f"p_bg must be in [0, 1], got {p_bg!r}")
        if pi_b >= 1.0:
            return cls(1.0 if p_bg > 0 else 0.0, 0.0, 1.0)
        p = p_bg * pi_b / (1.0 - pi_b)
        if p > 1.0:
            p, p_bg = 1.0, (1.0 - pi_b) / pi_b
        if p + p_bg > 0.0:
            pi_b = p / (p + p_bg)
        return cls(p, p_bg, pi_b)

    @property
    def eigenvalue(self) -> float:
        """Second eigenvalue ``lambda = 1 - p - r`` of ``P``: the per-step state correlation."""
        return 1.0 - self.p_gb - self.p_bg

    @property
    def mean_bad_steps(self) -> float:
        """Mean length of a Bad run in steps, ``1 / r`` (inf if ``r = 0``)."""
        return math.inf if self.p_bg == 0.0 else 1.0 / self.p_bg

    def matrix(self) -> NDArray[np.float64]:
        """Transition matrix ``P``, shape (2, 2), state order (Good, Bad)."""
        p, r = self.p_gb, self.p_bg
        return np.array([[1.0 - p, p], [r, 1.0 - r]])

    def advanced(self, k: float) -> GilbertElliott:
        """The chain over ``k`` steps, ``P^k``, again a Gilbert-Elliott chain.

        ``P^k = 1 pi + lambda^k (I - 1 pi)``, so ``p_k = pi_B (1 - lambda^k)`` and
        ``r_k = pi_G (1 - lambda^k)``; the stationary distribution is unchanged. A real ``k``
        is allowed when ``lambda >= 0`` (the chain as a sampled continuous-time process);
        with ``lambda < 0`` (``p + r > 1``) ``k`` is rounded to an integer.

        Parameters
        ----------
        k : float
            Number of steps, ``>= 0`` (e.g. retry spacing / slot length).
        """
        if not (math.isfinite(k) and k >= 0.0):
            raise ValueError(f"k must be a finite number of steps >= 0, got {k!r}")
        lam = self.eigenvalue
        if lam < 0.0:
            k = float(round(k))
        decay = 1.0 - lam**k if k > 0.0 else 0.0
        pi_b = self.pi_b
        # Computed from (pi_B, decay) rather than by matrix power so that pi_B is exact.
        p_k = pi_b * decay
        r_k = (1.0 - pi_b) * decay
        return GilbertElliott(p_k, r_k, pi_b if p_k + r_k == 0.0 else p_k / (p_k + r_k))


# ---------------------------------------------------------------------------------------------
# Link budget
# ---------------------------------------------------------------------------------------------


def _distance(d_m: ArrayLike, params: ChannelParams) -> NDArray[np.float64] | float:
    if isinstance(d_m, (int, float)) and not isinstance(d_m, bool):
        # Scalar fast path (the estimator's recompute): numpy costs microseconds per call.
        if not (math.isfinite(d_m) and d_m >= 0.0):
            raise ValueError(f"d_m must be a finite distance >= 0 m, got {d_m!r}")
        return max(float(d_m), params.path_loss_ref_m)
    d = np.asarray(d_m, dtype=float)
    if np.any(~np.isfinite(d)) or np.any(d < 0.0):
        raise ValueError(f"d_m must be finite distances >= 0 m, got {d_m!r}")
    # Below the reference distance the log-distance law is not valid (near field, two-ray
    # below ~5 m); the margin there is large anyway, so hold the value at d0.
    d = np.maximum(d, params.path_loss_ref_m)
    return float(d) if d.ndim == 0 else d


def path_loss_db(d_m: ArrayLike, params: ChannelParams) -> NDArray[np.float64] | float:
    """Mean path loss ``PL(d)`` [dB] of the log-distance law.

    ``PL(d) = FSPL(d0) + L_x + 10 n log10(d / d0)`` with the free-space loss
    ``FSPL(d0) = 20 log10(4 pi d0 f_c / c)`` at the carrier ``f_c``, excess loss ``L_x``
    (``path_loss_excess_db``) and exponent ``n``. With ``n = 2``, ``L_x = 0`` this is free
    space: ``40.05 + 20 log10(d)`` at 2.4 GHz.

    Parameters
    ----------
    d_m : float or array_like
        Distance between the antennas [m], ``>= 0``; values below ``path_loss_ref_m`` are
        held at it.
    params : ChannelParams
    """
    d = _distance(d_m, params)
    d0 = params.path_loss_ref_m
    fspl_d0 = 20.0 * math.log10(4.0 * math.pi * d0 * params.carrier_hz / SPEED_OF_LIGHT_MPS)
    log_ratio = math.log10(d / d0) if isinstance(d, float) else np.log10(d / d0)
    return fspl_d0 + params.path_loss_excess_db + 10.0 * params.path_loss_exponent * log_ratio


def received_power_dbm(d_m: ArrayLike, params: ChannelParams) -> NDArray[np.float64] | float:
    """Local-mean received power ``P_r(d) = P_t - PL(d)`` [dBm] (mean over the fading)."""
    return params.tx_power_dbm - path_loss_db(d_m, params)


def fade_margin_db(d_m: ArrayLike, params: ChannelParams) -> NDArray[np.float64] | float:
    """Fade margin ``F(d) = P_r(d) - P_th`` [dB], ``P_th`` the receiver sensitivity."""
    return received_power_dbm(d_m, params) - params.sensitivity_dbm


def rho_threshold(fade_margin_db: ArrayLike) -> NDArray[np.float64] | float:
    """Normalised envelope threshold ``rho = 10^(-F/20)`` (envelope with ``E|h|^2 = 1``)."""
    if isinstance(fade_margin_db, float):
        return 10.0 ** (-fade_margin_db / 20.0)
    f = np.asarray(fade_margin_db, dtype=float)
    rho = 10.0 ** (-f / 20.0)
    return float(rho) if rho.ndim == 0 else rho


def doppler_hz(v_rel_mps: float, carrier_hz: float) -> float:
    """Maximum Doppler shift ``f_D = v_rel / lambda`` [Hz], ``lambda = c / f_c``.

    About 8 Hz per m/s at 2.4 GHz. ``v_rel_mps`` is the relative speed of the two antennas.
    """
    if not (math.isfinite(v_rel_mps) and v_rel_mps >= 0.0):
        raise ValueError(f"v_rel_mps must be a finite speed >= 0 m/s, got {v_rel_mps!r}")
    return v_rel_mps * carrier_hz / SPEED_OF_LIGHT_MPS


# ---------------------------------------------------------------------------------------------
# Rice fading statistics
# ---------------------------------------------------------------------------------------------


def marcum_q1(a: ArrayLike, b: ArrayLike) -> NDArray[np.float64] | float:
    """Marcum Q-function ``Q1(a, b) = P(|X| > b)``, ``X`` complex Gaussian, ``|E X| = a``.

    Via the noncentral chi-square with 2 degrees of freedom: ``Q1(a, b) = ncx2.sf(b^2, 2, a^2)``.
    ``scipy.special.chndtr`` is the same distribution's CDF as ``scipy.stats.ncx2`` without the
    ~90 us of argument handling per call of the ``stats`` method (checked in the tests).
    """
    q = 1.0 - special.chndtr(np.square(b), 2.0, np.square(a))
    return float(q) if np.ndim(q) == 0 else q


def _check_k(k_lin: float) -> float:
    if not (math.isfinite(k_lin) and k_lin >= 0.0):
        raise ValueError(f"Rice factor K (linear) must be finite and >= 0, got {k_lin!r}")
    return float(k_lin)


def pi_bad(k_lin: float, rho: ArrayLike) -> NDArray[np.float64] | float:
    """Stationary Bad probability ``pi_B = P(|h| < rho) = 1 - Q1(sqrt(2K), rho sqrt(2(K+1)))``.

    Parameters
    ----------
    k_lin : float
        Rice factor ``K`` (linear, LOS power / scattered power), ``>= 0`` (0: Rayleigh).
    rho : float or array_like
        Normalised envelope threshold, ``>= 0``.
    """
    k = _check_k(k_lin)
    if isinstance(rho, float):
        return float(special.chndtr(2.0 * (k + 1.0) * rho * rho, 2.0, 2.0 * k))
    rho_a = np.asarray(rho, dtype=float)
    # The CDF directly: 1 - Q1 loses all digits when pi_B is below ~1e-16.
    p = special.chndtr(2.0 * (k + 1.0) * np.square(rho_a), 2.0, 2.0 * k)
    return float(p) if p.ndim == 0 else p


def level_crossing_rate(k_lin: float, rho: float, f_d_hz: float) -> float:
    """Rate ``N_R`` [1/s] at which the Rice envelope crosses ``rho`` downwards (Stüber).

    ``N_R = sqrt(2 pi (K+1)) f_D rho exp(-K - (K+1) rho^2) I0(2 rho sqrt(K (K+1)))``
    (isotropic scattering), evaluated as ``exp(x) I0(y) = exp(x + y) i0e(y)`` so that large
    ``K`` does not overflow.
    """
    k = _check_k(k_lin)
    if not (math.isfinite(rho) and rho >= 0.0):
        raise ValueError(f"rho must be finite and >= 0, got {rho!r}")
    if not (math.isfinite(f_d_hz) and f_d_hz >= 0.0):
        raise ValueError(f"f_d_hz must be finite and >= 0, got {f_d_hz!r}")
    y = 2.0 * rho * math.sqrt(k * (k + 1.0))
    x = -k - (k + 1.0) * rho * rho
    return math.sqrt(2.0 * math.pi * (k + 1.0)) * f_d_hz * rho * math.exp(x + y) * float(
        special.i0e(y)
    )


def _slot_inputs(
    d_m: float, v_rel_mps: float, params: ChannelParams, slot_s: float | None
) -> tuple[float, float, float, float]:
    """(K, rho, f_D T, T) for one link geometry; ``v_rel`` floored by ``v_rel_floor_mps``."""
    d_m = check_nonnegative("d_m", d_m, "distance >= 0 m")
    v_rel_mps = check_nonnegative("v_rel_mps", v_rel_mps, "speed >= 0 m/s")
    t_slot = params.slot_s if slot_s is None else float(slot_s)
    if not (math.isfinite(t_slot) and t_slot > 0.0):
        raise ValueError(f"slot_s must be > 0 s, got {slot_s!r}")
    rho = rho_threshold(float(fade_margin_db(d_m, params)))
    v = max(float(v_rel_mps), params.v_rel_floor_mps)
    return params.rice_k, float(rho), doppler_hz(v, params.carrier_hz) * t_slot, t_slot


def ge_params_lcr(
    d_m: float, v_rel_mps: float, params: ChannelParams, slot_s: float | None = None
) -> GilbertElliott:
    """Per-slot Gilbert-Elliott chain from the level-crossing rate (Wang & Moayeri 1995).

    ``p_GB = N_R T / (1 - pi_B)``, ``p_BG = N_R T / pi_B``: one crossing per slot at most.
    Good to about 5 % for ``f_D T <= 0.02``, 10-20 % high at 0.08 and above 1 by
    ``f_D T ~ 0.4`` (where ``p_BG`` is clipped to 1, see :meth:`GilbertElliott.from_pi_b`);
    ``tests/test_channel_model.py`` maps the error against :func:`ge_params_exact`.

    Parameters
    ----------
    d_m : float
        Antenna distance [m].
    v_rel_mps : float
        Relative speed of the antennas [m/s] (sets ``f_D``), floored at ``v_rel_floor_mps``.
    params : ChannelParams
    slot_s : float, optional
        Slot length ``T`` [s]; default ``params.slot_s``.
    """
    k, rho, fdt, t_slot = _slot_inputs(d_m, v_rel_mps, params, slot_s)
    pb = float(pi_bad(k, rho))
    if pb <= 0.0:
        return GilbertElliott(0.0, 1.0, 0.0)
    n_r_t = level_crossing_rate(k, rho, fdt / t_slot) * t_slot
    return GilbertElliott.from_pi_b(pb, min(1.0, n_r_t / pb))


# Quadrature of the exact slot-transition integral: Gauss-Legendre nodes on [-1, 1]. Node
# counts chosen against a scipy.integrate.dblquad reference over K 0-20 dB, F 0-20 dB and
# f_D T 1e-3-1 (tests/test_channel_model.py pins the relative error of the joint mass).
_GL_INNER = np.polynomial.legendre.leggauss(6)
_GL_LAYER = np.polynomial.legendre.leggauss(16)
_GL_ANGLE = np.polynomial.legendre.leggauss(16)
# The kernel P(|h2| > rho | h1) falls like a Gaussian tail of std w = sqrt(c2 / 2) inside the
# Bad disc: 9 w in from the edge it is below 1e-18, so the inner part needs few nodes.
_LAYER_WIDTHS = 9.0
# In angle the density of h1 on the circle of radius r goes as exp(-kappa_r (1 - cos theta)),
# kappa_r = 2 r mu / s^2: past kappa_r (1 - cos theta) = 36 it is below 2e-16 of its peak.
_ANGLE_EXPONENT = 36.0
# chndtr sums a series whose length grows with the noncentrality (2 us per point at 2000): when
# the kernel is narrow (b = rho / sigma above this) use the Gauss-Hermite form below instead.
_NARROW_B = 10.0
_GH_X, _GH_W = np.polynomial.hermite_e.hermegauss(24)  # weight exp(-x^2 / 2)
_GH_HALF = _GH_X >= 0.0
_GH_X_POS = _GH_X[_GH_HALF]
# Even integrand: fold the negative nodes onto the positive ones (the middle node counts once).
_GH_W_POS = np.where(_GH_X_POS > 0.0, 2.0, 1.0) * _GH_W[_GH_HALF] / math.sqrt(2.0 * math.pi)


def _gl_on(nodes_weights: tuple[NDArray, NDArray], a: Any, b: Any) -> tuple[NDArray, NDArray]:
    """Gauss-Legendre nodes and weights on ``[a, b]`` (``a``, ``b`` may be column arrays)."""
    x, w = nodes_weights
    half = 0.5 * (b - a)
    return a + half * (x + 1.0), half * w


def _marcum_q1_gh(a: NDArray, b: float) -> NDArray:
    """``Q1(a, b)`` for large ``b`` (``b >= _NARROW_B``) at a cost independent of ``a``.

    With ``X = (a + n_1) + i n_2``, ``n_1, n_2 ~ N(0, 1)``:
    ``Q1(a, b) = P(|X| > b) = E_{n_2}[Q(s - a) + Q(s + a)]``, ``s = sqrt(b^2 - n_2^2)``
    (exact; ``Q`` the standard normal tail), and the expectation over ``n_2`` is a smooth
    Gaussian integral done by Gauss-Hermite quadrature. ``n_2^2 < b^2`` at every node because
    the largest node (6.9) is below ``_NARROW_B``.
    """
    s = np.sqrt(b * b - _GH_X_POS * _GH_X_POS)
    aa = a[..., None]
    tail = special.ndtr(aa - s) + special.ndtr(-(s + aa))
    return tail @ _GH_W_POS


def bad_to_good_joint(k_lin: float, rho: float, rho_c: float) -> float:
    """Joint probability ``P(|h_1| < rho, |h_2| > rho)`` of two slots with correlation ``rho_c``.

    ``h_1 ~ CN(mu, s^2)`` with ``mu = sqrt(K/(K+1))``, ``s^2 = 1/(K+1)``; given ``h_1`` the
    next slot is ``h_2 ~ CN(mu + rho_c (h_1 - mu), (1 - rho_c^2) s^2)`` (jointly Gaussian
    scattered parts with correlation ``rho_c = J0(2 pi f_D T)``, Clarke/Jakes). Then
    ``P(|h_2| > rho | h_1) = Q1(|m_2| / c, rho / c)``, ``c^2 = (1 - rho_c^2) s^2 / 2``, and the
    integral over the Bad disc ``|h_1| < rho`` is done in polar coordinates by Gauss-Legendre
    quadrature, radial nodes packed into the boundary layer where the kernel varies and the
    angular range of each circle cut where the density has vanished. Computing the Bad->Good
    mass directly (not ``pi_B - P_BB``) keeps its digits when ``f_D T`` is small.
    """
    k = _check_k(k_lin)
    if not (0.0 <= rho and math.isfinite(rho)):
        raise ValueError(f"rho must be finite and >= 0, got {rho!r}")
    if not -1.0 <= rho_c <= 1.0:
        raise ValueError(f"rho_c must be in [-1, 1], got {rho_c!r}")
    s2 = 1.0 / (k + 1.0)
    mu = math.sqrt(k * s2)
    c2 = (1.0 - rho_c * rho_c) * s2  # conditional complex variance of h2
    if rho == 0.0 or c2 <= 0.0:
        return 0.0
    sigma = math.sqrt(0.5 * c2)
    narrow = rho / sigma >= _NARROW_B
    # The conditional mean m2 lies up to (1 - rho_c)(rho + mu) farther out than h1.
    r_split = rho - _LAYER_WIDTHS * sigma - (1.0 - rho_c) * (rho + mu)
    if r_split > 0.0 and narrow:
        # Inside r_split the kernel is below Q(9) ~ 1e-19: only the layer contributes.
        r, wr = _gl_on(_GL_LAYER, r_split, rho)
    elif r_split > 0.0:
        r_in, wr_in = _gl_on(_GL_INNER, 0.0, r_split)
        r_out, wr_out = _gl_on(_GL_LAYER, r_split, rho)
        r = np.concatenate((r_in, r_out))
        wr = np.concatenate((wr_in, wr_out))
    else:
        r, wr = _gl_on(_GL_LAYER, 0.0, rho)
    rr = r[:, None]
    kappa = 2.0 * rr * mu / s2
    with np.errstate(divide="ignore"):
        cos_hi = np.maximum(-1.0, 1.0 - _ANGLE_EXPONENT / kappa)
    th, wth = _gl_on(_GL_ANGLE, 0.0, np.arccos(cos_hi))  # (n_r, n_theta), (n_r, 1) x (n_theta,)
    cos_th = np.cos(th)
    # |h1 - mu|^2 and |m2|^2 with h1 = r e^{i theta}; the mean mu is real.
    d1_sq = rr * rr + mu * mu - 2.0 * rr * mu * cos_th
    re_m2 = mu + rho_c * (rr * cos_th - mu)
    im_m2 = rho_c * rr * np.sin(th)
    m2_sq = re_m2 * re_m2 + im_m2 * im_m2
    if narrow:
        kernel = _marcum_q1_gh(np.sqrt(m2_sq) / sigma, rho / sigma)
    else:
        kernel = 1.0 - special.chndtr(2.0 * rho * rho / c2, 2.0, 2.0 * m2_sq / c2)
    density = np.exp(-d1_sq / s2) / (math.pi * s2)
    # Factor 2: the integrand is even in theta (mu real), integrated over [0, theta_hi(r)].
    return float(2.0 * np.sum((wr * r)[:, None] * wth * density * kernel))


def ge_params_exact(
    d_m: float, v_rel_mps: float, params: ChannelParams, slot_s: float | None = None
) -> GilbertElliott:
    """Per-slot Gilbert-Elliott chain from the exact slot-correlation integral (any ``f_D T``).

    ``p_BG = P_BG / pi_B`` and ``p_GB = P_BG / (1 - pi_B)``, with the joint mass ``P_BG`` of
    :func:`bad_to_good_joint` (the pair of slots is exchangeable, so Good->Bad and Bad->Good
    joint masses are equal). Arguments as :func:`ge_params_lcr`.
    """
    k, rho, fdt, _ = _slot_inputs(d_m, v_rel_mps, params, slot_s)
    pb = float(pi_bad(k, rho))
    if pb <= 0.0:
        return GilbertElliott(0.0, 1.0, 0.0)
    joint = bad_to_good_joint(k, rho, float(special.j0(2.0 * math.pi * fdt)))
    return GilbertElliott.from_pi_b(pb, min(1.0, joint / pb))


def ge_params(
    d_m: float, v_rel_mps: float, params: ChannelParams, slot_s: float | None = None
) -> GilbertElliott:
    """Per-slot chain by the method the channel file selects (``ge_model``: exact or lcr)."""
    if params.ge_model == "lcr":
        return ge_params_lcr(d_m, v_rel_mps, params, slot_s)
    return ge_params_exact(d_m, v_rel_mps, params, slot_s)
