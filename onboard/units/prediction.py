"""Prediction unit G: inclusions of the stand-on agent's positions (thesis Problem 1.2).

Given the stand-on's last communicated state ``S_S`` (position ``p_S`` and speed ``v_S``),
this module builds a set ``P_S(t)`` that contains every position the stand-on agent can
occupy at the give-way's time ``t``, for *every* motion its limits allow (it may change its
trajectory at any moment, so the communicated trajectory is not used here).

The set is an intersection of ellipsoids ``E(c, Q) = {x : (x - c)^T Q^-1 (x - c) <= 1}``:

* the anisotropic **acceleration ellipsoid**: with the acceleration ``a(t)`` in a convex set
  ``A`` (horizontal disc ``||a_xy|| <= a_h``, vertical ``a_z in [a_z,lo, a_z,hi]``), the
  position after ``tau`` is ``p + v tau + (tau^2/2) a_bar`` with ``a_bar`` a weighted mean of
  accelerations, hence in ``A``; ``A`` (a cylinder) is covered by its minimum-volume
  ellipsoid (semi-axes ``sqrt(3/2) a_h`` and ``sqrt(3) h``), whose centre is shifted
  vertically by the asymmetric thrust range;
* the **speed ball** ``B(p, v_max tau)`` (the literature's baseline, Assumption 1.2 (1.10)).

Tracking and estimation errors are added by Minkowski sum (trace-optimal outer ellipsoid).
Time needs no clock synchronisation: the stand-on sampled its state at an unknown instant
``t_s`` inside ``[t_lo, t_hi]`` on the give-way's own clock (request send time, reply
reception time), so the set covers the union over the elapsed times
``tau in [t - t_hi, t - t_lo]``. Derivations: ``docs/method-notes.md``.

Everything here is pure: time and data come in, sets come out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from onboard.control.jit import kernel
from onboard.control.vehicle import GRAVITY_MPS2

# Newton's iteration on the point-ellipsoid secular equation converges quadratically; 40 steps
# from the left is far beyond what a 3-D problem needs. Stopping early stays sound (see
# `Ellipsoid.min_distance`), so the cap only bounds the work.
_NEWTON_MAX_ITER = 40
_NEWTON_REL_TOL = 1e-12
#: Half the vertical acceleration range of a ground robot's MotionLimits [m/s^2].
PLANAR_AZ_MPS2 = 1e-6


def _check_vec3(name: str, x) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be a finite 3-vector, got {x!r}")
    return a


def _check_nonneg(name: str, x: float) -> float:
    x = float(x)
    if not (math.isfinite(x) and x >= 0.0):
        raise ValueError(f"{name} must be finite and >= 0, got {x!r}")
    return x


@dataclass(frozen=True, slots=True)
class Ellipsoid:
    """``E(c, Q) = {x in R^3 : (x - c)^T Q^-1 (x - c) <= 1}`` in the world frame (ENU).

    Attributes
    ----------
    center : ndarray, shape (3,)
        Centre ``c`` [m, ENU].
    shape : ndarray, shape (3, 3)
        Symmetric positive-definite shape matrix ``Q`` [m^2]; a ball of radius ``r`` has
        ``Q = r^2 I``.
    """

    center: np.ndarray
    shape: np.ndarray
    axis_bounds_m: tuple[float, float] | None = None

    @staticmethod
    def ball(center, radius_m: float) -> Ellipsoid:
        """Ball ``B(center, radius_m)`` as an ellipsoid (radius clipped to 1e-9 m, see below)."""
        # A zero radius would make Q singular; a nanometre is far below every error in
        # the system and keeps Q invertible for the containment check.
        r = max(_check_nonneg("radius_m", radius_m), 1e-9)
        return Ellipsoid(_check_vec3("center", center), np.eye(3) * r * r, (r, r))

    def _bounds(self) -> tuple[float, float]:
        """``(a_lo, a_hi)`` with ``a_lo <= a_min`` and ``a_hi >= a_max`` [m] (semi-axes)."""
        if self.axis_bounds_m is not None:
            return self.axis_bounds_m
        w = np.linalg.eigvalsh(self.shape)
        return math.sqrt(max(float(w[0]), 0.0)), math.sqrt(max(float(w[-1]), 0.0))

    def min_distance_exceeds(self, x, threshold_m: float) -> bool:
        """``min_distance(x) > threshold_m``, from the cheap bounds where they decide.

        The inscribed ball ``B(c, a_min)`` and the enclosing ball ``B(c, a_max)`` bracket the
        distance: ``||x - c|| - a_max <= dist <= ||x - c|| - a_min``; only in between is the
        exact (Newton) distance computed.
        """
        n = _dist3(x, self.center)
        lo, hi = self._bounds()
        if n - hi > threshold_m:
            return True
        if n - lo <= threshold_m:
            return False
        return self.min_distance(x) > threshold_m

    def contains(self, x, tol_m: float = 0.0) -> bool:
        """True if ``x`` lies in the ellipsoid grown by ``tol_m`` (along its largest axis)."""
        d = np.asarray(x, dtype=float) - self.center
        if tol_m > 0.0:
            return self.min_distance(x) <= tol_m
        return float(d @ np.linalg.solve(self.shape, d)) <= 1.0

    def semi_axes(self) -> tuple[np.ndarray, np.ndarray]:
        """Semi-axis lengths ``a_i`` [m] (ascending) and unit axes as columns ``V`` (3, 3)."""
        w, v = np.linalg.eigh(self.shape)
        return np.sqrt(np.maximum(w, 0.0)), v

    def volume_m3(self) -> float:
        """Volume ``4/3 pi sqrt(det Q)`` [m^3]."""
        return 4.0 / 3.0 * math.pi * math.sqrt(max(float(np.linalg.det(self.shape)), 0.0))

    def min_distance(self, x) -> float:
        """Euclidean distance [m] from point ``x`` to the ellipsoid (0 inside); never too large.

        Solves the secular equation ``sum_i a_i^2 z_i^2 / (a_i^2 + lam)^2 = 1`` for
        ``lam >= 0`` (``z`` the point in the eigenbasis) by Newton's method from ``lam = 0``;
        the function is convex and decreasing so the iterates approach the root from below,
        and the distance ``|| lam z_i / (a_i^2 + lam) ||`` increases with ``lam``: every
        iterate gives a lower bound, which is the sound side for the ``s_min`` check.
        """
        a, v = self.semi_axes()
        z = v.T @ (np.asarray(x, dtype=float) - self.center)
        a2 = a * a
        z0, z1, z2 = float(z[0]), float(z[1]), float(z[2])
        a0, a1, a2_ = float(a2[0]), float(a2[1]), float(a2[2])
        if z0 * z0 / a0 + z1 * z1 / a1 + z2 * z2 / a2_ <= 1.0:
            return 0.0
        lam = 0.0
        for _ in range(_NEWTON_MAX_ITER):
            q0, q1, q2 = a0 + lam, a1 + lam, a2_ + lam
            t0, t1, t2 = a0 * z0 * z0 / (q0 * q0), a1 * z1 * z1 / (q1 * q1), a2_ * z2 * z2 / (
                q2 * q2
            )
            f = t0 + t1 + t2 - 1.0
            if f <= 0.0:
                break
            df = -2.0 * (t0 / q0 + t1 / q1 + t2 / q2)
            step = -f / df
            lam += step
            if step <= _NEWTON_REL_TOL * max(lam, 1e-12):
                break
        d0 = lam * z0 / (a0 + lam)
        d1 = lam * z1 / (a1 + lam)
        d2 = lam * z2 / (a2_ + lam)
        return math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)

    def min_distance_lower(self, x) -> float:
        """Cheap lower bound [m] on :meth:`min_distance`: ``||x - c|| - a_max`` (>= 0)."""
        return max(_dist3(x, self.center) - self._bounds()[1], 0.0)

    def max_distance_bound(self, x) -> float:
        """Upper bound [m] on the farthest point from ``x``: ``||x - c|| + a_max``."""
        return _dist3(x, self.center) + self._bounds()[1]

    def to_dict(self) -> dict:
        """The log form of ``/prediction``: ``{"center": [x, y, z], "shape": 3x3 row-major Q}``."""
        return {"center": [float(c) for c in self.center],
                "shape": [[float(q) for q in row] for row in self.shape]}

    @staticmethod
    def from_dict(d: dict) -> Ellipsoid:
        """Inverse of :meth:`to_dict`."""
        q = np.asarray(d["shape"], dtype=float)
        if q.shape != (3, 3):
            raise ValueError(f"shape must be 3x3, got {q.shape}")
        return Ellipsoid(_check_vec3("center", d["center"]), q)


def minkowski_outer(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Trace-optimal outer ellipsoid of the Minkowski sum ``E(0, Q1) + E(0, Q2)``.

    ``E(0, Q1) + E(0, Q2)`` is contained in ``E(0, (1 + 1/beta) Q1 + (1 + beta) Q2)`` for every
    ``beta > 0``; ``beta = sqrt(tr Q1 / tr Q2)`` minimises the trace (Kurzhanski & Valyi).
    Either may be degenerate (positive semi-definite), e.g. a segment ``L^2 u u^T``.

    Parameters
    ----------
    q1, q2 : ndarray, shape (3, 3)
        Symmetric positive semi-definite shape matrices [m^2].
    """
    t1, t2 = float(np.trace(q1)), float(np.trace(q2))
    if t2 <= 0.0:
        return q1
    if t1 <= 0.0:
        return q2
    beta = math.sqrt(t1 / t2)
    return (1.0 + 1.0 / beta) * q1 + (1.0 + beta) * q2


