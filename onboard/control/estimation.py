"""Position/velocity/acceleration estimation from noisy position (and velocity) fixes.

A linear Kalman filter on the state ``x = (p, v, a)`` (9,) in world ENU, with the
constant-acceleration model driven by continuous white jerk of power spectral density
``q = accel_noise^2`` per axis (Bar-Shalom, Li & Kirubarajan, "Estimation with
Applications to Tracking and Navigation", 2001, section 6.2.3; filterpy
``Q_continuous_white_noise``)::

    x_k+1 = F x_k + w,   F = [[I, dt I, dt^2/2 I], [0, I, dt I], [0, 0, I]]
    Q     = q [[dt^5/20, dt^4/8, dt^3/6], [dt^4/8, dt^3/3, dt^2/2], [dt^3/6, dt^2/2, dt]] (x) I
    z     = H x + n,     H = [I 0 0] (position) or [[I 0 0], [0 I 0]] (position and velocity)
    R     = pos_sigma_m^2 I (and vel_sigma_mps^2 I)

``accel_noise`` [m/s^2 per sqrt(s)] is how fast the acceleration may wander: with no
measurement for ``T`` seconds the acceleration standard deviation grows by
``accel_noise sqrt(T)``. It trades lag (too small) against noise (too large); docs/vehicle.md
gives the tuning and the measured figures.

Each measurement is gated on its Mahalanobis distance ``d = sqrt(y^T S^-1 y)`` before it is
used (``gate_sigma``); a rejected fix leaves the estimate untouched and the report says
why. After ``max_rejects`` consecutive rejections the filter re-initialises on the
measurement, because by then the estimate, not the sensor, is the likelier culprit (a
vehicle moved by hand, a restarted motion-capture origin). A missing measurement is just
no call to :meth:`PositionFilter.update`: :meth:`PositionFilter.predict` propagates and the
covariance it reports grows; the prediction unit uses it for its margin.

Implementation. All three axes share ``F``, ``Q``, ``H`` and ``R`` and are always measured
together, so the 9x9 covariance stays ``P = P1 (x) I3`` with one 3x3 block ``P1`` for
every axis. The filter therefore runs the textbook equations (filterpy's ``predict`` /
``update`` with the Joseph-form covariance update) on ``P1`` and a 3x3 state in scalar
Python: the same numbers as filterpy's 9-state ``KalmanFilter`` at a fraction of the cost
(measured in benchmarks/bench_quadrotor.py). tests/test_estimation.py pins the two
together over thousands of steps, as filterpy's own ``test_procedure_form`` does.

The filter never reads a clock: every call carries its time ``t``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from onboard.control.jit import kernel

__all__ = [
    "Estimate",
    "UpdateReport",
    "PositionFilter",
    "FilterNotInitialisedError",
    "transition",
    "process_noise",
]

_DT_TOL_S = 1e-9  # steps this close to the nominal dt reuse the cached F and Q [s]
_I3 = np.eye(3)


class FilterNotInitialisedError(RuntimeError):
    """predict() before the first measurement or reset()."""


@dataclass(frozen=True, slots=True, eq=False)
class Estimate:
    """Filter output at time ``t`` (world ENU).

    Attributes
    ----------
    t : float
        Time of the estimate [s].
    p_m, v_mps, a_mps2 : ndarray (3,)
        Position [m], velocity [m/s], acceleration [m/s^2].
    cov_p : ndarray (3, 3)
        Position covariance [m^2].
    cov_v : ndarray (3, 3)
        Velocity covariance [(m/s)^2].
    staleness_s : float
        Time since the last accepted measurement [s].
    """

    t: float
    p_m: NDArray[np.float64]
    v_mps: NDArray[np.float64]
    a_mps2: NDArray[np.float64]
    cov_p: NDArray[np.float64]
    cov_v: NDArray[np.float64]
    staleness_s: float = 0.0

    def position_bound_m(self, k_sigma: float = 3.0) -> float:
        """``k_sigma`` standard deviations along the least certain direction [m].

        Every direction's error is within this bound at ``k_sigma`` (per-direction, not a
        joint 3-D confidence ball: for that, take ``k_sigma`` from the chi-square quantile
        with 3 degrees of freedom, e.g. 3.37 for 95 %).
        """
        if not (math.isfinite(k_sigma) and k_sigma >= 0.0):
            raise ValueError(f"k_sigma must be >= 0, got {k_sigma!r}")
        lam = float(np.linalg.eigvalsh(self.cov_p)[-1])
        return k_sigma * math.sqrt(max(lam, 0.0))


@dataclass(frozen=True, slots=True)
class UpdateReport:
    """What happened to one measurement.

    Attributes
    ----------
    accepted : bool
        The measurement was used (also True when it (re-)initialised the filter).
    reason : str
        ``"accepted"``, ``"initialised"``, ``"gated: ..."``, ``"reinitialised: ..."`` or
        ``"rejected: ..."``, human-readable for the flight log.
    mahalanobis : float
        Mahalanobis distance of the innovation (nan if not computed).
    """

    accepted: bool
    reason: str
    mahalanobis: float = float("nan")


def _positive(name: str, value: float, allow_zero: bool = False) -> float:
    v = float(value)
    if not math.isfinite(v) or v < 0.0 or (v == 0.0 and not allow_zero):
        bound = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"{name} must be finite and {bound}, got {value!r}")
    return v


@kernel
def _q1(dt: float, q: float) -> tuple[float, ...]:
    """Per-axis ``Q`` (row-major 3x3) of continuous white jerk of PSD ``q`` over ``dt``."""
    d2 = dt * dt
    d3 = d2 * dt
    q00, q01, q02 = q * d3 * d2 / 20.0, q * d2 * d2 / 8.0, q * d3 / 6.0
    q11, q12, q22 = q * d3 / 3.0, q * d2 / 2.0, q * dt
    return (q00, q01, q02, q01, q11, q12, q02, q12, q22)


def transition(dt_s: float) -> NDArray[np.float64]:
    """``F`` (9, 9) of the constant-acceleration model over ``dt_s``, state (p, v, a)."""
    f1 = np.array([[1.0, dt_s, 0.5 * dt_s * dt_s], [0.0, 1.0, dt_s], [0.0, 0.0, 1.0]])
    return np.kron(f1, _I3)


def process_noise(dt_s: float, accel_noise: float) -> NDArray[np.float64]:
    """``Q`` (9, 9) of continuous white jerk with PSD ``accel_noise^2`` over ``dt_s``."""
    return np.kron(np.array(_q1(dt_s, accel_noise**2)).reshape(3, 3), _I3)


@kernel
def _apat(a, p) -> tuple[float, ...]:
    """``A P A^T`` for row-major 3x3 9-tuples (unrolled: this runs every filter step)."""
    a0, a1, a2, a3, a4, a5, a6, a7, a8 = a
    p0, p1, p2, p3, p4, p5, p6, p7, p8 = p
    # B = A P
    b0 = a0 * p0 + a1 * p3 + a2 * p6
    b1 = a0 * p1 + a1 * p4 + a2 * p7
    b2 = a0 * p2 + a1 * p5 + a2 * p8
    b3 = a3 * p0 + a4 * p3 + a5 * p6
    b4 = a3 * p1 + a4 * p4 + a5 * p7
    b5 = a3 * p2 + a4 * p5 + a5 * p8
    b6 = a6 * p0 + a7 * p3 + a8 * p6
    b7 = a6 * p1 + a7 * p4 + a8 * p7
    b8 = a6 * p2 + a7 * p5 + a8 * p8
    # C = B A^T, symmetric when P is: compute the upper triangle and mirror it.
    c0 = b0 * a0 + b1 * a1 + b2 * a2
    c1 = b0 * a3 + b1 * a4 + b2 * a5
    c2 = b0 * a6 + b1 * a7 + b2 * a8
    c4 = b3 * a3 + b4 * a4 + b5 * a5
    c5 = b3 * a6 + b4 * a7 + b5 * a8
    c8 = b6 * a6 + b7 * a7 + b8 * a8
    return (c0, c1, c2, c1, c4, c5, c2, c5, c8)


class PositionFilter:
    """Kalman filter of position, velocity and acceleration (see the module docstring).

    Parameters
    ----------
    dt_s : float
        Nominal prediction step [s] (its F and Q are cached; other steps also work).
    accel_noise : float
        Jerk noise intensity ``sqrt(q)`` [m/s^2 per sqrt(s)].
    pos_sigma_m : float
        Position measurement standard deviation per axis [m].
    vel_sigma_mps : float or None
        Velocity measurement standard deviation per axis [m/s]; None if velocity is never
        measured (a velocity passed to :meth:`update` is then a usage error).
    gate_sigma : float or None
        Mahalanobis gate; None disables gating. 5 accepts all but 1.6e-5 of good 3-D
        position fixes (chi-square, 3 dof) and 3.4e-4 of 6-D position+velocity fixes.
    max_rejects : int
        Consecutive gated measurements after which the filter re-initialises on the next.
    init_vel_sigma_mps, init_acc_sigma_mps2 : float
        Prior standard deviations of velocity (if not measured) and acceleration at
        initialisation.
    """

    def __init__(
        self,
        dt_s: float,
        accel_noise: float,
        pos_sigma_m: float,
        vel_sigma_mps: float | None = None,
        gate_sigma: float | None = 5.0,
        max_rejects: int = 10,
        init_vel_sigma_mps: float = 1.0,
        init_acc_sigma_mps2: float = 2.0,
    ) -> None:
        self.dt_s = _positive("dt_s", dt_s)
        self.accel_noise = _positive("accel_noise", accel_noise)
        self.pos_sigma_m = _positive("pos_sigma_m", pos_sigma_m)
        self.vel_sigma_mps = None if vel_sigma_mps is None else _positive(
            "vel_sigma_mps", vel_sigma_mps)
        self.gate_sigma = None if gate_sigma is None else _positive("gate_sigma", gate_sigma)
        if not (isinstance(max_rejects, int) and max_rejects >= 1):
            raise ValueError(f"max_rejects must be an int >= 1, got {max_rejects!r}")
        self.max_rejects = max_rejects
        self.init_vel_sigma_mps = _positive("init_vel_sigma_mps", init_vel_sigma_mps)
        self.init_acc_sigma_mps2 = _positive("init_acc_sigma_mps2", init_acc_sigma_mps2)
        self._q = self.accel_noise**2
        self._q_nom = _q1(self.dt_s, self._q)
        self._r_p = self.pos_sigma_m**2
        self._r_v = None if self.vel_sigma_mps is None else self.vel_sigma_mps**2
        # x: rows p, v, a (3 floats each, one per axis); P1: the shared per-axis covariance.
        self._x: list[list[float]] = [[0.0] * 3 for _ in range(3)]
        self._P: tuple[float, ...] = (0.0,) * 9
        self._kc = {has_v: self._kernel_consts(has_v) for has_v in (False, True)}
        self._t: float | None = None
        self._t_meas: float | None = None
        self._rejects = 0

    # ---- state ---------------------------------------------------------------------------
    @property
    def initialised(self) -> bool:
        return self._t is not None

    @property
    def t(self) -> float | None:
        """Time of the current estimate [s] (None before initialisation)."""
        return self._t

    @property
    def x(self) -> NDArray[np.float64]:
        """State (9,) ordered p (3), v (3), a (3), as filterpy's column ``x`` flattened."""
        return np.array(self._x[0] + self._x[1] + self._x[2])

    @property
    def P(self) -> NDArray[np.float64]:
        """Full covariance (9, 9) ``P1 (x) I3``."""
        return np.kron(np.array(self._P).reshape(3, 3), _I3)

    def estimate(self) -> Estimate:
        """The current estimate (at :attr:`t`), without propagating."""
        if self._t is None:
            raise FilterNotInitialisedError("no measurement or reset yet")
        P = self._P
        (p0, p1, p2), (v0, v1, v2), (a0, a1, a2) = self._x
        cp, cv = P[0], P[4]
        # One array, the fields are views of it: this is built at the filter rate.
        arr = np.array((p0, p1, p2, v0, v1, v2, a0, a1, a2, cp, 0.0, 0.0, 0.0, cp, 0.0,
                        0.0, 0.0, cp, cv, 0.0, 0.0, 0.0, cv, 0.0, 0.0, 0.0, cv))
        return Estimate(self._t, arr[0:3], arr[3:6], arr[6:9], arr[9:18].reshape(3, 3),
                        arr[18:27].reshape(3, 3), self._t - self._t_meas)

    def reset(self, t: float, p_m: ArrayLike, v_mps: ArrayLike | None = None,
              a_mps2: ArrayLike | None = None) -> Estimate:
        """(Re-)initialise at time ``t`` [s] with position ``p_m`` (3,) [m] and optional v, a.

        Covariance: ``pos_sigma_m^2``, ``vel_sigma_mps^2`` if ``v_mps`` is given (the prior
        ``init_vel_sigma_mps^2`` otherwise) and ``init_acc_sigma_mps2^2``.
        """
        t = float(t)
        if not math.isfinite(t):
            raise ValueError(f"t must be finite, got {t!r}")
        p = _vec3("p_m", p_m)
        v = np.zeros(3) if v_mps is None else _vec3("v_mps", v_mps)
        a = np.zeros(3) if a_mps2 is None else _vec3("a_mps2", a_mps2)
        v_sig = (self.vel_sigma_mps if (v_mps is not None and self.vel_sigma_mps is not None)
                 else self.init_vel_sigma_mps)
        self._x = [p.tolist(), v.tolist(), a.tolist()]
        self._P = (self._r_p, 0.0, 0.0, 0.0, v_sig**2, 0.0, 0.0, 0.0,
                   self.init_acc_sigma_mps2**2)
        self._t = t
        self._t_meas = t
        self._rejects = 0
        return self.estimate()

    # ---- filtering -----------------------------------------------------------------------
    def _check_time(self, t: float) -> None:
        if self._t is None:
            raise FilterNotInitialisedError("predict() needs a measurement or reset() first")
        dt = t - self._t
        if not math.isfinite(dt) or dt < -_DT_TOL_S:
            raise ValueError(f"t={t!r} is before the current estimate time {self._t}")

    def _predict_to(self, t: float) -> None:
        self._check_time(t)
        (p0, p1, p2), (v0, v1, v2), (a0, a1, a2) = self._x
        x, self._P, self._t = _kf_predict_to((p0, p1, p2, v0, v1, v2, a0, a1, a2), self._P,
                                             self._t, t, self._kc[False])
        self._x = [[x[0], x[1], x[2]], [x[3], x[4], x[5]], [x[6], x[7], x[8]]]

    def predict(self, t: float) -> Estimate:
        """Propagate to time ``t`` [s] (>= the current time) and return the estimate."""
        self._predict_to(float(t))
        return self.estimate()

    def update(
        self, t: float, p_meas: ArrayLike, v_meas: ArrayLike | None = None
    ) -> tuple[Estimate, UpdateReport]:
        """Propagate to ``t`` and fuse a position (and velocity) measurement taken at ``t``.

        Parameters
        ----------
        t : float
            Measurement time [s], not before the current estimate.
        p_meas : array_like (3,)
            Measured position [m, ENU].
        v_meas : array_like (3,) or None
            Measured velocity [m/s, ENU]; needs ``vel_sigma_mps``.

        Returns
        -------
        (Estimate, UpdateReport)
        """
        if v_meas is not None and self._r_v is None:
            raise ValueError("v_meas given but the filter was built with vel_sigma_mps=None")
        zp = np.asarray(p_meas, dtype=float).reshape(-1).tolist()
        zv = None if v_meas is None else np.asarray(v_meas, dtype=float).reshape(-1).tolist()
        if len(zp) != 3 or (zv is not None and len(zv) != 3):
            raise ValueError("p_meas and v_meas must have shape (3,)")
        t = float(t)
        if not (all(map(math.isfinite, zp)) and (zv is None or all(map(math.isfinite, zv)))):
            if self._t is None:
                raise FilterNotInitialisedError("first measurement is not finite")
            return self.predict(t), UpdateReport(False, "rejected: non-finite measurement")
        if self._t is None:
            return self.reset(t, zp, zv), UpdateReport(True, "initialised")
        self._check_time(t)
        (p0, p1, p2), (v0, v1, v2), (a0, a1, a2) = self._x
        status, d, x, P, t_x, t_meas, rejects = _kf_measure(
            (p0, p1, p2, v0, v1, v2, a0, a1, a2), self._P, self._t, self._t_meas, t,
            (zp[0], zp[1], zp[2]), zv is not None, _ZERO3 if zv is None else (zv[0], zv[1], zv[2]),
            self._kc[zv is not None], self._rejects)
        self._x = [[x[0], x[1], x[2]], [x[3], x[4], x[5]], [x[6], x[7], x[8]]]
        self._P, self._t, self._t_meas, self._rejects = P, t_x, t_meas, rejects
        if status == KF_GATED:
            return self.estimate(), UpdateReport(
                False, f"gated: mahalanobis {d:.2f} > {self.gate_sigma:g}", d)
        if status == KF_REINITIALISED:
            return self.estimate(), UpdateReport(
                True, f"reinitialised: {self.max_rejects} consecutive gated measurements", d)
        return self.estimate(), UpdateReport(True, "accepted", d)

    def kernel_state(self) -> tuple[tuple[float, ...], tuple[float, ...], float, float, int]:
        """``(x (9), P (9), t, t_meas, rejects)``: the memory :func:`_kf_measure` works on,
        for a simulator that runs the kernel itself (``sim_bridge.physics.closed_loop``)."""
        if self._t is None:
            raise FilterNotInitialisedError("no measurement or reset yet")
        return (tuple(self._x[0] + self._x[1] + self._x[2]), self._P, self._t, self._t_meas,
                self._rejects)

    def kernel_consts(self, has_v: bool) -> tuple[float, ...]:
        """The constants :func:`_kf_measure` takes, for fixes with or without velocity."""
        return self._kc[has_v]

    def _kernel_consts(self, has_v: bool) -> tuple[float, ...]:
        """What :func:`_kf_measure` needs of this filter, for a fix with or without velocity:
        ``(dt_s, q, q_nom (9), r_p, r_v, gate, max_rejects, reset velocity variance,
        reset acceleration variance)``."""
        v_sig = (self.vel_sigma_mps if (has_v and self.vel_sigma_mps is not None)
                 else self.init_vel_sigma_mps)
        return (self.dt_s, self._q, *self._q_nom, self._r_p,
                0.0 if self._r_v is None else self._r_v,
                math.inf if self.gate_sigma is None else self.gate_sigma,
                float(self.max_rejects), v_sig**2, self.init_acc_sigma_mps2**2)


