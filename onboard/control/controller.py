"""Flatness-based two-degrees-of-freedom trajectory controller (thesis aims A2, A3).

Feedforward is the exact differential-flatness map of the reference (position through snap,
yaw through yaw acceleration) to attitude, collective thrust, body rates and angular
accelerations (Mellinger & Kumar, ICRA 2011; the yaw rate without Mellinger's
simplification, see /work/shared/design/quadrotor.md); it lives in :mod:`onboard.control.flatness`
(:func:`onboard.control.flatness.flat_map`, :class:`onboard.control.flatness.FlatState`).
Feedback closes
position/velocity with a PID on the desired acceleration (integral action, so a constant
wind (A3) leaves no steady error) and attitude/rate with Lee's geometric law on SO(3) (Lee,
Leok & McClamroch, CDC 2010). With ``g e3`` gravity (ENU, z up)::

    a_des = a_ref + Kp e_p + Kd e_v + Ki int(e_p)           e_p = p_ref - p, e_v = v_ref - v
    t     = a_des + g e3, projected into the tilt cone ||t_xy|| <= t_z tan(phi_max)  (1.8)
            and into the thrust range [thrust_min_n, thrust_max_n] / m
    R_d   = [x_B y_B z_B] with z_B = t / ||t|| and Mellinger's yaw construction
    f     = m t . R e3                                      (thrust along the actual body z)
    tau   = J (-K_R e_R - K_w e_w - w^ R^T R_d w_d + R^T R_d dw_d) + w x J w
            e_R = (R_d^T R - R^T R_d)^v / 2,   e_w = w - R^T R_d w_d

and the rotor speeds come from the inverse allocation with roll/pitch protected first
(``onboard.control.vehicle.allocate``), so they never leave ``[n_min, n_max]`` (1.9).

Rotor lag. The rotors follow their commands with the first-order lag ``tau_m`` (72 ms on a
Crazyflie); an attitude loop of ~20 rad/s would lose most of its phase margin to it. The
controller therefore carries a model of its own rotors (the exact first-order response to
the commands it sent) and commands ``n_cmd = n_hat + (n_des - n_hat) G`` with ``G`` chosen
so that, over one control period, the rotors respond as if their time constant were
``gains.rotor_lag_target_s``. The model needs no measurement: rotors and model are two
stable filters of the same input, so a wrong initial guess decays with ``tau_m``.

Two outputs are produced each step: rotor speeds (for a vehicle without an autopilot) and
attitude + normalised thrust + body-rate feed-forward (for SET_ATTITUDE_TARGET through an
autopilot, which handles the rotor lag itself).

The core is pure: :meth:`FlatnessController.step` maps ``(t, ref, est, ctrl_state)`` to
``(ctrl_state, output)``; :meth:`FlatnessController.update` is the same call holding the state.
Scalar Python on purpose: small numpy calls cost ~1 us each and this runs at 250 Hz on a
companion computer (see benchmarks/bench_quadrotor.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from onboard.control.flatness import _body_axes, _flat_map_scalar, _floats
from onboard.control.jit import kernel
from onboard.control.vehicle import GRAVITY_MPS2, VehicleParams, _allocate_kernel

__all__ = [
    "TRACKING_ERROR_BOUND_M",
    "ControllerGains",
    "gains_for",
    "alpha_available_radps2",
    "ControllerState",
    "VehicleEstimate",
    "ControlOutput",
    "FlatnessController",
]

#: Bound on the position tracking error ||p - p_ref|| [m] that the prediction unit adds to
#: its inclusion margin. Valid for references the planner accepts (speed <= 3 m/s, tilt
#: within phi_max = 35 deg, ``feasible`` outputs), winds up to 3 m/s (steady, switched on
#: at once, or 1-cos gusts of 3 m/s), position fixes of 1 cm (1 sigma) at 250 Hz through
#: :class:`onboard.control.estimation.PositionFilter`, default gains, either output (rotor speeds
#: or attitude + thrust through a PX4-like attitude loop).
#: Provenance: measured in tests/test_closed_loop.py (physics 1 kHz, controller and filter
#: 250 Hz, both shipped vehicles), worst max error 9.9 cm (3 m/s wind switched on while
#: hovering), 8.8 cm (gusts at 1 m/s), 5.4 cm (still air, 3 m/s, attitude output); the
#: bound keeps a factor of 2 over the worst and the tests assert it. Figures: docs/vehicle.md.
TRACKING_ERROR_BOUND_M = 0.2


@dataclass(frozen=True, slots=True)
class ControllerGains:
    """Gains of :class:`FlatnessController` (acceleration units: independent of the mass).

    Attributes
    ----------
    kp_xy, kp_z : float
        Position gains [1/s^2].
    kd_xy, kd_z : float
        Velocity gains [1/s].
    ki_xy, ki_z : float
        Integral gains [1/s^3] (stable while ``ki < kp kd``, Routh).
    k_att_rp, k_att_yaw : float
        Attitude gains ``K_R`` [1/s^2] (inertia-scaled: torque = J x gain x error).
    k_rate_rp, k_rate_yaw : float
        Rate gains ``K_w`` [1/s].
    rate_max_rp_radps, rate_max_yaw_radps : float
        Limits of the rate setpoint ``w_d - (K_R / K_w) e_R`` [rad/s] (PX4's MC_*RATE_MAX):
        with a lagging rotor the vehicle must be able to stop a rotation before it passes
        the tilt limit.
    e_p_max_xy_m, e_p_max_z_m : float
        Position error clamp (horizontal norm / vertical) [m].
    e_v_max_xy_mps, e_v_max_z_mps : float
        Velocity error clamp [m/s].
    int_max_mps2 : float
        Largest integral contribution ``|Ki int(e_p)|`` per axis [m/s^2] (anti-windup).
    int_zone_m : float
        An axis integrates only while its position error is below this [m]: a large error
        is a transient (take-off, an unflyable reference) for P and D, not a disturbance.
    dt_max_s : float
        Longer gaps between steps are not integrated (the estimate may have jumped) [s].
    min_thrust_accel_mps2 : float
        Floor of the collective thrust per mass, so attitude stays controllable [m/s^2].
    thrust_headroom : float
        Fraction of ``thrust_max_n`` the position loop may ask for; the rest is left to the
        attitude loop's differential thrust (0 < headroom <= 1).
    accel_fb_cutoff_hz : float or None
        First-order low-pass on the feedback part of the desired acceleration [Hz]: estimate
        noise above the attitude bandwidth cannot be flown, only turned into rotor noise.
        None disables it. The feedforward ``a_ref`` is never filtered.
    rotor_lag_target_s : float or None
        Apparent rotor time constant after compensation [s]; None sends ``n_des`` as is.
    control_period_s : float
        Nominal step period used by the rotor-lag compensation [s].
    """

    kp_xy: float = 6.5
    kd_xy: float = 4.0
    ki_xy: float = 3.0
    kp_z: float = 15.0
    kd_z: float = 7.0
    ki_z: float = 8.0
    k_att_rp: float = 400.0
    k_att_yaw: float = 60.0
    k_rate_rp: float = 36.0
    k_rate_yaw: float = 12.0
    rate_max_rp_radps: float = 6.0
    rate_max_yaw_radps: float = 3.0
    e_p_max_xy_m: float = 0.6
    e_p_max_z_m: float = 0.6
    e_v_max_xy_mps: float = 1.0
    e_v_max_z_mps: float = 1.0
    int_max_mps2: float = 1.5
    int_zone_m: float = 0.25
    dt_max_s: float = 0.05
    min_thrust_accel_mps2: float = 1.0
    thrust_headroom: float = 0.9
    accel_fb_cutoff_hz: float | None = 4.0
    rotor_lag_target_s: float | None = 0.015
    control_period_s: float = 0.004

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name in ("rotor_lag_target_s", "accel_fb_cutoff_hz") and v is None:
                continue
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0.0):
                raise ValueError(f"ControllerGains.{f.name} must be finite and >= 0, got {v!r}")
        for name in ("kp_xy", "kp_z", "kd_xy", "kd_z", "k_att_rp", "k_att_yaw", "k_rate_rp",
                     "k_rate_yaw", "rate_max_rp_radps", "rate_max_yaw_radps", "dt_max_s",
                     "control_period_s"):
            if getattr(self, name) <= 0.0:
                raise ValueError(f"ControllerGains.{name} must be > 0, got {getattr(self, name)}")
        if not 0.0 < self.thrust_headroom <= 1.0:
            raise ValueError(f"thrust_headroom must be in (0, 1], got {self.thrust_headroom}")
        for name in ("rotor_lag_target_s", "accel_fb_cutoff_hz"):
            if getattr(self, name) is not None and getattr(self, name) <= 0.0:
                raise ValueError(f"{name} must be > 0 or None, got {getattr(self, name)}")
        for ki, kp, kd, axis in ((self.ki_xy, self.kp_xy, self.kd_xy, "xy"),
                                 (self.ki_z, self.kp_z, self.kd_z, "z")):
            if ki >= kp * kd:
                raise ValueError(f"ki_{axis}={ki} must be < kp_{axis} * kd_{axis} = {kp * kd} "
                                 "(Routh: the PID loop on a double integrator is unstable)")




#: Tilt step [rad] the attitude loop must turn through without asking more angular
#: acceleration than the rotors give around hover (:func:`gains_for`): 20 degrees, about the
#: largest attitude change one control period of the position loop commands on the
#: scenarios' escapes (a_h 6 m/s^2 is 31 degrees of tilt, reached over several periods).
ATTITUDE_STEP_RAD = math.radians(20.0)
#: Attitude natural frequency per unit of the compensated rotor bandwidth ``1 / tau``:
#: 0.3 keeps the rotor pole well outside the attitude loop (20 rad/s at 15 ms).
ATTITUDE_PER_ROTOR_BANDWIDTH = 0.3
#: Damping ratio of the attitude loop (``k_rate = 2 zeta omega``), that of the defaults.
ATTITUDE_DAMPING = 0.9


def alpha_available_radps2(params: VehicleParams) -> float:
    """Roll/pitch angular acceleration the rotors give around hover [rad/s^2]: two rotors up,
    two down by the smaller of the margins to ``n_max`` and ``n_min``."""
    f_hover = params.mass_kg * GRAVITY_MPS2 / 4.0
    margin = min(params.rotor_thrust_max_n - f_hover, f_hover - params.rotor_thrust_min_n)
    return 4.0 * params.lever_m * margin / max(float(params.inertia_kgm2[0]),
                                               float(params.inertia_kgm2[1]))


def gains_for(params: VehicleParams, **overrides: float | None) -> ControllerGains:
    """The default gains with the roll/pitch attitude loop placed for this vehicle.

    Rule: attitude natural frequency ``omega = min(0.3 / tau_lag, sqrt(alpha / 20 deg))``,
    ``k_att_rp = omega^2``, ``k_rate_rp = 2 * 0.9 * omega``, where ``tau_lag`` is the
    compensated rotor time constant (``rotor_lag_target_s``, else ``tau_m``) and ``alpha``
    the roll/pitch angular acceleration available around hover
    (:func:`alpha_available_radps2`). The first term keeps the attitude loop a factor of 3
    below the rotors; the second keeps a 20-degree attitude error within the rotors'
    authority, so the loop is linear where the position loop flies it. On a Crazyflie
    (alpha 595 rad/s^2) the first binds: 20 rad/s, exactly the defaults 400 / 36. On the
    1-kg PX4 SIH quad (alpha 78 rad/s^2, a seventh: inertia 0.025 kg m^2 on 0.2-m levers)
    the second binds: 15.0 rad/s, 224 / 26.9. The position loop (2.55 rad/s) stays a factor
    of 5.9 below it, so its gains, in acceleration units, are the same for every vehicle.
    ``overrides`` are ``ControllerGains`` fields set as given (e.g. ``control_period_s``).
    """
    base = ControllerGains(**overrides)
    lag = base.rotor_lag_target_s if base.rotor_lag_target_s is not None else params.tau_m_s
    omega = min(ATTITUDE_PER_ROTOR_BANDWIDTH / lag,
                math.sqrt(alpha_available_radps2(params) / ATTITUDE_STEP_RAD))
    placed = {"k_att_rp": omega * omega, "k_rate_rp": 2.0 * ATTITUDE_DAMPING * omega}
    placed = {k: v for k, v in placed.items() if k not in overrides}
    return replace(base, **placed)


@dataclass(frozen=True, slots=True, eq=False)
class VehicleEstimate:
    """What the controller knows of the vehicle (world ENU, body FLU).

    Attributes
    ----------
    p_m : ndarray (3,)   position [m].
    v_mps : ndarray (3,)   velocity [m/s].
    q_wxyz : ndarray (4,)   attitude body FLU -> ENU (autopilot telemetry).
    w_radps : ndarray (3,)   body rates [rad/s] (autopilot telemetry).
    """

    p_m: NDArray[np.float64]
    v_mps: NDArray[np.float64]
    q_wxyz: NDArray[np.float64]
    w_radps: NDArray[np.float64]

    def __post_init__(self) -> None:
        p = _floats("p_m", self.p_m, 3)
        v = _floats("v_mps", self.v_mps, 3)
        qw, qx, qy, qz = _floats("q_wxyz", self.q_wxyz, 4)
        w = _floats("w_radps", self.w_radps, 3)
        n = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        if n < 0.5:
            raise ValueError(f"q_wxyz must be a (near-)unit quaternion, got {self.q_wxyz!r}")
        _pack(self, p, v, (qw / n, qx / n, qy / n, qz / n), w)

    @classmethod
    def from_state(cls, state) -> VehicleEstimate:
        """Perfect estimate from anything with ``p_m, v_mps, q_wxyz, w_radps`` (a QuadState)."""
        return cls(state.p_m, state.v_mps, state.q_wxyz, state.w_radps)

    @classmethod
    def of_simulator(cls, p_m, v_mps, q_wxyz, w_radps) -> VehicleEstimate:
        """An estimate from a simulator's own finite arrays (p (3,), v (3,), unit q (4,),
        w (3,)), unchecked: the lockstep builds one per vehicle and control step, and the
        checks were a fifth of its controller's time. The quaternion is normalised as the
        checked constructor does. Anything from outside (telemetry) takes the constructor."""
        est = object.__new__(cls)
        qw, qx, qy, qz = q_wxyz.tolist()
        n = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        _pack(est, p_m.tolist(), v_mps.tolist(), (qw / n, qx / n, qy / n, qz / n),
              w_radps.tolist())
        return est


def _pack(est: VehicleEstimate, p, v, q, w) -> None:
    """One read-only copy of all 13 numbers, the fields views of it (one numpy allocation
    instead of five: this is built at the control rate)."""
    arr = np.array((*p, *v, *q, *w))
    arr.setflags(write=False)
    object.__setattr__(est, "p_m", arr[0:3])
    object.__setattr__(est, "v_mps", arr[3:6])
    object.__setattr__(est, "q_wxyz", arr[6:10])
    object.__setattr__(est, "w_radps", arr[10:13])


@dataclass(frozen=True, slots=True, eq=False)
class ControllerState:
    """Memory of the controller between steps.

    Attributes
    ----------
    t_s : float or None
        Time of the last step [s]; None before the first.
    int_e_p_ms : tuple of 3 float
        Integral of the position error [m s].
    rotor_model_radps : tuple of 4 float or None
        Modelled rotor speeds at ``t_s`` [rad/s]; None until the first step.
    rotor_cmd_radps : tuple of 4 float or None
        Rotor commands sent at ``t_s`` [rad/s].
    limited : bool
        The last output was saturated or tilt-limited (freezes integral growth).
    a_fb_mps2 : tuple of 3 float or None
        Low-passed feedback acceleration [m/s^2]; None until the first step.

    Plain tuples, not arrays: the state is rebuilt every step and never computed on as a
    vector (immutable without the cost of read-only arrays).
    """

    t_s: float | None = None
    int_e_p_ms: tuple[float, ...] = (0.0, 0.0, 0.0)
    rotor_model_radps: tuple[float, ...] | None = None
    rotor_cmd_radps: tuple[float, ...] | None = None
    limited: bool = False
    a_fb_mps2: tuple[float, ...] | None = None


@dataclass(frozen=True, slots=True, eq=False)
class ControlOutput:
    """One controller step's commands and flags (ENU/FLU).

    Attributes
    ----------
    rotor_radps : ndarray (4,)
        Rotor speed commands in ``[n_min, n_max]`` (rotor-lag compensated) [rad/s].
    q_sp_wxyz : ndarray (4,)
        Attitude setpoint body FLU -> ENU.
    thrust_norm : float
        Collective thrust / ``thrust_max_n`` in [0, 1] (SET_ATTITUDE_TARGET thrust).
    body_rates_ff_radps : ndarray (3,)
        Body-rate feed-forward of the flat map [rad/s, FLU].
    thrust_n : float
        Collective thrust command [N].
    tilt_deg : float
        Tilt of the commanded thrust vector from vertical [deg] (<= phi_max, (1.8)).
    saturated : bool
        The rotor allocation had to reduce thrust or torque (rotor limits (1.9) bind).
    tilt_limited : bool
        The thrust vector was projected into the tilt cone or the thrust range.
    feasible : bool
        The reference itself is flyable: its flat-map thrust lies within the thrust range,
        its tilt within ``phi_max``, its attitude is defined (not free fall), its body rates
        within the rate limits and its roll/pitch angular acceleration within what the
        rotors can give around hover. If not, its rate feed-forward is dropped.
    """

    rotor_radps: NDArray[np.float64]
    q_sp_wxyz: NDArray[np.float64]
    thrust_norm: float
    body_rates_ff_radps: NDArray[np.float64]
    thrust_n: float
    tilt_deg: float
    saturated: bool
    tilt_limited: bool
    feasible: bool




@kernel
def _rotmat_to_quat(r00, r01, r02, r10, r11, r12, r20, r21, r22):
    """Shepperd's method on scalars, w >= 0 (onboard.control.frames.quat_from_rotmat without
    checks)."""
    tr = r00 + r11 + r22
    if tr > max(r00, r11, r22):
        s = 2.0 * math.sqrt(1.0 + tr)
        q = (0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s)
    elif r00 >= r11 and r00 >= r22:
        s = 2.0 * math.sqrt(1.0 + r00 - r11 - r22)
        q = ((r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s)
    elif r11 >= r22:
        s = 2.0 * math.sqrt(1.0 + r11 - r00 - r22)
        q = ((r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + r22 - r00 - r11)
        q = ((r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s)
    return (-q[0], -q[1], -q[2], -q[3]) if q[0] < 0.0 else q


class FlatnessController:
    """Flatness feedforward + PID/geometric feedback; rotor and attitude outputs.

    Parameters
    ----------
    params : VehicleParams
    gains : ControllerGains, optional
        Default: :func:`gains_for` this vehicle.
    tilt_max_deg : float
        Tilt limit ``phi_max`` of thesis (1.8) for the commanded thrust vector, in (0, 89].
    """

    def __init__(
        self,
        params: VehicleParams,
        gains: ControllerGains | None = None,
        tilt_max_deg: float = 35.0,
    ) -> None:
        if not isinstance(params, VehicleParams):
            raise TypeError("params must be a VehicleParams")
        if not (isinstance(tilt_max_deg, (int, float)) and 0.0 < tilt_max_deg <= 89.0):
            raise ValueError(f"tilt_max_deg must be in (0, 89] deg, got {tilt_max_deg!r}")
        self.params = params
        self.gains = gains or gains_for(params)
        self.tilt_max_deg = float(tilt_max_deg)
        g = self.gains
        m = params.mass_kg
        self._tan_tilt = math.tan(math.radians(tilt_max_deg))
        self._c_max = g.thrust_headroom * params.thrust_max_n / m
        self._c_min = max(params.thrust_min_n / m, g.min_thrust_accel_mps2)
        if self._c_min >= self._c_max:
            raise ValueError("min_thrust_accel_mps2 leaves no thrust range below the headroom")
        self._inertia = tuple(float(j) for j in params.inertia_kgm2)
        self._decay = math.exp(-g.control_period_s / params.tau_m_s)
        self._alpha_avail = alpha_available_radps2(params)
        if g.rotor_lag_target_s is None:
            self._lag_gain = 1.0
        else:
            self._lag_gain = (1.0 - math.exp(-g.control_period_s / g.rotor_lag_target_s)) / (
                1.0 - self._decay
            )
        # Per-step constants, precomputed with the very operations the step used to repeat.
        self._kp = (g.kp_xy, g.kp_xy, g.kp_z)
        self._kd = (g.kd_xy, g.kd_xy, g.kd_z)
        self._ki = (g.ki_xy, g.ki_xy, g.ki_z)
        self._att_rate_rp = g.k_att_rp / g.k_rate_rp
        self._att_rate_yaw = g.k_att_yaw / g.k_rate_yaw
        self._lp_rate = (None if g.accel_fb_cutoff_hz is None
                         else -2.0 * math.pi * g.accel_fb_cutoff_hz)
        self._cos_tilt_tol = math.cos(math.radians(self.tilt_max_deg)) - 1e-12
        self._thrust_min_n = params.thrust_min_n
        self._thrust_max_n = params.thrust_max_n
        lp_on = g.accel_fb_cutoff_hz is not None
        self._consts = tuple(float(c) for c in (
            g.e_p_max_xy_m, g.e_v_max_xy_mps, g.e_p_max_z_m, g.e_v_max_z_mps, *self._ki,
            g.dt_max_s, g.int_zone_m, g.int_max_mps2, *self._kp, *self._kd,
            1.0 if lp_on else 0.0, self._lp_rate if lp_on else 0.0, self._c_min,
            self._tan_tilt, self._c_max, m, self._thrust_min_n, self._thrust_max_n,
            self._cos_tilt_tol, g.rate_max_rp_radps, g.rate_max_yaw_radps, self._alpha_avail,
            *self._inertia, self._att_rate_rp, self._att_rate_yaw, g.k_rate_rp, g.k_rate_yaw,
            params.tau_m_s, params.rotor_min_radps, params.rotor_max_radps, self._lag_gain))
        self._vehicle_consts = tuple(float(c) for c in (
            params.k_eta, params.rotor_min_radps, params.rotor_max_radps, params.arm_m,
            params.k_m))
        self._state = ControllerState()

    @property
    def kernel_consts(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """``(cs, vc)``: the control law's and the allocation's constants, for a simulator
        that runs :func:`_control_law` itself (``sim_bridge.physics.closed_loop``)."""
        return self._consts, self._vehicle_consts

    # ---- stateful convenience --------------------------------------------------------------
    @property
    def state(self) -> ControllerState:
        """Controller memory held by :meth:`update`."""
        return self._state

    def reset(self) -> None:
        """Forget integral and rotor model (e.g. after a landing or a mode switch)."""
        self._state = ControllerState()

    def update(self, t: float, ref: ArrayLike, est: VehicleEstimate, yaw_rad: float = 0.0,
               yaw_rate_radps: float = 0.0, yaw_acc_radps2: float = 0.0) -> ControlOutput:
        """:meth:`step` with the state held in the object."""
        self._state, out = self.step(t, ref, est, self._state, yaw_rad, yaw_rate_radps,
                                     yaw_acc_radps2)
        return out

    # ---- pure core -----------------------------------------------------------------------
    def step(
        self,
        t: float,
        ref: ArrayLike,
        est: VehicleEstimate,
        ctrl_state: ControllerState,
        yaw_rad: float = 0.0,
        yaw_rate_radps: float = 0.0,
        yaw_acc_radps2: float = 0.0,
    ) -> tuple[ControllerState, ControlOutput]:
        """One control step.

        Parameters
        ----------
        t : float
            Time [s]; not before ``ctrl_state.t_s``.
        ref : array_like, shape (5, 3)
            Reference rows p [m], v [m/s], a [m/s^2], jerk [m/s^3], snap [m/s^4] (ENU), as
            ``Trajectory.flat_outputs(t)``.
        est : VehicleEstimate
        ctrl_state : ControllerState
        yaw_rad, yaw_rate_radps, yaw_acc_radps2 : float
            Reference yaw ``psi`` (ENU, from east) and its derivatives.

        Returns
        -------
        (ControllerState, ControlOutput)
        """
        t = float(t)
        rows = np.asarray(ref, dtype=float)
        if rows.shape != (5, 3):
            raise ValueError(f"ref must be a (5, 3) array p, v, a, j, s; got {rows.shape}")
        (pr, vr, ar, jr, sr) = rows.tolist()
        if not all(map(math.isfinite, (*pr, *vr, *ar, *jr, *sr, t, yaw_rad, yaw_rate_radps,
                                       yaw_acc_radps2))):
            raise ValueError("ref, t and the yaw reference must be finite")
        if ctrl_state.t_s is not None and t < ctrl_state.t_s:
            raise ValueError(f"t={t} is before the last step t_s={ctrl_state.t_s}")
        return self._step(t, pr, vr, ar, jr, sr, est, ctrl_state, yaw_rad, yaw_rate_radps,
                          yaw_acc_radps2)

    def _step(self, t, pr, vr, ar, jr, sr, est, ctrl_state, yaw_rad, yaw_rate_radps,
              yaw_acc_radps2):
        """:meth:`step` after validation: the control law kernel on plain floats."""
        dt = 0.0 if ctrl_state.t_s is None else t - ctrl_state.t_s
        prev, model = ctrl_state.a_fb_mps2, ctrl_state.rotor_model_radps
        (integ, n_model, n_cmd, a_fb, q_sp, w_ff, thrust_n, tilt_deg, saturated, tilt_limited,
         feasible) = _control_law(
            dt, tuple(pr), tuple(vr), tuple(ar), tuple(jr), tuple(sr),
            tuple(est.p_m.tolist() + est.v_mps.tolist() + est.q_wxyz.tolist()
                  + est.w_radps.tolist()),
            ctrl_state.int_e_p_ms, ctrl_state.limited, prev is not None,
            prev if prev is not None else _ZERO3, model is not None,
            model if model is not None else _ZERO4,
            ctrl_state.rotor_cmd_radps if model is not None else _ZERO4,
            yaw_rad, yaw_rate_radps, yaw_acc_radps2, self._consts, self._vehicle_consts)
        new_state = ControllerState(t, integ, n_model, n_cmd, saturated or tilt_limited, a_fb)
        # One read-only array for the three vector outputs, handed out as views of it.
        arr = np.array((*n_cmd, *q_sp, *w_ff), dtype=float)
        arr.setflags(write=False)
        out = ControlOutput(
            rotor_radps=arr[0:4],
            q_sp_wxyz=arr[4:8],
            thrust_norm=min(1.0, thrust_n / self._thrust_max_n),
            body_rates_ff_radps=arr[8:11],
            thrust_n=thrust_n,
            tilt_deg=tilt_deg,
            saturated=saturated,
            tilt_limited=tilt_limited,
            feasible=feasible,
        )
        return new_state, out


_ZERO3 = (0.0, 0.0, 0.0)
_ZERO4 = (0.0, 0.0, 0.0, 0.0)


@kernel
def _control_law(dt, pr, vr, ar, jr, sr, x, int_e_p, limited, has_prev, prev, has_model,
                 model, cmd, yaw_rad, yaw_rate_radps, yaw_acc_radps2, cs, vc):
    """One step of the control law on plain floats (the module docstring's equations).

    ``x`` is the estimate (p, v, q, w: 13 floats), ``int_e_p``, ``prev`` (the low-passed
    feedback, if ``has_prev``), ``model`` and ``cmd`` (rotor model and last commands, if
    ``has_model``) the controller's memory; ``cs`` the per-step constants
    (``FlatnessController._consts``), ``vc`` the allocation's (``_allocate_kernel``).
    Returns integral, rotor model, rotor commands, feedback acceleration, attitude
    setpoint, rate feed-forward, thrust [N], tilt [deg], saturated, tilt_limited, feasible.
    """
    px, py, pz, vx, vy, vz = x[0], x[1], x[2], x[3], x[4], x[5]
    qw, qx, qy, qz, wx, wy, wz = x[6], x[7], x[8], x[9], x[10], x[11], x[12]

    # -- position loop -------------------------------------------------------------------
    ep0, ep1 = _clamp_xy(pr[0] - px, pr[1] - py, cs[0])
    ev0, ev1 = _clamp_xy(vr[0] - vx, vr[1] - vy, cs[1])
    ep = (ep0, ep1, min(max(pr[2] - pz, -cs[2]), cs[2]))
    ev = (ev0, ev1, min(max(vr[2] - vz, -cs[3]), cs[3]))
    integ = [int_e_p[0], int_e_p[1], int_e_p[2]]
    ki = (cs[4], cs[5], cs[6])
    if 0.0 < dt <= cs[7]:
        for i in range(3):
            grow = integ[i] * ep[i] > 0.0
            # Conditional integration: while the output is limited, only unwinding.
            if not (limited and grow) and ki[i] > 0.0 and abs(ep[i]) < cs[8]:
                lim = cs[9] / ki[i]
                integ[i] = min(max(integ[i] + ep[i] * dt, -lim), lim)
    a_fb = (cs[10] * ep[0] + cs[13] * ev[0] + ki[0] * integ[0],
            cs[11] * ep[1] + cs[14] * ev[1] + ki[1] * integ[1],
            cs[12] * ep[2] + cs[15] * ev[2] + ki[2] * integ[2])
    if cs[16] > 0.0 and has_prev:
        # Exact first-order response over dt (a zero-order-held input).
        lp = 1.0 - math.exp(cs[17] * dt)
        a_fb = (prev[0] + lp * (a_fb[0] - prev[0]), prev[1] + lp * (a_fb[1] - prev[1]),
                prev[2] + lp * (a_fb[2] - prev[2]))
    t0, t1, t2 = ar[0] + a_fb[0], ar[1] + a_fb[1], ar[2] + a_fb[2] + GRAVITY_MPS2

    # -- thrust cone (1.8) and thrust range, vertical first ------------------------------
    c_min, c_max = cs[18], cs[20]
    tilt_limited = False
    if t2 < c_min:
        t2 = c_min
        tilt_limited = True
    h = math.hypot(t0, t1)
    h_max = t2 * cs[19]
    if t2 > c_max:
        t2, h_max = c_max, 0.0
        tilt_limited = True
    else:
        h_max = min(h_max, math.sqrt(c_max**2 - t2 ** 2))
    if h > h_max:
        s = h_max / h
        t0 *= s
        t1 *= s
        tilt_limited = True
    c_cmd = math.sqrt(t0 ** 2 + t1 ** 2 + t2 ** 2)
    zd = (t0 / c_cmd, t1 / c_cmd, t2 / c_cmd)
    xd, yd, _, _ = _body_axes(zd, yaw_rad)

    # -- feedforward: the reference's own flat map ---------------------------------------
    _, _, zr, c_ref, w_ff, dw_ff, defined = _flat_map_scalar(
        ar, jr, sr, yaw_rad, yaw_rate_radps, yaw_acc_radps2)
    m = cs[21]
    feasible = (defined and cs[22] <= m * c_ref <= cs[23]
                and zr[2] >= cs[24]
                and math.hypot(w_ff[0], w_ff[1]) <= cs[25]
                and abs(w_ff[2]) <= cs[26]
                and math.hypot(dw_ff[0], dw_ff[1]) <= cs[27])
    if not feasible or tilt_limited:
        # The reference's rates belong to an attitude we are not flying: feeding them
        # forward would rotate the vehicle past the tilt cone. Keep the heading only.
        w_ff, dw_ff = (0.0, 0.0, yaw_rate_radps), (0.0, 0.0, yaw_acc_radps2)

    # -- attitude loop (Lee et al.) ------------------------------------------------------
    r00 = 1.0 - 2.0 * (qy * qy + qz * qz)
    r01 = 2.0 * (qx * qy - qw * qz)
    r02 = 2.0 * (qx * qz + qw * qy)
    r10 = 2.0 * (qx * qy + qw * qz)
    r11 = 1.0 - 2.0 * (qx * qx + qz * qz)
    r12 = 2.0 * (qy * qz - qw * qx)
    r20 = 2.0 * (qx * qz - qw * qy)
    r21 = 2.0 * (qy * qz + qw * qx)
    r22 = 1.0 - 2.0 * (qx * qx + qy * qy)
    # M = R^T R_d, M_ij = b_i . d_j (b_i the actual body axes, the columns of R): maps
    # desired-frame vectors into the body frame.
    xd0, xd1, xd2 = xd
    yd0, yd1, yd2 = yd
    zd0, zd1, zd2 = zd
    m00 = r00 * xd0 + r10 * xd1 + r20 * xd2
    m01 = r00 * yd0 + r10 * yd1 + r20 * yd2
    m02 = r00 * zd0 + r10 * zd1 + r20 * zd2
    m10 = r01 * xd0 + r11 * xd1 + r21 * xd2
    m11 = r01 * yd0 + r11 * yd1 + r21 * yd2
    m12 = r01 * zd0 + r11 * zd1 + r21 * zd2
    m20 = r02 * xd0 + r12 * xd1 + r22 * xd2
    m21 = r02 * yd0 + r12 * yd1 + r22 * yd2
    m22 = r02 * zd0 + r12 * zd1 + r22 * zd2
    # e_R = (R_d^T R - R^T R_d)^vee / 2 = (M^T - M)^vee / 2.
    e_rx = 0.5 * (m12 - m21)
    e_ry = 0.5 * (m20 - m02)
    e_rz = 0.5 * (m01 - m10)
    w0, w1, w2 = w_ff
    wd0 = m00 * w0 + m01 * w1 + m02 * w2
    wd1 = m10 * w0 + m11 * w1 + m12 * w2
    wd2 = m20 * w0 + m21 * w1 + m22 * w2
    a0, a1, a2 = dw_ff
    dwd0 = m00 * a0 + m01 * a1 + m02 * a2
    dwd1 = m10 * a0 + m11 * a1 + m12 * a2
    dwd2 = m20 * a0 + m21 * a1 + m22 * a2
    # w^ R^T R_d w_d
    cw0, cw1, cw2 = wy * wd2 - wz * wd1, wz * wd0 - wx * wd2, wx * wd1 - wy * wd0
    jx, jy, jz = cs[28], cs[29], cs[30]
    # Lee's law written as a cascade, alpha = K_w (w_sp - w) with the rate setpoint
    # w_sp = w_d - (K_R / K_w) e_R, so that the rate setpoint can be limited.
    rmax, ymax = cs[25], cs[26]
    sp_x = wd0 - cs[31] * e_rx
    sp_y = wd1 - cs[31] * e_ry
    sp_n = math.hypot(sp_x, sp_y)
    if sp_n > rmax:
        sp_x, sp_y = sp_x * rmax / sp_n, sp_y * rmax / sp_n
    sp_z = min(max(wd2 - cs[32] * e_rz, -ymax), ymax)
    alpha0 = cs[33] * (sp_x - wx) - cw0 + dwd0
    alpha1 = cs[33] * (sp_y - wy) - cw1 + dwd1
    alpha2 = cs[34] * (sp_z - wz) - cw2 + dwd2
    jw0, jw1, jw2 = jx * wx, jy * wy, jz * wz
    # Gyroscopic term w x J w.
    gy0, gy1, gy2 = wy * jw2 - wz * jw1, wz * jw0 - wx * jw2, wx * jw1 - wy * jw0
    # Thrust along the actual body z: no push in a direction the vehicle is not facing yet.
    c_body = max(t0 * r02 + t1 * r12 + t2 * r22, c_min)
    thrust_n = m * c_body
    n_des, saturated = _allocate_kernel(vc, thrust_n, jx * alpha0 + gy0, jy * alpha1 + gy1,
                                        jz * alpha2 + gy2)

    # -- rotor-lag compensation with a model of our own rotors ---------------------------
    n_lo, n_hi = cs[36], cs[37]
    if not has_model:
        n_model = n_des
    else:
        decay = math.exp(-dt / cs[35])
        x0, x1, x2, x3 = model
        c0, c1, c2, c3 = cmd
        n_model = (c0 + (x0 - c0) * decay, c1 + (x1 - c1) * decay,
                   c2 + (x2 - c2) * decay, c3 + (x3 - c3) * decay)
    lag = cs[38]
    x0, x1, x2, x3 = n_model
    d0, d1, d2, d3 = n_des
    n_cmd = (min(max(x0 + (d0 - x0) * lag, n_lo), n_hi),
             min(max(x1 + (d1 - x1) * lag, n_lo), n_hi),
             min(max(x2 + (d2 - x2) * lag, n_lo), n_hi),
             min(max(x3 + (d3 - x3) * lag, n_lo), n_hi))

    q_sp = _rotmat_to_quat(xd0, yd0, zd0, xd1, yd1, zd1, xd2, yd2, zd2)
    tilt_deg = math.degrees(math.acos(min(1.0, max(-1.0, zd2))))
    return ((integ[0], integ[1], integ[2]), n_model, n_cmd, a_fb, q_sp, w_ff, thrust_n,
            tilt_deg, saturated, tilt_limited, feasible)


@kernel
def _clamp_xy(e0: float, e1: float, limit: float) -> tuple[float, float]:
    n = math.hypot(e0, e1)
    if n > limit:
        e0 *= limit / n
        e1 *= limit / n
    return e0, e1