def minkowski_ball(q: np.ndarray, radius_m: float) -> np.ndarray:
    """Trace-optimal outer ellipsoid of ``E(0, Q) + B(0, r)``: ``beta = sqrt(tr Q / (3 r^2))``."""
    return minkowski_outer(q, np.eye(3) * radius_m * radius_m)


@dataclass(frozen=True, slots=True)
class MotionLimits:
    """Bounds on the stand-on agent's motion (thesis Assumption 1.2, (1.8)-(1.10)).

    Attributes
    ----------
    v_max_mps : float
        Speed cap ``v_max = v_S,max`` [m/s], (1.10).
    a_h_max_mps2 : float
        Horizontal acceleration bound [m/s^2]; ``g tan(phi_max)`` in level flight (1.8).
    a_z_min_mps2, a_z_max_mps2 : float
        Vertical acceleration range [m/s^2] (ENU, up positive) from the thrust range (1.9):
        ``f_min/m - g <= a_z <= f_max/m - g``.
    """

    v_max_mps: float
    a_h_max_mps2: float
    a_z_min_mps2: float
    a_z_max_mps2: float

    def __post_init__(self) -> None:
        for name in ("v_max_mps", "a_h_max_mps2"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"MotionLimits.{name} must be finite and > 0, got {v!r}")
        lo, hi = self.a_z_min_mps2, self.a_z_max_mps2
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ValueError(
                f"MotionLimits.a_z_min_mps2 < a_z_max_mps2 required (finite), got {lo!r}, {hi!r}"
            )

    @staticmethod
    def from_tilt(v_max_mps: float, tilt_max_deg: float, a_z_min_mps2: float,
                  a_z_max_mps2: float) -> MotionLimits:
        """Thesis form: horizontal bound ``g tan(phi_max)`` (hover thrust tilted to the limit)."""
        if not (0.0 < tilt_max_deg < 90.0):
            raise ValueError(f"tilt_max_deg must be in (0, 90), got {tilt_max_deg!r}")
        a_h = GRAVITY_MPS2 * math.tan(math.radians(tilt_max_deg))
        return MotionLimits(v_max_mps, a_h, a_z_min_mps2, a_z_max_mps2)

    @staticmethod
    def planar(v_max_mps: float, a_max_mps2: float) -> MotionLimits:
        """A ground robot's bounds: ``|a| <= a_max`` in its plane and (as good as) none out of
        it; the vertical range is ``PLANAR_AZ_MPS2`` wide, not zero, so every set keeps a
        positive-definite shape (its height after 10 s: ~1e-4 m)."""
        return MotionLimits(v_max_mps, a_max_mps2, -PLANAR_AZ_MPS2, PLANAR_AZ_MPS2)

    @property
    def is_planar(self) -> bool:
        return self.a_z_max_mps2 <= PLANAR_AZ_MPS2 and self.a_z_min_mps2 >= -PLANAR_AZ_MPS2

    @property
    def a_z_center_mps2(self) -> float:
        """Centre of the vertical range: the shift of the acceleration ellipsoid's centre."""
        return 0.5 * (self.a_z_min_mps2 + self.a_z_max_mps2)

    @property
    def a_norm_max_mps2(self) -> float:
        """Largest acceleration norm in the cylinder ``A``."""
        return math.hypot(self.a_h_max_mps2, max(abs(self.a_z_min_mps2), abs(self.a_z_max_mps2)))

    def acceleration_shape(self) -> np.ndarray:
        """Shape ``Q_A`` (3, 3) of the minimum-volume ellipsoid around the cylinder ``A``.

        For a cylinder of radius ``R`` and half-height ``h`` the ellipsoids through its rim
        satisfy ``R^2/a^2 + h^2/b^2 = 1``; the volume ``a^2 b`` is least at ``a^2 = 3R^2/2``,
        ``b^2 = 3h^2`` (Lagrange), centred at ``(0, 0, a_z_center)``.
        """
        r = self.a_h_max_mps2
        h = 0.5 * (self.a_z_max_mps2 - self.a_z_min_mps2)
        return np.diag([1.5 * r * r, 1.5 * r * r, 3.0 * h * h])