def _vec3(name: str, value: ArrayLike) -> NDArray[np.float64]:
    arr = np.asarray(value, dtype=float).reshape(-1)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be 3 finite numbers, got {value!r}")
    return arr


_ZERO3 = (0.0, 0.0, 0.0)


#: :func:`_kf_measure` outcomes.
KF_ACCEPTED, KF_GATED, KF_REINITIALISED = 0, 1, 2


@kernel
def _kf_predict_to(x: tuple[float, ...], P: tuple[float, ...], t_x: float, t: float,
                   kc: tuple[float, ...]) -> tuple[tuple[float, ...], tuple[float, ...], float]:
    """State, covariance and time of the estimate propagated from ``t_x`` to ``t`` (a step
    within ``_DT_TOL_S`` of now is none; one within it of ``dt_s`` reuses the nominal Q).
    ``kc`` is :meth:`PositionFilter._kernel_consts`."""
    dt = t - t_x
    if dt <= _DT_TOL_S:
        return x, P, t_x
    if abs(dt - kc[0]) <= _DT_TOL_S:
        q = (kc[2], kc[3], kc[4], kc[5], kc[6], kc[7], kc[8], kc[9], kc[10])
    else:
        q = _q1(dt, kc[1])
    x2, P2 = _kf_predict(x, P, dt, q)
    return x2, P2, t


