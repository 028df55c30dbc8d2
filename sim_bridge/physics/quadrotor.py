"""Software quadrotor: rigid body, four lagged and saturated rotors, wind, drag, ground plane.

State (all world ENU / body FLU, see docs/conventions.md)::

    p (3) position [m], v (3) velocity [m/s], q (4) attitude (w, x, y, z) body->world,
    w (3) body rates [rad/s], n (4) rotor speeds [rad/s]

Dynamics (thesis (1.9) for the rotor limits; allocation in ``onboard.control.vehicle``)::

    m dv/dt = R e3 T(n) + F_wind(t, p, v) + F_drag - m g e3
    J dw/dt = tau(n) - w x J w
    dq/dt   = q * (0, w) / 2
    dn/dt   = (sat(n_cmd) - n) / tau_m

integrated at a fixed step (1 kHz by default) with the command held over the step: the
rotor lag, linear with a held input, is solved exactly (``n(t) = u + (n0 - u) e^(-t/tau_m)``)
and the rigid body (p, v, q, w) takes a classic RK4 step with the rotor thrusts and
moments of that exact solution at the RK4 stage times. The integrator works on plain
Python floats: at this size numpy's per-call overhead is larger than the arithmetic
(see docs/vehicle.md for the measured step cost).

Two command types fly the vehicle:

* :class:`RotorCommand` sets the rotor speed commands directly (the bench vehicle's mixer);
* :class:`AttitudeCommand` (attitude, normalised collective thrust, body-rate feed-forward)
  goes through a built-in PX4-like attitude and rate controller (:class:`AttitudeGains`),
  evaluated every physics step as PX4's rate loop runs at gyro rate.

The ground is the plane z = 0: the vehicle cannot sink below it. Touching down faster than
``crash_speed_mps`` or tilted more than ``crash_tilt_deg`` sets ``crashed=True``; a crashed
vehicle stays where it is with its rotors at ``n_min`` (the state is sticky).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from onboard.control.jit import kernel
from onboard.control.vehicle import GRAVITY_MPS2, VehicleParams, _allocate_scalar
from sim_bridge.physics.wind import Wind

__all__ = [
    "QuadState",
    "RotorCommand",
    "AttitudeCommand",
    "Command",
    "AttitudeGains",
    "Quadrotor",
    "SensorNoise",
]

_ABS_TOL_DT = 1e-9  # durations within this of a whole number of steps count as whole [s]


def _frozen_array(name: str, value: ArrayLike, shape: tuple[int, ...]) -> NDArray[np.float64]:
    arr = np.array(value, dtype=float)
    if arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    # math.isfinite over a short list is ~5x cheaper than np.isfinite(...).all() here.
    if not all(map(math.isfinite, arr.ravel().tolist())):
        raise ValueError(f"{name} must be finite, got {arr}")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, slots=True, eq=False)
class QuadState:
    """True state of the simulated quadrotor.

    Attributes
    ----------
    p_m : ndarray, shape (3,)
        Position [m, world ENU].
    v_mps : ndarray, shape (3,)
        Velocity [m/s, world ENU].
    q_wxyz : ndarray, shape (4,)
        Attitude quaternion (w, x, y, z), body FLU -> world ENU (normalised on construction).
    w_radps : ndarray, shape (3,)
        Body rates [rad/s, body FLU].
    rotor_radps : ndarray, shape (4,)
        Rotor speeds ``n_i`` [rad/s], rotor order of ``onboard.control.vehicle``.
    crashed : bool
        The vehicle hit the ground too hard or too tilted (sticky).
    on_ground : bool
        Resting on the ground plane z = 0.
    """

    p_m: NDArray[np.float64]
    v_mps: NDArray[np.float64]
    q_wxyz: NDArray[np.float64]
    w_radps: NDArray[np.float64]
    rotor_radps: NDArray[np.float64]
    crashed: bool = False
    on_ground: bool = False

    def __post_init__(self) -> None:
        for name, shape in (("p_m", (3,)), ("v_mps", (3,)), ("w_radps", (3,)),
                            ("rotor_radps", (4,))):
            object.__setattr__(self, name, _frozen_array(name, getattr(self, name), shape))
        q = _frozen_array("q_wxyz", self.q_wxyz, (4,))
        n = math.sqrt(float(q.dot(q)))
        if n < 0.5:
            raise ValueError(f"q_wxyz must be a (near-)unit quaternion (w, x, y, z), got {q}")
        object.__setattr__(self, "q_wxyz", _frozen_array("q_wxyz", q / n, (4,)))
        if min(self.rotor_radps.tolist()) < 0.0:
            raise ValueError(f"rotor_radps must be >= 0, got {self.rotor_radps}")

    @classmethod
    def hover_at(cls, p_m: ArrayLike, params: VehicleParams, yaw_rad: float = 0.0) -> QuadState:
        """Level, at rest at ``p_m`` with every rotor at the hover speed (an equilibrium)."""
        h = 0.5 * yaw_rad
        return cls(np.asarray(p_m, dtype=float), np.zeros(3),
                   np.array([math.cos(h), 0.0, 0.0, math.sin(h)]), np.zeros(3),
                   np.full(4, params.hover_rotor_radps))

    @classmethod
    def landed_at(cls, p_m: ArrayLike, params: VehicleParams, yaw_rad: float = 0.0) -> QuadState:
        """Resting on the ground below ``p_m`` (z is set to 0), rotors at ``n_min``."""
        p = np.array(p_m, dtype=float)
        if p.shape != (3,):
            raise ValueError(f"p_m must have shape (3,), got {p.shape}")
        p[2] = 0.0
        h = 0.5 * yaw_rad
        return cls(p, np.zeros(3), np.array([math.cos(h), 0.0, 0.0, math.sin(h)]), np.zeros(3),
                   np.full(4, params.rotor_min_radps), on_ground=True)


@dataclass(frozen=True, slots=True, eq=False)
class RotorCommand:
    """Rotor speed commands ``n_cmd`` (4,) [rad/s]; saturated to ``[n_min, n_max]`` (1.9)."""

    rotor_radps: NDArray[np.float64]

    def __post_init__(self) -> None:
        object.__setattr__(self, "rotor_radps",
                           _frozen_array("rotor_radps", self.rotor_radps, (4,)))


@dataclass(frozen=True, slots=True, eq=False)
class AttitudeCommand:
    """Attitude + collective thrust setpoint, as MAVLink SET_ATTITUDE_TARGET (in ENU/FLU).

    Attributes
    ----------
    q_wxyz : ndarray, shape (4,)
        Attitude setpoint, body FLU -> world ENU.
    thrust_norm : float
        Collective thrust / ``params.thrust_max_n``, in [0, 1] (PX4's normalised thrust).
    body_rates_ff_radps : ndarray, shape (3,)
        Body-rate feed-forward [rad/s, FLU]; the rate setpoint if ``ignore_attitude``.
    ignore_attitude : bool
        Fly body rates only (MAVLink type_mask bit 128).
    """

    q_wxyz: NDArray[np.float64]
    thrust_norm: float
    body_rates_ff_radps: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))
    ignore_attitude: bool = False

    def __post_init__(self) -> None:
        q = _frozen_array("q_wxyz", self.q_wxyz, (4,))
        n = float(np.linalg.norm(q))
        if n < 0.5:
            raise ValueError(f"q_wxyz must be a (near-)unit quaternion, got {q}")
        object.__setattr__(self, "q_wxyz", _frozen_array("q_wxyz", q / n, (4,)))
        tn = float(self.thrust_norm)
        if not (math.isfinite(tn) and 0.0 <= tn <= 1.0):
            raise ValueError(f"thrust_norm must be in [0, 1], got {self.thrust_norm!r}")
        object.__setattr__(self, "thrust_norm", tn)
        object.__setattr__(self, "body_rates_ff_radps",
                           _frozen_array("body_rates_ff_radps", self.body_rates_ff_radps, (3,)))


Command = RotorCommand | AttitudeCommand


@dataclass(frozen=True, slots=True)
class AttitudeGains:
    """The built-in PX4-like attitude and rate controller of the simulated vehicle.

    Attitude: ``w_sp = 2 att_p * sign(qe_w) qe_xyz + w_ff`` with the error quaternion
    ``qe = q^-1 * q_sp`` (PX4 ``AttitudeControl``; MC_ROLL_P, MC_PITCH_P, MC_YAW_P defaults).
    Rate: the desired angular acceleration is ``kp (w_sp - w) - kd dw/dt`` with
    ``kp = omega_r^2 tau_m`` and ``kd = 2 zeta omega_r tau_m - 1`` (floored at 0), which
    places the rate loop around the first-order rotor lag ``tau_m`` at natural frequency
    ``omega_r`` and damping ``zeta``. ``dw/dt`` is taken from the current rotor speeds, the
    noise-free counterpart of PX4's differentiated, filtered gyro (MC_*RATE_D).

    Attributes
    ----------
    att_p : tuple of 3 float
        Attitude gains (roll, pitch, yaw) [1/s].
    rate_bandwidth_radps : float
        ``omega_r`` [rad/s].
    rate_damping : float
        ``zeta`` [-].
    """

    att_p: tuple[float, float, float] = (6.5, 6.5, 2.8)
    rate_bandwidth_radps: float = 25.0
    rate_damping: float = 0.7

    def __post_init__(self) -> None:
        if len(self.att_p) != 3 or not all(math.isfinite(g) and g > 0 for g in self.att_p):
            raise ValueError(f"att_p must be 3 positive gains [1/s], got {self.att_p!r}")
        if not (math.isfinite(self.rate_bandwidth_radps) and self.rate_bandwidth_radps > 0):
            raise ValueError(f"rate_bandwidth_radps must be > 0, got {self.rate_bandwidth_radps}")
        if not (math.isfinite(self.rate_damping) and self.rate_damping > 0):
            raise ValueError(f"rate_damping must be > 0, got {self.rate_damping}")


@dataclass(frozen=True, slots=True)
class SensorNoise:
    """White Gaussian position/velocity measurement noise (a motion-capture or GNSS fix).

    Attributes
    ----------
    pos_sigma_m : float
        Standard deviation per axis of the position measurement [m] (>= 0).
    vel_sigma_mps : float
        Standard deviation per axis of the velocity measurement [m/s] (>= 0).
    """

    pos_sigma_m: float
    vel_sigma_mps: float

    def __post_init__(self) -> None:
        for name in ("pos_sigma_m", "vel_sigma_mps"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"{name} must be >= 0, got {v!r}")
            object.__setattr__(self, name, v)

    def measure(
        self, state: QuadState, rng: np.random.Generator
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Noisy ``(p_meas (3,) [m], v_meas (3,) [m/s])`` of the true ``state`` (ENU)."""
        n0, n1, n2, n3, n4, n5 = rng.standard_normal(6).tolist()
        sp, sv = self.pos_sigma_m, self.vel_sigma_mps
        (px, py, pz), (vx, vy, vz) = state.p_m.tolist(), state.v_mps.tolist()
        # Scalar arithmetic, the same operations as the array expression p + sigma n.
        return (np.array((px + sp * n0, py + sp * n1, pz + sp * n2)),
                np.array((vx + sv * n3, vy + sv * n4, vz + sv * n5)))


class Quadrotor:
    """Simulated quadrotor (pure: holds parameters only, never state).

    Parameters
    ----------
    params : VehicleParams
    wind : Wind or None
        Disturbance model; None for no air interaction at all.
    drag : bool
        Add body-frame linear rotor drag ``-R diag(params.drag_n_per_mps) R^T (v - w)``.
    dt_s : float
        RK4 step [s] (1e-5 .. 0.01).
    attitude_gains : AttitudeGains
        Built-in attitude/rate controller for :class:`AttitudeCommand`.
    crash_speed_mps : float
        Touchdown speed above which the landing is a crash [m/s].
    crash_tilt_deg : float
        Touchdown tilt above which the landing is a crash [deg].
    """

    def __init__(
        self,
        params: VehicleParams,
        wind: Wind | None = None,
        drag: bool = False,
        dt_s: float = 1e-3,
        attitude_gains: AttitudeGains | None = None,
        crash_speed_mps: float = 1.0,
        crash_tilt_deg: float = 30.0,
    ) -> None:
        if not isinstance(params, VehicleParams):
            raise TypeError("params must be a VehicleParams")
        if not (math.isfinite(dt_s) and 1e-5 <= dt_s <= 1e-2):
            raise ValueError(f"dt_s must be in [1e-5, 1e-2] s, got {dt_s!r}")
        if not (math.isfinite(crash_speed_mps) and crash_speed_mps > 0):
            raise ValueError(f"crash_speed_mps must be > 0, got {crash_speed_mps!r}")
        if not (0.0 < crash_tilt_deg <= 180.0):
            raise ValueError(f"crash_tilt_deg must be in (0, 180], got {crash_tilt_deg!r}")
        self.params = params
        self.wind = wind
        self.drag = bool(drag)
        self.dt_s = float(dt_s)
        self.attitude_gains = attitude_gains or AttitudeGains()
        self.crash_speed_mps = float(crash_speed_mps)
        self.crash_tilt_deg = float(crash_tilt_deg)
        g = self.attitude_gains
        tau = params.tau_m_s
        self._rate_kp = g.rate_bandwidth_radps**2 * tau
        self._rate_kd = max(0.0, 2.0 * g.rate_damping * g.rate_bandwidth_radps * tau - 1.0)
        self._cos_crash_tilt = math.cos(math.radians(crash_tilt_deg))
        # Python floats for the hot loop: numpy scalars make the arithmetic ~3x slower.
        self._k_eta = float(params.k_eta)
        self._lever = float(params.lever_m)
        self._kappa = float(params.k_m / params.k_eta)
        self._mass = float(params.mass_kg)
        self._weight = self._mass * GRAVITY_MPS2
        self._inertia = tuple(float(j) for j in params.inertia_kgm2)
        self._drag = tuple(float(c) for c in params.drag_n_per_mps)
        self._inv_tau = 1.0 / float(params.tau_m_s)
        self._e_half = math.exp(-0.5 * self.dt_s / float(params.tau_m_s))
        self._e_full = math.exp(-self.dt_s / float(params.tau_m_s))
        self._wind_k = float(wind.drag_n_per_mps) if wind is not None else 0.0
        self._consts = (self._k_eta, self._lever, self._kappa, self._mass, self._weight,
                        *self._inertia, *self._drag, self._wind_k, 1.0 if self.drag else 0.0,
                        self.crash_speed_mps, self._cos_crash_tilt,
                        float(params.rotor_min_radps), self._e_half, self._e_full,
                        float(params.rotor_max_radps))

    # ---- public API ----------------------------------------------------------------------
    def step(self, state: QuadState, command: Command, t: float) -> QuadState:
        """One RK4 step of ``dt_s`` from time ``t`` [s] under ``command``."""
        return self._run(state, command, float(t), 1)

    def advance(self, state: QuadState, command: Command, t: float, duration: float) -> QuadState:
        """Hold ``command`` for ``duration`` [s] (a whole number of steps) from time ``t``."""
        n = round(duration / self.dt_s)
        if n < 0 or abs(n * self.dt_s - duration) > _ABS_TOL_DT + 1e-9 * abs(duration):
            raise ValueError(
                f"duration must be a non-negative multiple of dt_s={self.dt_s} s, got {duration!r}"
            )
        return self._run(state, command, float(t), n)

    @property
    def kernel_consts(self) -> tuple[float, ...]:
        """The constants ``_hold`` takes (the list above the kernels)."""
        return self._consts

    def rotor_command_for(self, state: QuadState, command: Command) -> NDArray[np.float64]:
        """Rotor speed commands (4,) [rad/s] the vehicle would apply to ``command`` now."""
        x = _to_list(state)
        return np.array(self._rotor_cmd(x, command))

    def derivative(self, state: QuadState, command: Command, t: float) -> NDArray[np.float64]:
        """State derivative (17,) in the order p, v, q, w, n (for tests and analysis)."""
        x = _to_list(state)
        w_air = self._air(t, x)
        return np.array(self._f(x, self._rotor_cmd(x, command), w_air))

    # ---- internals -----------------------------------------------------------------------
    def _air(self, t: float, x: list[float]) -> tuple[float, float, float]:
        if self.wind is None:
            return (0.0, 0.0, 0.0)
        w = self.wind.air_velocity_mps(t, x[0:3])
        return (float(w[0]), float(w[1]), float(w[2]))

    def _run(self, state: QuadState, command: Command, t: float, n: int) -> QuadState:
        if state.crashed or n == 0:
            return state
        p = self.params
        n_lo, n_hi = p.rotor_min_radps, p.rotor_max_radps
        if not isinstance(command, RotorCommand | AttitudeCommand):
            raise TypeError(f"command must be RotorCommand or AttitudeCommand, got {command!r}")
        n1, n2, n3, n4 = state.rotor_radps.tolist()
        # The kernel starts from rotor speeds within the limits (the exact lag solution then
        # stays between them and the saturated command).
        x = (*state.p_m.tolist(), *state.v_mps.tolist(), *state.q_wxyz.tolist(),
             *state.w_radps.tolist(), min(max(n1, n_lo), n_hi), min(max(n2, n_lo), n_hi),
             min(max(n3, n_lo), n_hi), min(max(n4, n_lo), n_hi))
        on_ground, crashed = state.on_ground, False
        dt = self.dt_s
        if isinstance(command, RotorCommand):
            c1, c2, c3, c4 = command.rotor_radps.tolist()
            u = (min(max(c1, n_lo), n_hi), min(max(c2, n_lo), n_hi),
                 min(max(c3, n_lo), n_hi), min(max(c4, n_lo), n_hi))
            x, crashed, on_ground = _hold(x, u, self.air_steps(t, x, n), n, dt, on_ground,
                                          self._consts)
        else:
            # The built-in autopilot recomputes the rotor command every physics step.
            for k in range(n):
                u = tuple(self._rotor_cmd(list(x), command))
                x, crashed, on_ground = _hold(x, u, self.air_steps(t + k * dt, x, 1), 1, dt,
                                              on_ground, self._consts)
                if crashed:
                    break
        return _from_list(x, crashed, on_ground)

    def air_steps(self, t: float, x: Sequence[float], n: int) -> np.ndarray:
        """Air velocity (n, 3) [m/s] at the ``n`` step starts from ``t``, as ``_hold`` takes
        it ((0, 3) when calm); ``x`` is the state or just its position (3).

        Sampled at the position of the hold's start: every wind model here is uniform in
        space (``sim_bridge.physics.wind``), so this is the wind at the vehicle."""
        if self.wind is None:
            return _CALM
        p = x[0:3]
        dt = self.dt_s
        many = getattr(self.wind, "air_velocities_mps", None)
        if many is not None:  # one numpy evaluation for the n times (the same numbers)
            return many(t + np.arange(n) * dt)
        return np.array([self._air(t + k * dt, p) for k in range(n)])

    def _f(self, x: list[float], u: list[float], w_air: tuple[float, float, float]) -> list[float]:
        """Full 17-state right-hand side (rigid body and rotor lag), for :meth:`derivative`."""
        inv_tau, cs = self._inv_tau, self._consts
        return [*x[3:6], *_rates(*x[3:13], _wrench(*x[13:17], cs), *w_air, cs)] + [
            (u[i] - x[13 + i]) * inv_tau for i in range(4)]

    def _rotor_cmd(self, x: list[float], command: Command) -> list[float]:
        """Rotor speed commands for ``command`` in state ``x`` (the built-in autopilot)."""
        p = self.params
        if isinstance(command, RotorCommand):
            lo, hi = p.rotor_min_radps, p.rotor_max_radps
            return [min(max(float(c), lo), hi) for c in command.rotor_radps]
        qw, qx, qy, qz = x[6:10]
        wx, wy, wz = x[10:13]
        ff = command.body_rates_ff_radps
        if command.ignore_attitude:
            sx, sy, sz = float(ff[0]), float(ff[1]), float(ff[2])
        else:
            dw, dx, dy, dz = (float(c) for c in command.q_wxyz)
            # Error quaternion qe = q^-1 * q_sp, in the body frame.
            ew = qw * dw + qx * dx + qy * dy + qz * dz
            ex = qw * dx - qx * dw - qy * dz + qz * dy
            ey = qw * dy + qx * dz - qy * dw - qz * dx
            ez = qw * dz - qx * dy + qy * dx - qz * dw
            sgn = 2.0 if ew >= 0.0 else -2.0  # shortest way round
            kr, kp_, ky = self.attitude_gains.att_p
            sx = sgn * kr * ex + float(ff[0])
            sy = sgn * kp_ * ey + float(ff[1])
            sz = sgn * ky * ez + float(ff[2])
        # Angular acceleration now, from the rotor speeds in the state (D term of the rate loop).
        k_eta, d = self._k_eta, self._lever
        f1, f2, f3, f4 = (k_eta * n * n for n in x[13:17])
        jx, jy, jz = self._inertia
        gx = wy * jz * wz - wz * jy * wy  # gyroscopic term (w x J w), per axis
        gy = wz * jx * wx - wx * jz * wz
        gz = wx * jy * wy - wy * jx * wx
        alpha_x = (d * (-f1 + f2 + f3 - f4) - gx) / jx
        alpha_y = (d * (-f1 + f2 - f3 + f4) - gy) / jy
        alpha_z = (self._kappa * (-f1 - f2 + f3 + f4) - gz) / jz
        kp, kd = self._rate_kp, self._rate_kd
        tx = jx * (kp * (sx - wx) - kd * alpha_x) + gx
        ty = jy * (kp * (sy - wy) - kd * alpha_y) + gy
        tz = jz * (kp * (sz - wz) - kd * alpha_z) + gz
        rotor, _ = _allocate_scalar(p, command.thrust_norm * p.thrust_max_n, tx, ty, tz)
        return rotor


def _to_list(s: QuadState) -> list[float]:
    return [*s.p_m.tolist(), *s.v_mps.tolist(), *s.q_wxyz.tolist(), *s.w_radps.tolist(),
            *s.rotor_radps.tolist()]


def _from_list(x: Sequence[float], crashed: bool, on_ground: bool) -> QuadState:
    """QuadState from the integrator's floats, skipping validation (values are its own).

    One read-only (17,) array and five views of it: a fifth of the numpy calls of five
    separate arrays (the views are read-only too, so the state stays immutable).
    """
    s = object.__new__(QuadState)
    arr = np.array(x)
    arr.setflags(write=False)
    object.__setattr__(s, "p_m", arr[0:3])
    object.__setattr__(s, "v_mps", arr[3:6])
    object.__setattr__(s, "q_wxyz", arr[6:10])
    object.__setattr__(s, "w_radps", arr[10:13])
    object.__setattr__(s, "rotor_radps", arr[13:17])
    object.__setattr__(s, "crashed", crashed)
    object.__setattr__(s, "on_ground", on_ground)
    return s


# ---- compiled kernels (onboard.control.jit: numba if installed, else this very Python) -----
# Plain floats in and out. ``cs`` packs the vehicle's constants (Quadrotor._consts):
# k_eta, lever, kappa, mass, weight, jx, jy, jz, drag x/y/z, wind drag k, drag on (1/0),
# crash speed, cos(crash tilt), n_min, e^(-dt/2 tau_m), e^(-dt/tau_m), n_max.

_CALM = np.zeros((0, 3))


@kernel
def _wrench(n1: float, n2: float, n3: float, n4: float,
            cs: tuple[float, ...]) -> tuple[float, float, float, float]:
    """Collective thrust [N] and body torque [N m] of rotor speeds (allocation, FLU)."""
    k_eta = cs[0]
    f1, f2, f3, f4 = k_eta * n1 * n1, k_eta * n2 * n2, k_eta * n3 * n3, k_eta * n4 * n4
    d = cs[1]
    return (f1 + f2 + f3 + f4, d * (-f1 + f2 + f3 - f4), d * (-f1 + f2 - f3 + f4),
            cs[2] * (-f1 - f2 + f3 + f4))


@kernel
def _rates(vx: float, vy: float, vz: float, qw: float, qx: float, qy: float, qz: float,
           wx: float, wy: float, wz: float, wrench: tuple[float, float, float, float],
           ax: float, ay: float, az: float, cs: tuple[float, ...]) -> tuple[float, ...]:
    """Rigid-body right-hand side without the position rate (which is ``v``).

    Returns the 10 rates ``(dv (3), dq (4), dw (3))`` at one RK4 stage; ``(ax, ay, az)``
    is the air velocity [m/s, ENU].
    """
    thrust, tx, ty, tz = wrench
    # Rotation matrix entries; the third column is the body z axis in the world.
    r02 = 2.0 * (qx * qz + qw * qy)
    r12 = 2.0 * (qy * qz - qw * qx)
    r22 = 1.0 - 2.0 * (qx * qx + qy * qy)
    fx, fy, fz = thrust * r02, thrust * r12, thrust * r22 - cs[4]
    k = cs[11]
    if k > 0.0:
        fx += k * (ax - vx)
        fy += k * (ay - vy)
        fz += k * (az - vz)
    if cs[12] > 0.0:
        r00 = 1.0 - 2.0 * (qy * qy + qz * qz)
        r01 = 2.0 * (qx * qy - qw * qz)
        r10 = 2.0 * (qx * qy + qw * qz)
        r11 = 1.0 - 2.0 * (qx * qx + qz * qz)
        r20 = 2.0 * (qx * qz - qw * qy)
        r21 = 2.0 * (qy * qz + qw * qx)
        ax_, ay_, az_ = vx - ax, vy - ay, vz - az
        bx = cs[8] * (r00 * ax_ + r10 * ay_ + r20 * az_)
        by = cs[9] * (r01 * ax_ + r11 * ay_ + r21 * az_)
        bz = cs[10] * (r02 * ax_ + r12 * ay_ + r22 * az_)
        fx -= r00 * bx + r01 * by + r02 * bz
        fy -= r10 * bx + r11 * by + r12 * bz
        fz -= r20 * bx + r21 * by + r22 * bz
    jx, jy, jz = cs[5], cs[6], cs[7]
    m = cs[3]
    # Euler's equation: J dw/dt = tau - w x (J w).
    return (
        fx / m, fy / m, fz / m,
        0.5 * (-qx * wx - qy * wy - qz * wz),
        0.5 * (qw * wx + qy * wz - qz * wy),
        0.5 * (qw * wy - qx * wz + qz * wx),
        0.5 * (qw * wz + qx * wy - qy * wx),
        (tx - (wy * jz * wz - wz * jy * wy)) / jx,
        (ty - (wz * jx * wx - wx * jz * wz)) / jy,
        (tz - (wx * jy * wy - wy * jx * wx)) / jz,
    )


@kernel
def _touch_down(x: tuple[float, ...], was_on_ground: bool,
                cs: tuple[float, ...]) -> tuple[tuple[float, ...], bool]:
    """``x`` put on the ground plane, and whether this touchdown is a crash."""
    qw, qx, qy, qz = x[6], x[7], x[8], x[9]
    cos_tilt = 1.0 - 2.0 * (qx * qx + qy * qy)
    speed = math.sqrt(x[3] * x[3] + x[4] * x[4] + x[5] * x[5])
    crashed = (not was_on_ground) and (speed > cs[13] or cos_tilt < cs[14])
    # Resting on its legs: level with the heading kept, no motion (friction holds it).
    yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
    if not crashed:
        qw, qx, qy, qz = math.cos(0.5 * yaw), 0.0, 0.0, math.sin(0.5 * yaw)
    n1, n2, n3, n4 = x[13], x[14], x[15], x[16]
    if crashed:
        n1 = n2 = n3 = n4 = cs[15]
    return ((x[0], x[1], 0.0, 0.0, 0.0, 0.0, qw, qx, qy, qz, 0.0, 0.0, 0.0, n1, n2, n3, n4),
            crashed)


@kernel
def _hold(x: tuple[float, ...], u: tuple[float, float, float, float], air: np.ndarray,
          n: int, dt: float, on_ground: bool, cs: tuple[float, ...]
          ) -> tuple[tuple[float, ...], bool, bool]:
    """``n`` steps of ``dt`` from state ``x`` (17) under the held rotor command ``u``.

    ``air`` is the air velocity (n, 3) at each step's start, or (0, 3) in calm air. Returns
    the state, crashed and on_ground.
    """
    px, py, pz, vx, vy, vz = x[0], x[1], x[2], x[3], x[4], x[5]
    qw, qx, qy, qz, wx, wy, wz = x[6], x[7], x[8], x[9], x[10], x[11], x[12]
    n1, n2, n3, n4 = x[13], x[14], x[15], x[16]
    u1, u2, u3, u4 = u
    crashed = False
    h = 0.5 * dt
    c = dt / 6.0
    e_half, e_full = cs[16], cs[17]
    ax = ay = az = 0.0
    # The wrench of the rotor speeds at the start of a step is the one of the exact lag
    # solution at the end of the previous step: computed once, carried over.
    w0 = _wrench(n1, n2, n3, n4, cs)
    for k in range(n):
        if air.shape[0] > 0:
            ax, ay, az = air[k, 0], air[k, 1], air[k, 2]
        d1, d2, d3, d4 = n1 - u1, n2 - u2, n3 - u3, n4 - u4
        n1, n2, n3, n4 = (u1 + d1 * e_full, u2 + d2 * e_full, u3 + d3 * e_full,
                          u4 + d4 * e_full)
        w_half = _wrench(u1 + d1 * e_half, u2 + d2 * e_half, u3 + d3 * e_half,
                         u4 + d4 * e_half, cs)
        w_full = _wrench(n1, n2, n3, n4, cs)
        # Classic RK4 on (p, v, q, w); a stage's position rate is its velocity.
        a1 = _rates(vx, vy, vz, qw, qx, qy, qz, wx, wy, wz, w0, ax, ay, az, cs)
        s2 = (vx + h * a1[0], vy + h * a1[1], vz + h * a1[2], qw + h * a1[3],
              qx + h * a1[4], qy + h * a1[5], qz + h * a1[6], wx + h * a1[7],
              wy + h * a1[8], wz + h * a1[9])
        a2 = _rates(s2[0], s2[1], s2[2], s2[3], s2[4], s2[5], s2[6], s2[7], s2[8], s2[9],
                    w_half, ax, ay, az, cs)
        s3 = (vx + h * a2[0], vy + h * a2[1], vz + h * a2[2], qw + h * a2[3],
              qx + h * a2[4], qy + h * a2[5], qz + h * a2[6], wx + h * a2[7],
              wy + h * a2[8], wz + h * a2[9])
        a3 = _rates(s3[0], s3[1], s3[2], s3[3], s3[4], s3[5], s3[6], s3[7], s3[8], s3[9],
                    w_half, ax, ay, az, cs)
        s4 = (vx + dt * a3[0], vy + dt * a3[1], vz + dt * a3[2], qw + dt * a3[3],
              qx + dt * a3[4], qy + dt * a3[5], qz + dt * a3[6], wx + dt * a3[7],
              wy + dt * a3[8], wz + dt * a3[9])
        a4 = _rates(s4[0], s4[1], s4[2], s4[3], s4[4], s4[5], s4[6], s4[7], s4[8], s4[9],
                    w_full, ax, ay, az, cs)
        px += c * (vx + 2.0 * (s2[0] + s3[0]) + s4[0])
        py += c * (vy + 2.0 * (s2[1] + s3[1]) + s4[1])
        pz += c * (vz + 2.0 * (s2[2] + s3[2]) + s4[2])
        vx += c * (a1[0] + 2.0 * (a2[0] + a3[0]) + a4[0])
        vy += c * (a1[1] + 2.0 * (a2[1] + a3[1]) + a4[1])
        vz += c * (a1[2] + 2.0 * (a2[2] + a3[2]) + a4[2])
        qw += c * (a1[3] + 2.0 * (a2[3] + a3[3]) + a4[3])
        qx += c * (a1[4] + 2.0 * (a2[4] + a3[4]) + a4[4])
        qy += c * (a1[5] + 2.0 * (a2[5] + a3[5]) + a4[5])
        qz += c * (a1[6] + 2.0 * (a2[6] + a3[6]) + a4[6])
        wx += c * (a1[7] + 2.0 * (a2[7] + a3[7]) + a4[7])
        wy += c * (a1[8] + 2.0 * (a2[8] + a3[8]) + a4[8])
        wz += c * (a1[9] + 2.0 * (a2[9] + a3[9]) + a4[9])
        qn = 1.0 / math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        qw, qx, qy, qz = qw * qn, qx * qn, qy * qn, qz * qn
        # The exact lag solution lies between n0 and u, both within the limits.
        w0 = w_full
        if pz <= 0.0:
            xg, crashed = _touch_down((px, py, pz, vx, vy, vz, qw, qx, qy, qz, wx, wy, wz,
                                       n1, n2, n3, n4), on_ground, cs)
            on_ground = True
            px, py, pz, vx, vy, vz = xg[0], xg[1], xg[2], xg[3], xg[4], xg[5]
            qw, qx, qy, qz, wx, wy, wz = xg[6], xg[7], xg[8], xg[9], xg[10], xg[11], xg[12]
            n1, n2, n3, n4 = xg[13], xg[14], xg[15], xg[16]
            w0 = _wrench(n1, n2, n3, n4, cs)
            if crashed:
                break
        else:
            on_ground = False
    return ((px, py, pz, vx, vy, vz, qw, qx, qy, qz, wx, wy, wz, n1, n2, n3, n4), crashed,
            on_ground)