@dataclass(frozen=True, slots=True)
class StandOnSample:
    """What the give-way knows from one reception of ``S_S`` (thesis ``S_S(t_c,k)``).

    Attributes
    ----------
    position_m : ndarray, shape (3,)
        Stand-on position ``p_S`` at its sample instant [m, ENU].
    velocity_mps : ndarray, shape (3,)
        Stand-on velocity ``v_S`` at its sample instant [m/s, ENU].
    t_lo_s, t_hi_s : float
        The sample instant lies in ``[t_lo_s, t_hi_s]`` on the **give-way's** clock [s]:
        ``[t_req, t_rx]`` without clock sync; ``t_stamp -+ offset bound`` with synced clocks.
    position_error_m : float
        Radius [m] covering the gap between the communicated and the true position at the
        sample (estimation error, or tracking error when the reference is sent).
    velocity_error_mps : float
        Radius [m/s] covering the gap between the communicated and the true velocity.
    """

    position_m: np.ndarray
    velocity_mps: np.ndarray
    t_lo_s: float
    t_hi_s: float
    position_error_m: float = 0.0
    velocity_error_mps: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "position_m", _check_vec3("position_m", self.position_m))
        object.__setattr__(self, "velocity_mps", _check_vec3("velocity_mps", self.velocity_mps))
        if not (math.isfinite(self.t_lo_s) and math.isfinite(self.t_hi_s)
                and self.t_lo_s <= self.t_hi_s):
            raise ValueError(
                f"StandOnSample needs finite t_lo_s <= t_hi_s, got {self.t_lo_s}, {self.t_hi_s}"
            )
        _check_nonneg("position_error_m", self.position_error_m)
        _check_nonneg("velocity_error_mps", self.velocity_error_mps)

    @staticmethod
    def clock_free(position_m, velocity_mps, t_request_s: float, t_receive_s: float,
                   position_error_m: float = 0.0, velocity_error_mps: float = 0.0
                   ) -> StandOnSample:
        """Sample taken between our request's send time and the reply's reception (method 3)."""
        return StandOnSample(position_m, velocity_mps, t_request_s, t_receive_s,
                             position_error_m, velocity_error_mps)

    @staticmethod
    def synced(position_m, velocity_mps, t_stamp_s: float, clock_offset_max_s: float,
               t_receive_s: float, position_error_m: float = 0.0,
               velocity_error_mps: float = 0.0) -> StandOnSample:
        """Synced-clock mode: the stand-on's stamp, widened by the offset bound, capped at rx."""
        off = _check_nonneg("clock_offset_max_s", clock_offset_max_s)
        hi = min(t_stamp_s + off, t_receive_s)
        lo = min(t_stamp_s - off, hi)
        return StandOnSample(position_m, velocity_mps, lo, hi, position_error_m,
                             velocity_error_mps)


@dataclass(frozen=True, slots=True)
class InclusionSet:
    """``P_S(t)``: the intersection of ``ellipsoids`` (every member contains the true position).

    Attributes
    ----------
    t_s : float
        Give-way time the set is for [s].
    ellipsoids : tuple of Ellipsoid
        Members; the set is their intersection. Members 0 and 1 are the acceleration
        ellipsoids (minimum-volume and flat cover), the last one the speed ball.
    """

    t_s: float
    ellipsoids: tuple[Ellipsoid, ...]

    def contains(self, x, tol_m: float = 0.0) -> bool:
        """True if ``x`` lies in every member (grown by ``tol_m``)."""
        return all(e.contains(x, tol_m) for e in self.ellipsoids)

    def min_distance(self, x) -> float:
        """Lower bound [m] on ``dist_min(x, P_S) = min_{p in P_S} ||x - p||``.

        The distance to an intersection is at least the distance to each member, so the
        largest member distance is a sound lower bound.
        """
        return max(e.min_distance(x) for e in self.ellipsoids)

    def min_distance_exceeds(self, x, threshold_m: float) -> bool:
        """``min_distance(x) > threshold_m`` (any member deciding it suffices)."""
        return any(e.min_distance_exceeds(x, threshold_m) for e in reversed(self.ellipsoids))

    def max_distance(self, x) -> float:
        """Upper bound [m] on ``dist_max(x, P_S) = max_{p in P_S} ||x - p||`` (least member)."""
        return min(e.max_distance_bound(x) for e in self.ellipsoids)

    def to_log(self) -> list[dict]:
        """List of ``{"center", "shape"}`` dicts, the ``/prediction`` topic's set field."""
        return [e.to_dict() for e in self.ellipsoids]


def _elapsed(sample: StandOnSample, t: float) -> tuple[float, float]:
    """Elapsed-time interval ``[tau_lo, tau_hi]`` since the sample, clipped at 0 [s]."""
    if t < sample.t_lo_s:
        raise ValueError(f"t={t} precedes the sample interval start t_lo_s={sample.t_lo_s}")
    return max(t - sample.t_hi_s, 0.0), t - sample.t_lo_s


def _dist3(x, c) -> float:
    """``||x - c||`` of two 3-vectors on floats (no numpy dispatch: asked every step)."""
    dx, dy, dz = float(x[0]) - float(c[0]), float(x[1]) - float(c[1]), float(x[2]) - float(c[2])
    return math.sqrt(dx * dx + dy * dy + dz * dz)


_EYE3 = np.eye(3)
_EYE3.setflags(write=False)


def speed_ball(sample: StandOnSample, limits: MotionLimits, t: float) -> Ellipsoid:
    """Baseline ``B(p, v_max tau_hi + e_p)``: nested in ``tau``, so its largest member covers."""
    r = _speed_ball_radius(sample, limits, t)
    # Sample fields are validated on construction; skip Ellipsoid.ball's checks (hot path).
    return Ellipsoid(sample.position_m, _EYE3 * (r * r), (r, r))


def speed_ball_max_distance(sample: StandOnSample, limits: MotionLimits, t: float,
                            x) -> float:
    """``speed_ball(sample, limits, t).max_distance_bound(x)`` without building the ball
    (the give-way's delay band asks every control step)."""
    return _dist3(x, sample.position_m) + _speed_ball_radius(sample, limits, t)


def _speed_ball_radius(sample: StandOnSample, limits: MotionLimits, t: float) -> float:
    _, tau_hi = _elapsed(sample, t)
    return max(limits.v_max_mps * tau_hi + sample.position_error_m, 1e-9)


#: Horizontal semi-axis of the "flat" cylinder cover as a multiple of the radius ``R``: its
#: vertical semi-axis is then ``h / sqrt(1 - 1/FLAT_ALPHA^2)`` (~3.3 h). Intersected with the
#: minimum-volume cover (``sqrt(3/2) R``, ``sqrt(3) h``) it hugs the cylinder's side, which
#: is where a give-way beside the stand-on looks.
FLAT_ALPHA = 1.05
MIN_VOLUME_ALPHA = math.sqrt(1.5)


