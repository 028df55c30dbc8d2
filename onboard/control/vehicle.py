"""Vehicle parameters (a vehicle is data, not code) and the X-layout rotor allocation.

A quadrotor is described by a TOML file in ``onboard/data/vehicles`` (see docs/vehicle.md for
each field). :func:`onboard.config.vehicles.load_vehicle` reads and validates it into a frozen
:class:`VehicleParams`; a bad file raises :class:`VehicleParamsError` naming the field and its
allowed range.

Rotor layout (body FLU, x forward, y left, z up), numbered as PX4's quad-X mixer::

        3 (front-left, CW)     1 (front-right, CCW)
                        \\   /
                         [+]        x forward, y left
                        /   \\
        2 (rear-left, CCW)     4 (rear-right, CW)

Each rotor at ``d = arm_m / sqrt(2)`` along both body axes produces thrust
``f_i = k_eta n_i^2`` along body z and a reaction yaw moment ``k_m n_i^2``; a rotor spinning
counter-clockwise seen from above pushes the body clockwise (negative z moment). Hence with
``kappa = k_m / k_eta``::

    T     = f1 + f2 + f3 + f4
    tau_x = d (-f1 + f2 + f3 - f4)
    tau_y = d (-f1 + f2 - f3 + f4)
    tau_z = kappa (-f1 - f2 + f3 + f4)

The thesis' actuator limit (1.9), ``n_min <= n_i <= n_max``, is ``rotor_min_radps`` /
``rotor_max_radps`` here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from onboard.control.jit import kernel

__all__ = [
    "GRAVITY_MPS2",
    "VehicleParams",
    "VehicleParamsError",
    "MixerResult",
    "allocate",
]

GRAVITY_MPS2 = 9.80665  # standard gravity g_n [m/s^2] (CGPM 1901), as the rest of the stack
_SQRT_HALF = math.sqrt(0.5)

# Row signs of the allocation (rotors 1..4) for tau_x, tau_y, tau_z; see the module docstring.
_SX = (-1.0, 1.0, 1.0, -1.0)
_SY = (-1.0, 1.0, -1.0, 1.0)
_SZ = (-1.0, -1.0, 1.0, 1.0)

# Allowed ranges (inclusive low, inclusive high) of the scalar fields. Wide on purpose: they
# catch unit slips (grams for kilograms, rpm for rad/s), not design choices.
_RANGES: dict[str, tuple[float, float]] = {
    "mass_kg": (1e-3, 50.0),
    "arm_m": (1e-3, 5.0),
    "k_eta": (1e-12, 1e-2),
    "k_m": (0.0, 1e-2),
    "tau_m_s": (1e-4, 1.0),
    "rotor_min_radps": (0.0, 1e5),
    "rotor_max_radps": (1.0, 1e5),
    # A declared tracking bound of a millimetre or of ten metres is a unit slip, not a vehicle.
    "tracking_bound_m": (1e-3, 10.0),
}
_VEC_RANGES: dict[str, tuple[float, float]] = {
    "inertia_kgm2": (1e-9, 100.0),
    "drag_n_per_mps": (0.0, 100.0),
}
_TEXT_FIELDS = ("name", "description", "source")


class VehicleParamsError(ValueError):
    """A vehicle parameter (file) is invalid; ``field`` names the offending field."""

    def __init__(self, field_name: str, message: str, path: str | None = None) -> None:
        where = f"{path}: " if path else ""
        super().__init__(f"{where}{field_name}: {message}")
        self.field = field_name
        self.path = path


def _check_scalar(name: str, value: Any) -> float:
    lo, hi = _RANGES[name]
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise VehicleParamsError(name, f"must be a number in [{lo:g}, {hi:g}], got {value!r}")
    v = float(value)
    if not (math.isfinite(v) and lo <= v <= hi):
        raise VehicleParamsError(name, f"must be in [{lo:g}, {hi:g}], got {v!r}")
    return v


def _check_vec3(name: str, value: Any) -> NDArray[np.float64]:
    lo, hi = _VEC_RANGES[name]
    try:
        arr = np.array(value, dtype=float).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise VehicleParamsError(name, f"must be 3 numbers in [{lo:g}, {hi:g}]") from exc
    if arr.shape != (3,) or not np.all(np.isfinite(arr)) or np.any(arr < lo) or np.any(arr > hi):
        raise VehicleParamsError(
            name, f"must be 3 finite numbers, each in [{lo:g}, {hi:g}], got {value!r}"
        )
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, slots=True, eq=False)
class VehicleParams:
    """Physical parameters of an X-layout quadrotor (SI units, body frame FLU).

    Parameters
    ----------
    name : str
        Short identifier (file stem by convention).
    mass_kg : float
        Total mass ``m``.
    inertia_kgm2 : ndarray, shape (3,)
        Principal moments of inertia ``diag(J)`` about body x, y, z.
    arm_m : float
        Distance from the centre of mass to each rotor axis.
    k_eta : float
        Rotor thrust coefficient, ``f_i = k_eta n_i^2`` [N/(rad/s)^2].
    k_m : float
        Rotor yaw-moment coefficient, ``m_i = k_m n_i^2`` [N m/(rad/s)^2].
    tau_m_s : float
        Rotor first-order time constant ``tau_m`` [s].
    rotor_min_radps, rotor_max_radps : float
        Rotor speed limits ``n_min``, ``n_max`` of thesis (1.9) [rad/s].
    tracking_bound_m : float
        Declared bound on this vehicle's position tracking error ``||p - p_ref||`` [m]: the
        ``e_S`` / ``e_G`` of the separation margins when it flies that role (fitted by
        ``giveway calibrate tracking``; docs/vehicle.md). Monitored in flight.
    drag_n_per_mps : ndarray, shape (3,)
        Linear rotor-drag coefficients along body x, y, z [N/(m/s)] (Faessler et al. 2018:
        ``F_drag = -R diag(drag) R^T v_air``); only used when the simulator enables drag.
    description, source : str
        Free text: what the vehicle is and where the numbers come from.
    """

    name: str
    mass_kg: float
    inertia_kgm2: NDArray[np.float64]
    arm_m: float
    k_eta: float
    k_m: float
    tau_m_s: float
    rotor_min_radps: float
    rotor_max_radps: float
    tracking_bound_m: float
    drag_n_per_mps: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))
    description: str = ""
    source: str = ""

    def __post_init__(self) -> None:
        for name in _RANGES:
            object.__setattr__(self, name, _check_scalar(name, getattr(self, name)))
        for name in _VEC_RANGES:
            object.__setattr__(self, name, _check_vec3(name, getattr(self, name)))
        for name in _TEXT_FIELDS:
            if not isinstance(getattr(self, name), str):
                raise VehicleParamsError(name, "must be a string")
        if not self.name:
            raise VehicleParamsError("name", "must be a non-empty string")
        if self.rotor_min_radps >= self.rotor_max_radps:
            raise VehicleParamsError(
                "rotor_min_radps",
                f"must be below rotor_max_radps={self.rotor_max_radps:g}, "
                f"got {self.rotor_min_radps:g}",
            )
        weight = self.mass_kg * GRAVITY_MPS2
        if self.thrust_max_n <= weight:
            raise VehicleParamsError(
                "rotor_max_radps",
                f"max thrust 4 k_eta n_max^2 = {self.thrust_max_n:.4g} N must exceed the "
                f"weight {weight:.4g} N (needs n_max > {self.hover_rotor_radps:.4g} rad/s)",
            )
        if self.thrust_min_n >= weight:
            raise VehicleParamsError(
                "rotor_min_radps",
                f"min thrust {self.thrust_min_n:.4g} N must be below the weight {weight:.4g} N",
            )

    # ---- derived quantities -------------------------------------------------------------
    @property
    def rotor_thrust_max_n(self) -> float:
        """Thrust of one rotor at ``n_max`` [N]."""
        return self.k_eta * self.rotor_max_radps**2

    @property
    def rotor_thrust_min_n(self) -> float:
        """Thrust of one rotor at ``n_min`` [N]."""
        return self.k_eta * self.rotor_min_radps**2

    @property
    def thrust_max_n(self) -> float:
        """Collective thrust with all rotors at ``n_max`` [N]; the MAVLink thrust scale."""
        return 4.0 * self.rotor_thrust_max_n

    @property
    def thrust_min_n(self) -> float:
        """Collective thrust with all rotors at ``n_min`` [N]."""
        return 4.0 * self.rotor_thrust_min_n

    @property
    def hover_rotor_radps(self) -> float:
        """Rotor speed that holds the weight with four equal rotors [rad/s]."""
        return math.sqrt(self.mass_kg * GRAVITY_MPS2 / (4.0 * self.k_eta))

    @property
    def hover_thrust_norm(self) -> float:
        """Hover collective thrust / ``thrust_max_n`` (PX4's hover throttle, 0..1)."""
        return self.mass_kg * GRAVITY_MPS2 / self.thrust_max_n

    @property
    def thrust_to_weight(self) -> float:
        """``thrust_max_n / (m g)``."""
        return self.thrust_max_n / (self.mass_kg * GRAVITY_MPS2)

    @property
    def lever_m(self) -> float:
        """Roll/pitch lever arm ``d = arm_m / sqrt(2)`` of each rotor [m]."""
        return self.arm_m * math.sqrt(0.5)

    @property
    def rotor_positions_m(self) -> NDArray[np.float64]:
        """Rotor positions in body FLU, shape (4, 3), in rotor order 1..4 [m]."""
        d = self.lever_m
        return np.array([[d, -d, 0.0], [-d, d, 0.0], [d, d, 0.0], [-d, -d, 0.0]])

    @property
    def allocation_matrix(self) -> NDArray[np.float64]:
        """``A`` with ``(T, tau_x, tau_y, tau_z) = A @ (f_1..f_4)``, shape (4, 4)."""
        d, kappa = self.lever_m, self.k_m / self.k_eta
        return np.array([[1.0] * 4, [d * s for s in _SX], [d * s for s in _SY],
                         [kappa * s for s in _SZ]])

    def to_dict(self) -> dict[str, Any]:
        """Plain-Python form (TOML-writable): the inverse of ``VehicleParams(**d)``."""
        out: dict[str, Any] = {}
        for name in ("name", "description", "source", *_RANGES, *_VEC_RANGES):
            v = getattr(self, name)
            out[name] = v.tolist() if isinstance(v, np.ndarray) else v
        return out


@dataclass(frozen=True, slots=True, eq=False)
class MixerResult:
    """Output of :func:`allocate`.

    Attributes
    ----------
    rotor_radps : ndarray, shape (4,)
        Rotor speed commands within ``[n_min, n_max]`` [rad/s].
    saturated : bool
        True if any of collective thrust, roll/pitch or yaw torque had to be reduced.
    """

    rotor_radps: NDArray[np.float64]
    saturated: bool


def allocate(params: VehicleParams, thrust_n: float, torque_nm: ArrayLike) -> MixerResult:
    """Rotor speeds for a collective thrust and body torque, saturating in priority order.

    The desired wrench is inverted exactly when it is reachable. Otherwise the roll/pitch
    torque is kept first (scaled down only if its rotor-thrust spread alone exceeds the
    rotor range), then the collective thrust is shifted as little as possible into the
    range left, and the yaw torque is scaled down last: attitude, which keeps the vehicle
    upright, outranks climb rate, which outranks heading.

    Parameters
    ----------
    params : VehicleParams
    thrust_n : float
        Collective thrust ``T`` along body z [N].
    torque_nm : array_like, shape (3,)
        Body torque ``(tau_x, tau_y, tau_z)`` in FLU [N m].

    Returns
    -------
    MixerResult
    """
    tx, ty, tz = (float(v) for v in torque_nm)
    if not all(math.isfinite(v) for v in (thrust_n, tx, ty, tz)):
        raise ValueError(f"thrust_n and torque_nm must be finite, got {thrust_n}, {torque_nm}")
    rotor, saturated = _allocate_scalar(params, float(thrust_n), tx, ty, tz)
    return MixerResult(np.array(rotor), saturated)


def _allocate_scalar(
    params: VehicleParams, thrust_n: float, tx: float, ty: float, tz: float
) -> tuple[list[float], bool]:
    """Scalar core of :func:`allocate` (the vehicle's numbers taken from ``params``)."""
    rotor, saturated = _allocate_kernel(
        (float(params.k_eta), float(params.rotor_min_radps), float(params.rotor_max_radps),
         float(params.arm_m), float(params.k_m)), thrust_n, tx, ty, tz)
    return list(rotor), saturated


@kernel
def _allocate_kernel(vc: tuple[float, ...], thrust_n: float, tx: float, ty: float, tz: float
                     ) -> tuple[tuple[float, float, float, float], bool]:
    """Scalar core of :func:`allocate`: no numpy and no loops, it runs in the 1 kHz loop.

    ``vc`` is ``(k_eta, n_min, n_max, arm_m, k_m)`` of the vehicle. Per-rotor thrust =
    collective/4 + roll/pitch part + yaw part, with the signs of the allocation rows (module
    docstring): roll/pitch parts (-a-b, a+b, a-b, -a+b) for ``a = tau_x/(4d)``,
    ``b = tau_y/(4d)``; yaw parts (-y, -y, y, y) for ``y = tau_z/(4 kappa)``.
    """
    k_eta, n_lo, n_hi, arm_m, k_m = vc
    f_lo, f_hi = k_eta * n_lo * n_lo, k_eta * n_hi * n_hi
    d4 = 4.0 * arm_m * _SQRT_HALF
    a, b = tx / d4, ty / d4
    y = tz * k_eta / (4.0 * k_m) if k_m > 0.0 else 0.0
    # The roll/pitch parts come in +- pairs, so their spread is twice the larger magnitude.
    half = max(abs(a + b), abs(a - b))
    saturated = False
    if 2.0 * half > f_hi - f_lo:
        s = (f_hi - f_lo) / (2.0 * half)
        a, b, half = a * s, b * s, half * s
        saturated = True
    col = 0.25 * thrust_n
    if col < f_lo + half:
        col, saturated = f_lo + half, True
    elif col > f_hi - half:
        col, saturated = f_hi - half, True
    base = (col - a - b, col + a + b, col + a - b, col - a + b)
    # Largest share lam of the yaw part that keeps every rotor in range.
    lam = 1.0
    if y != 0.0:
        for i in range(4):
            bi, yi = base[i], (-y if i < 2 else y)
            if bi + yi > f_hi:
                lam = min(lam, max(0.0, (f_hi - bi) / yi))
            elif bi + yi < f_lo:
                lam = min(lam, max(0.0, (f_lo - bi) / yi))
        if lam < 1.0:
            saturated = True
    ly = lam * y
    return (_rotor_speed(base[0] - ly, k_eta, n_lo, n_hi),
            _rotor_speed(base[1] - ly, k_eta, n_lo, n_hi),
            _rotor_speed(base[2] + ly, k_eta, n_lo, n_hi),
            _rotor_speed(base[3] + ly, k_eta, n_lo, n_hi)), saturated


@kernel
def _rotor_speed(f: float, k_eta: float, n_lo: float, n_hi: float) -> float:
    n = math.sqrt(f / k_eta) if f > 0.0 else 0.0
    # Rounding can land a hair outside the range; clamp silently.
    return n_lo if n < n_lo else (n_hi if n > n_hi else n)