@kernel
def _kf_measure(x: tuple[float, ...], P: tuple[float, ...], t_x: float, t_meas: float,
                t: float, zp: tuple[float, float, float], has_v: bool,
                zv: tuple[float, float, float], kc: tuple[float, ...], rejects: int):
    """One fix through the filter: predict to ``t``, gate, fuse or re-initialise.

    The whole of :meth:`PositionFilter.update` after its input checks, on plain floats, so
    a simulator can run it compiled without the object. Returns ``(status, mahalanobis,
    x, P, t_x, t_meas, rejects)`` with status one of ``KF_ACCEPTED``, ``KF_GATED`` (the
    predicted estimate stands) or ``KF_REINITIALISED`` (on the fix, after ``max_rejects``
    gated ones in a row).
    """
    x, P, t_x = _kf_predict_to(x, P, t_x, t, kc)
    d, x_new, P_new = _kf_update(x, P, zp, has_v, zv, kc[11], kc[12])
    if d > kc[13]:
        rejects += 1
        if rejects >= kc[14]:
            # reset(t, zp, zv): the fix, at rest if it has no velocity, the prior covariance.
            v0, v1, v2 = zv if has_v else (0.0, 0.0, 0.0)
            return (KF_REINITIALISED, d, (zp[0], zp[1], zp[2], v0, v1, v2, 0.0, 0.0, 0.0),
                    (kc[11], 0.0, 0.0, 0.0, kc[15], 0.0, 0.0, 0.0, kc[16]), t, t, 0)
        return KF_GATED, d, x, P, t_x, t_meas, rejects
    return KF_ACCEPTED, d, x_new, P_new, t_x, t_x, 0