def acceleration_ellipsoid(sample: StandOnSample, limits: MotionLimits, t: float,
                           alpha: float = MIN_VOLUME_ALPHA) -> Ellipsoid:
    """Shifted-centre anisotropic ellipsoid covering ``union_tau p + v tau + tau^2/2 A`` (+ errors).

    For ``tau in [tau_lo, tau_hi]`` the centres ``c(tau) = p + v tau + tau^2/2 a_c e3`` trace
    a parabola arc; each member is ``c(tau) + (tau^2/2) E_A`` with ``E_A`` centred at 0, so the
    union lies in ``chord + (tau_hi^2/2) E_A + B(||a_c|| Delta^2 / 8)`` (the arc strays at most
    ``||a_c|| Delta^2/8`` from its chord). The chord is a degenerate ellipsoid
    ``(L/2)^2 u u^T`` around its midpoint. Errors: ``e_p + e_v tau_hi`` as a ball.

    ``E_A`` is any ellipsoid through the rim of the cylinder ``A``: horizontal semi-axis
    ``alpha R``, vertical ``h / sqrt(1 - 1/alpha^2)`` (``alpha > 1``); the default is the
    minimum-volume one.

    Both trace-optimal sums keep the form ``Q = diag(d) + w w^T``, computed here in scalar
    arithmetic (this runs for every window of every event search); Weyl's inequalities
    then bound the semi-axes: ``min(d) <= lambda_min``, ``lambda_max <= max(d) + ||w||^2``.
    """
    return _acceleration_members(sample, limits, t, (alpha,))[0]


def _acceleration_members(sample: StandOnSample, limits: MotionLimits, t: float,
                          alphas: tuple[float, ...]) -> list[Ellipsoid]:
    """:func:`acceleration_ellipsoid` for several ``alpha``, sharing the common terms."""
    tau_lo, tau_hi = _elapsed(sample, t)
    c, members = _member_terms(sample, limits, tau_lo, tau_hi, alphas)
    center = np.array(c)
    return [_member_ellipsoid(center, m) for m in members]


def _member_ellipsoid(center: np.ndarray, m: tuple) -> Ellipsoid:
    """The ellipsoid ``E(center, diag(d) + w w^T)`` of one :func:`_member_terms` member."""
    d0, d1, d2, wx, wy, wz, lo, hi = m
    q = np.array([[d0 + wx * wx, wx * wy, wx * wz],
                  [wx * wy, d1 + wy * wy, wy * wz],
                  [wx * wz, wy * wz, d2 + wz * wz]])
    return Ellipsoid(center, q, (lo, hi))


def _member_terms(sample: StandOnSample, limits: MotionLimits, tau_lo: float, tau_hi: float,
                  alphas: tuple[float, ...]) -> tuple[tuple[float, float, float], list[tuple]]:
    """Centre ``(x, y, z)`` and, per ``alpha``, ``(d0, d1, d2, wx, wy, wz, a_lo, a_hi)``."""
    return _terms_builder(sample, limits, alphas)(tau_lo, tau_hi)


def _terms_builder(sample: StandOnSample, limits: MotionLimits, alphas: tuple[float, ...]):
    """``terms(tau_lo, tau_hi)`` of :func:`_member_terms`, with the sample's and the limits'
    constants taken out once (a crossing search evaluates the set in ~40 windows).

    Plain floats, no arrays: the crossing searches decide most windows from the centre and
    the semi-axis bounds alone, and only build the shape matrix where Newton's distance is
    needed (:func:`_member_ellipsoid`). Every constant is a left-most factor of the product
    it replaces, so the evaluation order, hence every bit, is that of the formulas in
    :func:`acceleration_ellipsoid`'s derivation.
    """
    k = _terms_consts(sample, limits, alphas)
    factors = [(k[11 + 2 * i], k[12 + 2 * i]) for i in range(len(alphas))]

    def terms(tau_lo: float, tau_hi: float):
        center, hx, hy, hz, s2, tr2, r = _chord_terms(k, tau_lo, tau_hi)
        return center, [_sum_terms(k_h * s2, k_z * s2, hx, hy, hz, tr2, r)
                        for k_h, k_z in factors]

    return terms


def _terms_consts(sample: StandOnSample, limits: MotionLimits, alphas: tuple[float, ...]
                  ) -> tuple[float, ...]:
    """The sample's and the limits' constants of :func:`_chord_terms` and the members:
    ``(px, py, pz, vx, vy, vz, a_z/2, a_z/4, |a_z|, e_p, e_v, k_h, k_z per alpha...)``."""
    p, v = sample.position_m, sample.velocity_mps
    az = limits.a_z_center_mps2
    r_h2 = limits.a_h_max_mps2 ** 2
    h_z = 0.5 * (limits.a_z_max_mps2 - limits.a_z_min_mps2)
    # d0 = d1 = alpha^2 r_h^2 s2 and d2 = h_z^2 / (1 - 1/alpha^2) s2, per alpha.
    factors = [f for alpha in alphas
               for f in (alpha * alpha * r_h2, h_z * h_z / (1.0 - 1.0 / (alpha * alpha)))]
    return tuple(float(x) for x in (p[0], p[1], p[2], v[0], v[1], v[2], 0.5 * az, 0.25 * az,
                                    abs(az), sample.position_error_m,
                                    sample.velocity_error_mps, *factors))


@kernel
def _chord_terms(k: tuple[float, ...], tau_lo: float, tau_hi: float):
    """Centre, chord ``(hx, hy, hz)``, ``s2``, ``tr2`` and error radius of the members at
    ``[tau_lo, tau_hi]`` (``k``: :func:`_terms_consts`)."""
    px, py, pz, vx, vy, vz = k[0], k[1], k[2], k[3], k[4], k[5]
    half_az, quarter_az, abs_az, e_p, e_v = k[6], k[7], k[8], k[9], k[10]
    dtau = tau_hi - tau_lo
    # Chord from c(tau_lo) to c(tau_hi) and its midpoint.
    hx, hy = vx * dtau, vy * dtau
    hz = vz * dtau + half_az * (tau_hi * tau_hi - tau_lo * tau_lo)
    tm = 0.5 * (tau_lo + tau_hi)
    center = (px + vx * tm, py + vy * tm,
              pz + vz * tm + quarter_az * (tau_lo * tau_lo + tau_hi * tau_hi))
    s2 = (0.5 * tau_hi * tau_hi) ** 2
    tr2 = 0.25 * (hx * hx + hy * hy + hz * hz)
    r = abs_az * dtau * dtau / 8.0 + e_p + e_v * tau_hi
    return center, hx, hy, hz, s2, tr2, r


