"""Wind fields: the external disturbance of thesis aim (A3), as a force on the airframe.

Every wind model is a frozen dataclass giving the air velocity ``w = air_velocity_mps(t, p)``
[m/s, world ENU] and the resulting force ``F = k (w - v)`` [N, world ENU] on a vehicle moving
at ``v``, where
``k = drag_n_per_mps`` is an isotropic linear drag coefficient on the relative airspeed
(linear because rotor drag, the dominant term for small multirotors, is linear in airspeed:
Faessler, Franchi & Scaramuzza, RA-L 2018). In still air (``w = 0``) the same term is plain
aerodynamic damping ``-k v``. The simulator's optional body-frame rotor drag
(``Quadrotor(drag=True)``) also uses ``v - w`` from these models.

The models are pure: turbulence is a sum of sinusoids with phases and frequencies drawn
once from a seed at construction, so ``air_velocity_mps(t, p)`` is a deterministic function of
``t`` (same seed, same wind) and needs no stepping.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["Wind", "ConstantWind", "GustWind", "TurbulentWind", "drag_force_n", "wind_model"]


@runtime_checkable
class Wind(Protocol):
    """What the simulator needs from a wind model.

    A model may also offer ``air_velocities_mps(t_s) -> (N, 3)``, the same numbers at N
    times in one call (every model here is uniform in space); the physics then takes one
    call per control period instead of one per physics step."""

    drag_n_per_mps: float

    def air_velocity_mps(self, t: float, p_m: ArrayLike) -> NDArray[np.float64]:
        """Air velocity at time ``t`` [s] and position ``p_m`` (3,) [m, ENU]; (3,) [m/s, ENU]."""
        ...

    def force_n(self, t: float, p_m: ArrayLike, v_mps: ArrayLike) -> NDArray[np.float64]:
        """Aerodynamic force on a vehicle at ``p_m`` moving at ``v_mps``; (3,) [N, ENU]."""
        ...


def drag_force_n(drag_n_per_mps: float, w_mps: ArrayLike, v_mps: ArrayLike) -> NDArray[np.float64]:
    """Linear drag on the relative airspeed, ``k (w - v)`` [N]; shapes (3,)."""
    return drag_n_per_mps * (np.asarray(w_mps, dtype=float) - np.asarray(v_mps, dtype=float))


def _vec3(name: str, value: ArrayLike) -> NDArray[np.float64]:
    arr = np.array(value, dtype=float).reshape(-1)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be 3 finite numbers [m/s, ENU], got {value!r}")
    arr.setflags(write=False)
    return arr


def _check_drag(k: float) -> float:
    k = float(k)
    if not (math.isfinite(k) and 0.0 <= k <= 100.0):
        raise ValueError(f"drag_n_per_mps must be in [0, 100] N/(m/s), got {k!r}")
    return k


@dataclass(frozen=True, slots=True, eq=False)
class ConstantWind:
    """Uniform, steady wind.

    Parameters
    ----------
    velocity_mps : array_like, shape (3,)
        Air velocity [m/s, ENU] (a wind "from the west" at 3 m/s is ``(3, 0, 0)``).
    drag_n_per_mps : float
        Linear drag coefficient ``k`` on the relative airspeed [N/(m/s)].
    """

    velocity_mps: NDArray[np.float64]
    drag_n_per_mps: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "velocity_mps", _vec3("velocity_mps", self.velocity_mps))
        object.__setattr__(self, "drag_n_per_mps", _check_drag(self.drag_n_per_mps))

    def air_velocity_mps(self, t: float, p_m: ArrayLike) -> NDArray[np.float64]:
        return self.velocity_mps

    def air_velocities_mps(self, t_s: NDArray[np.float64]) -> NDArray[np.float64]:
        out = np.empty((len(t_s), 3))
        out[:] = self.velocity_mps
        return out

    def force_n(self, t: float, p_m: ArrayLike, v_mps: ArrayLike) -> NDArray[np.float64]:
        return drag_force_n(self.drag_n_per_mps, self.velocity_mps, v_mps)


@dataclass(frozen=True, slots=True, eq=False)
class GustWind:
    """A steady wind plus "1 - cosine" discrete gusts (MIL-F-8785C gust shape).

    ``w(t) = mean + gust * (1 - cos(2 pi (t - t_start) / duration)) / 2`` while
    ``0 <= t - t_start < duration`` (repeating every ``period_s`` if given), else ``mean``.
    The gust rises smoothly to ``gust`` at mid-duration and back, so the force is continuous.

    Parameters
    ----------
    mean_mps, gust_mps : array_like, shape (3,)
        Steady part and gust peak [m/s, ENU].
    t_start_s, duration_s : float
        Gust onset [s] and length (> 0) [s].
    drag_n_per_mps : float
        Linear drag coefficient on the relative airspeed [N/(m/s)].
    period_s : float or None
        Repeat period (>= duration_s), or None for a single gust.
    """

    mean_mps: NDArray[np.float64]
    gust_mps: NDArray[np.float64]
    t_start_s: float
    duration_s: float
    drag_n_per_mps: float
    period_s: float | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "mean_mps", _vec3("mean_mps", self.mean_mps))
        object.__setattr__(self, "gust_mps", _vec3("gust_mps", self.gust_mps))
        object.__setattr__(self, "drag_n_per_mps", _check_drag(self.drag_n_per_mps))
        if not (math.isfinite(self.duration_s) and self.duration_s > 0.0):
            raise ValueError(f"duration_s must be > 0 s, got {self.duration_s!r}")
        if not math.isfinite(self.t_start_s):
            raise ValueError(f"t_start_s must be finite, got {self.t_start_s!r}")
        if self.period_s is not None and not (self.period_s >= self.duration_s):
            raise ValueError(
                f"period_s must be >= duration_s={self.duration_s} s or None, got {self.period_s!r}"
            )

    def _shape(self, t: float) -> float:
        tau = t - self.t_start_s
        if tau < 0.0:
            return 0.0
        if self.period_s is not None:
            tau = math.fmod(tau, self.period_s)
        if tau >= self.duration_s:
            return 0.0
        return 0.5 * (1.0 - math.cos(2.0 * math.pi * tau / self.duration_s))

    def air_velocity_mps(self, t: float, p_m: ArrayLike) -> NDArray[np.float64]:
        return self.mean_mps + self._shape(t) * self.gust_mps

    def force_n(self, t: float, p_m: ArrayLike, v_mps: ArrayLike) -> NDArray[np.float64]:
        return drag_force_n(self.drag_n_per_mps, self.air_velocity_mps(t, p_m), v_mps)


#: ``(key, gust (N, 3))`` of the last batched turbulence evaluation (TurbulentWind).
_LAST_GUST: tuple | None = None


@dataclass(frozen=True, slots=True, eq=False)
class TurbulentWind:
    """Steady wind plus Dryden-like turbulence, uniform in space.

    Each axis gets an independent random process with the first-order (Dryden longitudinal
    form) one-sided spectrum ``S(omega) = sigma^2 (2 T / pi) / (1 + (T omega)^2)``, whose
    variance is ``sigma^2`` and autocorrelation ``sigma^2 exp(-|tau| / T)``. It is realised
    as ``sum_k a_k cos(omega_k t + phi_k)`` (spectral representation, Shinozuka & Deodatis
    1991) with ``n_modes`` log-spaced frequencies jittered within their bins, so the signal
    has no short period; amplitudes are rescaled so the variance is exactly ``sigma^2``.

    Parameters
    ----------
    seed : int
        Seed of the phases and frequencies; same seed, same wind.
    drag_n_per_mps : float
        Linear drag coefficient on the relative airspeed [N/(m/s)].
    mean_mps : array_like, shape (3,)
        Steady part [m/s, ENU].
    sigma_mps : array_like, shape (3,)
        Standard deviation per axis [m/s] (>= 0).
    correlation_time_s : float
        ``T`` = turbulence length scale / airspeed [s] (> 0).
    n_modes : int
        Sinusoids per axis (8..1024).
    """

    seed: int
    drag_n_per_mps: float
    mean_mps: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))
    sigma_mps: NDArray[np.float64] = field(default_factory=lambda: np.array([1.0, 1.0, 0.5]))
    correlation_time_s: float = 2.0
    n_modes: int = 64
    _omega: NDArray[np.float64] = field(init=False, repr=False)
    _phase: NDArray[np.float64] = field(init=False, repr=False)
    _amp: NDArray[np.float64] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "mean_mps", _vec3("mean_mps", self.mean_mps))
        sigma = _vec3("sigma_mps", self.sigma_mps)
        if np.any(sigma < 0.0):
            raise ValueError(f"sigma_mps must be >= 0, got {sigma}")
        object.__setattr__(self, "sigma_mps", sigma)
        object.__setattr__(self, "drag_n_per_mps", _check_drag(self.drag_n_per_mps))
        T = float(self.correlation_time_s)
        if not (math.isfinite(T) and T > 0.0):
            raise ValueError(f"correlation_time_s must be > 0 s, got {self.correlation_time_s!r}")
        if not (8 <= int(self.n_modes) <= 1024):
            raise ValueError(f"n_modes must be in [8, 1024], got {self.n_modes!r}")
        n = int(self.n_modes)
        rng = np.random.default_rng(self.seed)
        # Frequencies from 1e-2/T to 1e2/T hold all but ~0.6 % of the first-order spectrum's
        # power; the rescaling below puts that back.
        edges = np.geomspace(1e-2 / T, 1e2 / T, n + 1)
        omega = edges[:-1] + rng.uniform(size=(3, n)) * np.diff(edges)
        spectrum = (2.0 * T / math.pi) / (1.0 + (T * omega) ** 2)
        amp = np.sqrt(2.0 * spectrum * np.diff(edges))
        amp *= sigma[:, None] / np.sqrt(0.5 * np.sum(amp**2, axis=1, keepdims=True))
        phase = rng.uniform(0.0, 2.0 * math.pi, size=(3, n))
        for name, arr in (("_omega", omega), ("_phase", phase), ("_amp", amp)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    def air_velocity_mps(self, t: float, p_m: ArrayLike) -> NDArray[np.float64]:
        gust = np.sum(self._amp * np.cos(self._omega * float(t) + self._phase), axis=1)
        return self.mean_mps + gust

    def air_velocities_mps(self, t_s: NDArray[np.float64]) -> NDArray[np.float64]:
        """:meth:`air_velocity_mps` at the times ``t_s`` (N,) at once, (N, 3), to the bit:
        the modes stay the last, contiguous axis of the sum (its pairwise order).

        The last call's turbulence is remembered for every model of the same air (seed,
        sigma, correlation time, modes): two vehicles in one air mass (the lockstep's pair)
        ask for the same times each control period, and the cosines are most of the cost."""
        global _LAST_GUST
        key = (self.seed, self.sigma_mps.tobytes(), self.correlation_time_s, self.n_modes,
               t_s.tobytes())
        last = _LAST_GUST  # one read: another thread may replace it
        if last is not None and last[0] == key:
            return self.mean_mps[None, :] + last[1]
        arg = self._omega[:, None, :] * t_s[None, :, None] + self._phase[:, None, :]
        gust = np.sum(self._amp[:, None, :] * np.cos(arg), axis=2).T
        gust.setflags(write=False)
        _LAST_GUST = (key, gust)
        return self.mean_mps[None, :] + gust

    def force_n(self, t: float, p_m: ArrayLike, v_mps: ArrayLike) -> NDArray[np.float64]:
        return drag_force_n(self.drag_n_per_mps, self.air_velocity_mps(t, p_m), v_mps)


def wind_model(mean_mps: Sequence[float], gust_std_mps: float, seed: int,
               drag_n_per_mps: float) -> Wind | None:
    """The wind of a scenario's ``[wind]`` table (or ``giveway sim-bridge``'s ``--wind-mps``,
    ``--gust-std-mps``): ``None`` when calm, steady (:class:`ConstantWind`) without gusts,
    else :class:`TurbulentWind` with ``gust_std_mps`` horizontally and half of it vertically
    (low-altitude turbulence is weaker vertically), seeded by ``seed``.
    """
    if not (math.isfinite(gust_std_mps) and 0.0 <= gust_std_mps <= 10.0):
        raise ValueError(f"wind.gust_std_mps (--gust-std-mps) must be in [0, 10] m/s, "
                         f"got {gust_std_mps}")
    if not all(math.isfinite(x) and abs(x) <= 20.0 for x in mean_mps):
        raise ValueError(f"wind.mean_mps (--wind-mps) components must be in [-20, 20] m/s, "
                         f"got {mean_mps}")
    if gust_std_mps == 0.0 and not any(mean_mps):
        return None
    if gust_std_mps == 0.0:
        return ConstantWind(np.asarray(mean_mps, dtype=float), drag_n_per_mps)
    sigma = (gust_std_mps, gust_std_mps, 0.5 * gust_std_mps)
    return TurbulentWind(seed, drag_n_per_mps, np.asarray(mean_mps, dtype=float),
                         np.asarray(sigma))