@kernel
def _kf_predict(x: tuple[float, ...], P: tuple[float, ...], dt: float,
                q: tuple[float, ...]) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """State (p, v, a per axis, 9) and per-axis covariance (row-major 3x3) after ``dt``."""
    h = 0.5 * dt * dt
    p0, p1, p2, v0, v1, v2, a0, a1, a2 = x
    c0, c1, c2, c3, c4, c5, c6, c7, c8 = _apat((1.0, dt, h, 0.0, 1.0, dt, 0.0, 0.0, 1.0), P)
    return ((p0 + dt * v0 + h * a0, p1 + dt * v1 + h * a1, p2 + dt * v2 + h * a2,
             v0 + dt * a0, v1 + dt * a1, v2 + dt * a2, a0, a1, a2),
            (c0 + q[0], c1 + q[1], c2 + q[2], c3 + q[3], c4 + q[4], c5 + q[5],
             c6 + q[6], c7 + q[7], c8 + q[8]))


@kernel
def _kf_update(x: tuple[float, ...], P: tuple[float, ...], zp: tuple[float, float, float],
               has_v: bool, zv: tuple[float, float, float], r_p: float, r_v: float
               ) -> tuple[float, tuple[float, ...], tuple[float, ...]]:
    """Mahalanobis distance of the fix, and state and covariance after fusing it."""
    xp, xv, xa = (x[0], x[1], x[2]), (x[3], x[4], x[5]), (x[6], x[7], x[8])
    yp0, yp1, yp2 = zp[0] - xp[0], zp[1] - xp[1], zp[2] - xp[2]
    if not has_v:
        # H1 = [1 0 0]: S = P00 + r_p (scalar, the same for every axis).
        s = P[0] + r_p
        d = math.sqrt((yp0 ** 2 + yp1 ** 2 + yp2 ** 2) / s)
        g00, g10, g20 = P[0] / s, P[3] / s, P[6] / s
        g01 = g11 = g21 = 0.0
        yv0 = yv1 = yv2 = 0.0
        # K R K^T, symmetric (a product commutes exactly in floating point).
        k01, k02, k12 = (g00 * g10) * r_p, (g00 * g20) * r_p, (g10 * g20) * r_p
        kr = ((g00 * g00) * r_p, k01, k02, k01, (g10 * g10) * r_p, k12,
              k02, k12, (g20 * g20) * r_p)
    else:
        yv0, yv1, yv2 = zv[0] - xv[0], zv[1] - xv[1], zv[2] - xv[2]
        # H1 = [[1 0 0], [0 1 0]]: S is 2x2, inverted in closed form.
        s00, s01, s11 = P[0] + r_p, P[1], P[4] + r_v
        det = s00 * s11 - s01 * s01
        i00, i01, i11 = s11 / det, -s01 / det, s00 / det
        d = math.sqrt((i00 * yp0 ** 2 + 2.0 * i01 * yp0 * yv0 + i11 * yv0 ** 2)
                      + (i00 * yp1 ** 2 + 2.0 * i01 * yp1 * yv1 + i11 * yv1 ** 2)
                      + (i00 * yp2 ** 2 + 2.0 * i01 * yp2 * yv2 + i11 * yv2 ** 2))
        g00, g01 = P[0] * i00 + P[1] * i01, P[0] * i01 + P[1] * i11
        g10, g11 = P[3] * i00 + P[4] * i01, P[3] * i01 + P[4] * i11
        g20, g21 = P[6] * i00 + P[7] * i01, P[6] * i01 + P[7] * i11
        # K R K^T, symmetric (a product commutes exactly in floating point).
        k01 = g00 * g10 * r_p + g01 * g11 * r_v
        k02 = g00 * g20 * r_p + g01 * g21 * r_v
        k12 = g10 * g20 * r_p + g11 * g21 * r_v
        kr = (g00 * g00 * r_p + g01 * g01 * r_v, k01, k02, k01,
              g10 * g10 * r_p + g11 * g11 * r_v, k12, k02, k12,
              g20 * g20 * r_p + g21 * g21 * r_v)
    x_new = (xp[0] + g00 * yp0 + g01 * yv0, xp[1] + g00 * yp1 + g01 * yv1,
             xp[2] + g00 * yp2 + g01 * yv2,
             xv[0] + g10 * yp0 + g11 * yv0, xv[1] + g10 * yp1 + g11 * yv1,
             xv[2] + g10 * yp2 + g11 * yv2,
             xa[0] + g20 * yp0 + g21 * yv0, xa[1] + g20 * yp1 + g21 * yv1,
             xa[2] + g20 * yp2 + g21 * yv2)
    # Joseph form (I - K H) P (I - K H)^T + K R K^T, as filterpy: stays symmetric PSD.
    c0, c1, c2, c3, c4, c5, c6, c7, c8 = _apat(
        (1.0 - g00, -g01, 0.0, -g10, 1.0 - g11, 0.0, -g20, -g21, 1.0), P)
    return d, x_new, (c0 + kr[0], c1 + kr[1], c2 + kr[2], c3 + kr[3], c4 + kr[4],
                      c5 + kr[5], c6 + kr[6], c7 + kr[7], c8 + kr[8])