@kernel
def _sum_terms(d_h: float, d2: float, hx: float, hy: float, hz: float, tr2: float,
               r: float) -> tuple:
    """``diag(d_h, d_h, d2)`` + chord ``(hx, hy, hz)`` + ball ``r`` (trace-optimal sums)."""
    d0 = d1 = d_h
    wx = wy = wz = 0.0
    tr1 = d0 + d1 + d2
    if tr2 > 0.0:
        if tr1 > 0.0:
            beta = math.sqrt(tr1 / tr2)
            f1, f2 = 1.0 + 1.0 / beta, 1.0 + beta
        else:
            f1, f2 = 0.0, 1.0
        d0, d1, d2 = f1 * d0, f1 * d1, f1 * d2
        k = math.sqrt(0.25 * f2)
        wx, wy, wz = k * hx, k * hy, k * hz
    if r > 0.0:
        tr = d0 + d1 + d2 + wx * wx + wy * wy + wz * wz
        rr = r * r
        if tr > 0.0:
            beta = math.sqrt(tr / (3.0 * rr))
            f1, f2 = 1.0 + 1.0 / beta, 1.0 + beta
        else:
            f1, f2 = 0.0, 1.0
        d0, d1, d2 = f1 * d0 + f2 * rr, f1 * d1 + f2 * rr, f1 * d2 + f2 * rr
        k = math.sqrt(f1)
        wx, wy, wz = k * wx, k * wy, k * wz
    if d0 + d1 + d2 + wx * wx + wy * wy + wz * wz <= 0.0:
        # tau_hi = 0 and no error: the set is the point itself; keep Q invertible.
        d0 = d1 = d2 = 1e-18
    lo = math.sqrt(min(d0, d1, d2))
    hi = math.sqrt(max(d0, d1, d2) + wx * wx + wy * wy + wz * wz)
    return (d0, d1, d2, wx, wy, wz, lo, hi)


def predict(sample: StandOnSample, limits: MotionLimits, t: float) -> InclusionSet:
    """``P_S(t)``: two acceleration ellipsoids (minimum-volume and flat cylinder covers)
    intersected with the speed ball.

    Parameters
    ----------
    sample : StandOnSample
        Last received stand-on state and its timing interval on the give-way clock.
    limits : MotionLimits
        The stand-on's motion bounds.
    t : float
        Give-way time [s], ``t >= sample.t_lo_s``.

    Returns
    -------
    InclusionSet
        Contains the stand-on's true position at ``t`` for every motion within ``limits``.
    """
    e_min, e_flat = _acceleration_members(sample, limits, t, (MIN_VOLUME_ALPHA, FLAT_ALPHA))
    return InclusionSet(float(t), (e_min, e_flat, speed_ball(sample, limits, t)))


def predict_over(sample: StandOnSample, limits: MotionLimits, t_a: float, t_b: float
                 ) -> InclusionSet:
    """A set containing the stand-on's position at **every** time in ``[t_a, t_b]``.

    Widening the sample's timing interval by ``t_b - t_a`` on the late side turns the
    elapsed-time range at ``t_b`` into ``[t_a - t_hi, t_b - t_lo]``: exactly the union over the
    window, so the same construction (and its soundness argument) applies.
    """
    if t_b < t_a:
        raise ValueError(f"predict_over needs t_a <= t_b, got [{t_a}, {t_b}]")
    widened = _widened(sample, t_b - t_a)
    s = predict(widened, limits, t_b)
    return InclusionSet(float(t_a), s.ellipsoids)


def _widened(sample: StandOnSample, dt: float) -> StandOnSample:
    """``sample`` with ``t_hi_s`` later by ``dt >= 0`` (skips re-validation: hot path)."""
    w = object.__new__(StandOnSample)
    for name in StandOnSample.__slots__:
        object.__setattr__(w, name, getattr(sample, name))
    object.__setattr__(w, "t_hi_s", sample.t_hi_s + dt)
    return w


def distance_extrema_over(sample: StandOnSample, limits: MotionLimits, path, t0: float,
                          t1: float, dt_s: float) -> tuple[float, float, float, float]:
    """Sound bounds of ``dist_min`` and ``dist_max`` from ``path(t)`` to ``P_S(t)`` on ``[t0, t1]``.

    The interval is cut into windows of ``dt_s``; on each the stand-on lies in
    :func:`predict_over` and the give-way within ``speed * dt/2`` of the window's midpoint.

    Parameters
    ----------
    path : callable
        ``path(t) -> (p (3,), speed_bound_mps)`` or ``(p, speed_bound_mps, err_m)``: the
        give-way's planned position [m, ENU] (within ``err_m`` of the true planned one,
        e.g. when read from a grid), and a bound on its speed [m/s] around ``t``.

    Returns
    -------
    (d_min_lower_m, t_at_min_s, d_max_upper_m, t_at_max_s)
        Window start times are reported.
    """
    d_min, t_min, d_max, t_max = math.inf, t0, -math.inf, t0
    for ta, tb in _windows(t0, t1, dt_s):
        w, v_path, err = _path_at(path, 0.5 * (ta + tb))
        s = predict_over(sample, limits, ta, tb)
        slack = 0.5 * (tb - ta) * v_path + err
        lo = s.min_distance(w) - slack
        hi = s.max_distance(w) + slack
        if lo < d_min:
            d_min, t_min = lo, ta
        if hi > d_max:
            d_max, t_max = hi, ta
    return max(d_min, 0.0), t_min, d_max, t_max


def first_crossing(sample: StandOnSample, limits: MotionLimits, path, t0: float, t1: float,
                   dt_s: float, lower_m: float, upper_m: float, dt_max_s: float | None = None
                   ) -> float | None:
    """First time in ``[t0, t1]`` at which ``P_S`` may come within ``lower_m`` of ``path`` or
    reach beyond ``upper_m``; ``None`` if it cannot on the interval.

    Windows are checked with the sound bounds of :func:`distance_extrema_over` and the
    answer is the start of the first failing window of length ``dt_s``, so it is never later
    than the true crossing. Far from the thresholds the windows grow (up to ``dt_max_s``,
    default ``dt_s``): a window of length ``L`` is tried with ``L`` set by the current
    margin and halved down to ``dt_s`` when its check fails. Step sizes are a heuristic;
    only checked windows are ever skipped, which keeps the answer sound.

    The search is the kernel :func:`_scan`; it hands back to this loop for a path position
    it cannot read itself (``path`` is not a :class:`GridPath`, or the time is off its grid)
    and for a member's exact (Newton) distance, which needs numpy's ``eigh``.
    """
    if not (dt_s > 0.0 and t1 >= t0):
        raise ValueError(f"need dt_s > 0 and t1 >= t0, got dt_s={dt_s}, [{t0}, {t1}]")
    if t0 < t1 - 1e-12:
        _elapsed(sample, t0)  # refuses a search from before the sample, as the windows would
    dt_max = dt_s if dt_max_s is None else max(dt_max_s, dt_s)
    grid = path.consts() if isinstance(path, GridPath) else _NO_GRID
    c = (*grid[1:], float(np.linalg.norm(sample.velocity_mps)), float(limits.a_norm_max_mps2),
         sample.t_lo_s, sample.t_hi_s, float(t1), float(dt_s), float(dt_max), float(lower_m),
         float(upper_m), float(math.isfinite(lower_m)), float(math.isfinite(upper_m)))
    k = _light_consts(sample, limits)
    state = (float(t0), -1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0)  # t, length, path there, start
    given = False
    while True:
        code, state, q, centre, terms = _scan(k, c, grid[0], state, given)
        given = True
        if code == _SCAN_DONE:
            return None
        if code == _SCAN_CROSSED:
            return state[0]
        if code == _SCAN_PATH:
            w, v_path, err = _path_at(path, q)
            state = (*state[:2], float(w[0]), float(w[1]), float(w[2]), float(v_path),
                     float(err), state[7])
        elif _member_ellipsoid(np.array(centre), terms).min_distance(state[2:5]) > q:
            state = (*state[:7], _SCAN_EXCEEDS)  # Newton: this member is far enough
        else:
            state = (*state[:7], state[7] + 1)  # Newton: not this one; on to the next


class GridPath:
    """``path(t) -> (p, v_bound, err)`` from positions on a grid of times (the event
    generator's sampled plans): the nearest grid point, at most ``step_s / 2`` away in time,
    so within ``err = v_bound * step_s / 2`` of the planned position (the searches add it to
    their slack and stay sound); off the grid, the trajectory itself. :func:`first_crossing`
    reads the grid in its kernel."""

    __slots__ = ("_traj", "_grid", "_t0", "_step", "_n", "_v", "_err", "_lo", "_hi")

    def __init__(self, traj, grid: np.ndarray, t0: float, t1: float, step_s: float,
                 v_bound: float) -> None:
        """``grid[i]``: ``traj`` at ``t0 + i step_s``, covering ``[t0, t1]``."""
        self._traj, self._grid = traj, np.ascontiguousarray(grid, dtype=float)
        self._t0, self._step, self._n = float(t0), float(step_s), grid.shape[0] - 1
        self._v, self._err = float(v_bound), 0.5 * float(step_s) * float(v_bound)
        self._lo, self._hi = t0 - 0.5 * step_s, t1 + 0.5 * step_s

    def __call__(self, t: float) -> tuple[np.ndarray, float, float]:
        if t < self._lo or t > self._hi:
            return np.asarray(self._traj.eval(t), dtype=float), self._v, 0.0
        return self._grid[_grid_index(self._t0, self._step, self._n, t)], self._v, self._err

    def consts(self) -> tuple:
        """``(grid, t0, step, n, v_bound, err, lo, hi)`` for :func:`_scan`."""
        return (self._grid, self._t0, self._step, float(self._n), self._v, self._err,
                self._lo, self._hi)


#: :func:`_scan`'s grid constants without a grid (every position asked of the path).
_NO_GRID = (np.zeros((1, 3)), 0.0, 1.0, -1.0, 0.0, 0.0, math.inf, -math.inf)
#: :func:`_scan`'s answers: no crossing; a crossing at ``state[0]``; a path position
#: wanted at ``q``; a member's Newton distance wanted (``centre``, ``terms``; threshold ``q``).
_SCAN_DONE, _SCAN_CROSSED, _SCAN_PATH, _SCAN_NEWTON = 0, 1, 2, 3
#: ``state[7]`` once the lower threshold's test has passed (members are 0-2, and 3 means
#: none is left to decide).
_SCAN_EXCEEDS = 4


@kernel
def _round_half_even(x: float) -> int:
    """``round(x)`` as Python rounds a float (ties to even), compiled or not."""
    r = math.floor(x)
    d = x - r
    if d > 0.5 or (d == 0.5 and r - 2.0 * math.floor(0.5 * r) != 0.0):
        r += 1.0
    return int(r)


@kernel
def _grid_index(t0: float, step: float, n: int, t: float) -> int:
    """The grid point nearest ``t`` (clamped to the grid)."""
    return min(max(_round_half_even((t - t0) / step), 0), n)


@kernel
def _pymin(a: float, b: float) -> float:
    return b if b < a else a  # Python's min(a, b), NaN included


@kernel
def _pymax(a: float, b: float) -> float:
    return b if b > a else a  # Python's max(a, b), NaN included


@kernel
def _scan(k: tuple, c: tuple, grid, state: tuple, given: bool):
    """:func:`first_crossing`'s windows from ``state`` = ``(t, length, wx, wy, wz, v_path,
    err, start)`` (``length < 0``: a window still to size at ``t``; ``w, v_path, err``: the
    path at the point asked for when ``given``; ``start``: the member of the lower test to
    go on from, ``_SCAN_EXCEEDS`` once it passed) until an answer or something only the
    caller can compute. Returns ``(code, state, q, centre, terms)``; ``c`` holds the grid's
    constants (:meth:`GridPath.consts` without the array), the sample's and the limits'
    rates, and the search's parameters (:func:`first_crossing`)."""
    g_t0, g_step, g_n, g_v, g_err, g_lo, g_hi = c[0], c[1], c[2], c[3], c[4], c[5], c[6]
    v0, a_norm, t_lo, t_hi, t1, dt_s, dt_max = c[7], c[8], c[9], c[10], c[11], c[12], c[13]
    lower_m, upper_m, check_lo, check_hi = c[14], c[15], c[16] != 0.0, c[17] != 0.0
    t, length, wx, wy, wz, v_path, err, start = state
    none3 = (0.0, 0.0, 0.0)
    none8 = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    while True:
        if length < 0.0 and not t < t1 - 1e-12:
            return _SCAN_DONE, (t, length, wx, wy, wz, v_path, err, start), 0.0, none3, none8
        tb = t + length
        q = t if length < 0.0 else 0.5 * (t + tb)
        if not given:
            if not g_lo <= q <= g_hi:
                return (_SCAN_PATH, (t, length, wx, wy, wz, v_path, err, start), q, none3,
                        none8)
            i = _grid_index(g_t0, g_step, int(g_n), q)
            wx, wy, wz = float(grid[i, 0]), float(grid[i, 1]), float(grid[i, 2])
            v_path, err = g_v, g_err
        given = False
        x = (wx, wy, wz)
        if length < 0.0:
            # The margin guess uses the cheap member bounds (speed ball and outer radius).
            margin = _light_margin(k, _pymax(t - t_hi, 0.0), t - t_lo, x, lower_m, upper_m,
                                   check_lo, check_hi)
            # Rough rate at which the margin can shrink now, for the step-size guess only.
            rate = k[15] + v0 + a_norm * (t - t_lo)
            length = _pymin(_pymin(_pymax(margin / (rate + v_path), dt_s), dt_max), t1 - t)
            start = 0
            continue
        tau_lo, tau_hi = _pymax(tb - (t_hi + (tb - t)), 0.0), tb - t_lo
        slack = 0.5 * length * v_path + err
        ok = True
        if check_lo and start != _SCAN_EXCEEDS:
            answer, j, centre, terms = _light_exceeds_from(k, tau_lo, tau_hi, x,
                                                           lower_m + slack, start)
            if answer == _LIGHT_NEWTON:
                return (_SCAN_NEWTON, (t, length, wx, wy, wz, v_path, err, j),
                        lower_m + slack, centre, terms)
            ok = answer == _LIGHT_YES
        if ok and check_hi:
            ok = _light_max_distance(k, tau_lo, tau_hi, x) + slack < upper_m
        start = 0
        if ok:
            t, length = tb, -1.0
        elif length <= dt_s * (1.0 + 1e-9):
            return _SCAN_CROSSED, (t, length, wx, wy, wz, v_path, err, start), 0.0, none3, none8
        else:
            length = _pymax(0.5 * length, dt_s)


# The crossing search's sets as plain floats: ``(centre, a_lo, a_hi, terms)`` per member of
# predict's set (same order, same arithmetic). The cheap bounds decide most windows; the
# shape matrix is only built for Newton's distance.


def _light_consts(sample: StandOnSample, limits: MotionLimits) -> tuple[float, ...]:
    """:func:`_terms_consts` of predict's two members, then ``v_max``."""
    return (*_terms_consts(sample, limits, (MIN_VOLUME_ALPHA, FLAT_ALPHA)),
            float(limits.v_max_mps))


@kernel
def _light_members(k: tuple[float, ...], tau_lo: float, tau_hi: float):
    """Predict's members as floats: the acceleration members' centre and terms, and the
    speed ball's terms (centred on the sample's position ``k[0:3]``)."""
    c, hx, hy, hz, s2, tr2, r = _chord_terms(k, tau_lo, tau_hi)
    m0 = _sum_terms(k[11] * s2, k[12] * s2, hx, hy, hz, tr2, r)
    m1 = _sum_terms(k[13] * s2, k[14] * s2, hx, hy, hz, tr2, r)
    rb = max(k[15] * tau_hi + k[9], 1e-9)
    rr = rb * rb
    return c, m0, m1, (rr, rr, rr, 0.0, 0.0, 0.0, rb, rb)


@kernel
def _member_dist(k: tuple[float, ...], c: tuple[float, float, float], i: int,
                 x: tuple[float, float, float]) -> float:
    """Distance from ``x`` to member ``i``'s centre (0, 1: ``c``; 2: the ball's)."""
    if i == 2:
        c = (k[0], k[1], k[2])
    dx, dy, dz = x[0] - c[0], x[1] - c[1], x[2] - c[2]
    return math.sqrt(dx * dx + dy * dy + dz * dz)


@kernel
def _light_margin(k: tuple[float, ...], tau_lo: float, tau_hi: float,
                  x: tuple[float, float, float], lower_m: float, upper_m: float,
                  check_lo: bool, check_hi: bool) -> float:
    """The crossing search's margin guess from the members' cheap bounds: how far the set
    is from coming within ``lower_m`` of ``x`` or reaching beyond ``upper_m``."""
    c, m0, m1, ball = _light_members(k, tau_lo, tau_hi)
    n0, n1, n2 = _member_dist(k, c, 0, x), _member_dist(k, c, 1, x), _member_dist(k, c, 2, x)
    margin = math.inf
    if check_lo:
        margin = max(max(n0 - m0[7], n1 - m1[7], n2 - ball[7]), 0.0) - lower_m
    if check_hi:
        margin = min(margin, upper_m - min(n0 + m0[7], n1 + m1[7], n2 + ball[7]))
    return margin


@kernel
def _light_max_distance(k: tuple[float, ...], tau_lo: float, tau_hi: float,
                        x: tuple[float, float, float]) -> float:
    """:meth:`InclusionSet.max_distance` of the light set at ``[tau_lo, tau_hi]``."""
    c, m0, m1, ball = _light_members(k, tau_lo, tau_hi)
    return min(_member_dist(k, c, 0, x) + m0[7], _member_dist(k, c, 1, x) + m1[7],
               _member_dist(k, c, 2, x) + ball[7])


#: :func:`_light_exceeds_from` answers: the set is farther; it is not; Newton must decide.
_LIGHT_NO, _LIGHT_YES, _LIGHT_NEWTON = 0, 1, 2


@kernel
def _light_exceeds_from(k: tuple[float, ...], tau_lo: float, tau_hi: float,
                        x: tuple[float, float, float], threshold_m: float, start: int):
    """:meth:`InclusionSet.min_distance_exceeds` from the members' bounds, members taken
    ball first (the cheapest to decide), from the ``start``-th on. Returns ``(answer, i,
    centre, terms)``; for ``_LIGHT_NEWTON``, member ``i``'s centre and terms, whose exact
    distance the caller computes before going on from ``i + 1``."""
    c, m0, m1, ball = _light_members(k, tau_lo, tau_hi)
    for j in range(start, 3):
        i = 2 - j
        m = ball if i == 2 else (m1 if i == 1 else m0)
        n = _member_dist(k, c, i, x)
        if n - m[7] > threshold_m:
            return _LIGHT_YES, j, c, m
        if n - m[6] <= threshold_m:
            continue
        cc = (k[0], k[1], k[2]) if i == 2 else c
        return _LIGHT_NEWTON, j, cc, m
    return _LIGHT_NO, 3, c, m0


def _elapsed_over(sample: StandOnSample, t_a: float, t_b: float) -> tuple[float, float]:
    """:func:`_elapsed` at ``t_b`` of :func:`predict_over`'s widened sample (not built)."""
    if t_b < t_a:
        raise ValueError(f"predict_over needs t_a <= t_b, got [{t_a}, {t_b}]")
    if t_b < sample.t_lo_s:
        raise ValueError(f"t={t_b} precedes the sample interval start t_lo_s={sample.t_lo_s}")
    return max(t_b - (sample.t_hi_s + (t_b - t_a)), 0.0), t_b - sample.t_lo_s


def _path_at(path, t: float) -> tuple:
    r = path(t)
    return (r[0], r[1], 0.0) if len(r) == 2 else r


def _windows(t0: float, t1: float, dt_s: float):
    if not (dt_s > 0.0 and t1 >= t0):
        raise ValueError(f"need dt_s > 0 and t1 >= t0, got dt_s={dt_s}, [{t0}, {t1}]")
    n = max(int(math.ceil((t1 - t0) / dt_s - 1e-9)), 1)
    edges = np.linspace(t0, t1, n + 1)
    return zip(edges[:-1].tolist(), edges[1:].tolist(), strict=True)


# ---------------------------------------------------------------------------------------
# Circular movement (thesis Assumption 1.3): phase interval and heights.
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class CircularLimits:
    """Stand-on bounds on a circle of radius ``radius_m`` (Assumption 1.3, (1.11)).

    Attributes
    ----------
    radius_m : float
        Circle radius ``r`` [m].
    v_min_mps, v_max_mps : float
        Path speed range ``v_S,min <= ||v_S|| <= v_S,max`` [m/s], one direction of rotation.
    a_t_max_mps2 : float
        Tangential acceleration bound during a speed change [m/s^2].
    v_z_max_mps, a_z_max_mps2 : float
        Vertical speed and acceleration bounds during a height change [m/s, m/s^2].
    z_l_m, z_h_m : float
        The two allowed heights (1.6) [m, ENU up].
    direction : int
        +1 counter-clockwise (mathematically positive), -1 clockwise.
    """

    radius_m: float
    v_min_mps: float
    v_max_mps: float
    a_t_max_mps2: float
    v_z_max_mps: float
    a_z_max_mps2: float
    z_l_m: float
    z_h_m: float
    direction: int = 1

    def __post_init__(self) -> None:
        if not (self.radius_m > 0.0):
            raise ValueError(f"CircularLimits.radius_m must be > 0, got {self.radius_m}")
        if not (0.0 <= self.v_min_mps <= self.v_max_mps):
            raise ValueError("CircularLimits needs 0 <= v_min_mps <= v_max_mps, got "
                             f"{self.v_min_mps}, {self.v_max_mps}")
        for name in ("a_t_max_mps2", "v_z_max_mps", "a_z_max_mps2"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"CircularLimits.{name} must be > 0, got {getattr(self, name)}")
        # z_l = z_h: one height (ground robots, whose formation has no height change)
        if not self.z_l_m <= self.z_h_m:
            raise ValueError(f"CircularLimits needs z_l_m <= z_h_m, got {self.z_l_m}, "
                             f"{self.z_h_m}")
        if self.direction not in (1, -1):
            raise ValueError(f"CircularLimits.direction must be +1 or -1, got {self.direction}")


@dataclass(frozen=True, slots=True)
class CircularSample:
    """Stand-on state on its circle: phase [rad], path speed [m/s], height [m], v_z [m/s]."""

    phase_rad: float
    speed_mps: float
    z_m: float
    v_z_mps: float
    t_lo_s: float
    t_hi_s: float
    phase_error_rad: float = 0.0
    z_error_m: float = 0.0


@dataclass(frozen=True, slots=True)
class CircularInclusion:
    """Phase interval ``[phi_lo, phi_hi]`` (unwrapped, rad) and height interval ``[z_lo, z_hi]``."""

    t_s: float
    phase_lo_rad: float
    phase_hi_rad: float
    z_lo_m: float
    z_hi_m: float

    def contains(self, phase_rad: float, z_m: float, tol: float = 1e-9) -> bool:
        """``phase_rad`` unwrapped consistently with the sample's phase."""
        return (self.phase_lo_rad - tol <= phase_rad <= self.phase_hi_rad + tol
                and self.z_lo_m - tol <= z_m <= self.z_hi_m + tol)


def _bounded_travel(x0: float, v0: float, v_lo: float, v_hi: float, a: float, tau: float,
                    upper: bool) -> float:
    """Extreme of ``x(tau)`` with ``dx/dt in [v_lo, v_hi]`` and ``|d2x/dt2| <= a`` from ``v0``.

    The extreme accelerates at ``+-a`` until the rate saturates, then holds it:
    ``x = x0 + int_0^tau clip(v0 +- a s, v_lo, v_hi) ds``.
    """
    v0 = min(max(v0, v_lo), v_hi)
    target = v_hi if upper else v_lo
    t_sat = abs(target - v0) / a
    if tau <= t_sat:
        sign = 1.0 if upper else -1.0
        return x0 + v0 * tau + sign * 0.5 * a * tau * tau
    return x0 + 0.5 * (v0 + target) * t_sat + target * (tau - t_sat)


def predict_circular(sample: CircularSample, limits: CircularLimits, t: float
                     ) -> CircularInclusion:
    """Phase and height inclusion of the stand-on on its circle at give-way time ``t``.

    The phase rate lies in ``[v_min, v_max]/r`` (signed by the direction) and changes at most
    at ``a_t/r``; the lower bound is non-decreasing in ``tau`` and the upper bound too, so the
    union over ``tau in [tau_lo, tau_hi]`` is ``[lower(tau_lo), upper(tau_hi)]`` (for
    direction +1; mirrored for -1). Height: the same with ``|v_z| <= v_z,max`` and
    ``|a_z| <= a_z,max``, clipped to ``[z_l, z_h]`` (1.6); the vertical bounds are not
    monotone in ``tau``, so both ends are taken and the hull formed.
    """
    if t < sample.t_lo_s:
        raise ValueError(f"t={t} precedes the sample interval start t_lo_s={sample.t_lo_s}")
    tau_lo, tau_hi = max(t - sample.t_hi_s, 0.0), t - sample.t_lo_s
    r = limits.radius_m
    w_lo, w_hi = limits.v_min_mps / r, limits.v_max_mps / r
    alpha = limits.a_t_max_mps2 / r
    d = limits.direction
    w0 = sample.speed_mps / r
    # Work in the direction of rotation (u = d * phi), where rates are positive.
    u0 = d * sample.phase_rad
    u_lo = _bounded_travel(u0, w0, w_lo, w_hi, alpha, tau_lo, upper=False)
    u_hi = _bounded_travel(u0, w0, w_lo, w_hi, alpha, tau_hi, upper=True)
    e = sample.phase_error_rad
    if d == 1:
        ph_lo, ph_hi = u_lo - e, u_hi + e
    else:
        ph_lo, ph_hi = -u_hi - e, -u_lo + e
    vz = limits.v_z_max_mps
    zs_lo = [_bounded_travel(sample.z_m, sample.v_z_mps, -vz, vz, limits.a_z_max_mps2, tau,
                             upper=False) for tau in (tau_lo, tau_hi)]
    zs_hi = [_bounded_travel(sample.z_m, sample.v_z_mps, -vz, vz, limits.a_z_max_mps2, tau,
                             upper=True) for tau in (tau_lo, tau_hi)]
    z_lo = max(min(zs_lo) - sample.z_error_m, limits.z_l_m - sample.z_error_m)
    z_hi = min(max(zs_hi) + sample.z_error_m, limits.z_h_m + sample.z_error_m)
    return CircularInclusion(float(t), ph_lo, ph_hi, z_lo, z_hi)
