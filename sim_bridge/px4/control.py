"""PX4-style navigator and multicopter position controller of the sim_bridge vehicle (pure).

PX4 flies its position modes (HOLD, POSCTL, TAKEOFF, LAND, RTL, and OFFBOARD with position
or velocity setpoints) with a cascade: position P -> velocity PID -> acceleration ->
thrust vector -> attitude and collective thrust (``mc_pos_control``,
``PositionControl.cpp``). This module is that cascade in ENU, feeding the quadrotor's own
attitude controller, and the navigator that turns a flight mode into a setpoint.

Everything here is ENU/FLU and SI; the offboard setpoint types are already converted from
the NED/FRD wire by ``sim_bridge/px4/mavlink_io.py``. Unset components are ``nan``, as in PX4's
``trajectory_setpoint``. Scalar math on purpose: this runs at 250 Hz and small numpy calls
would dominate (see docs/sim-bridge.md for the measurement).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from onboard.control.vehicle import GRAVITY_MPS2
from sim_bridge.px4.modes import CommanderState, FlightMode
from sim_bridge.px4.params import ParamStore

__all__ = [
    "PositionSetpoint",
    "AttitudeSetpoint",
    "RotorSetpoint",
    "Setpoint",
    "ControlGains",
    "ControllerState",
    "ThrustAttitude",
    "gains_from_params",
    "position_control",
    "navigator_setpoint",
    "thrust_yaw_to_quat",
]

_NAN = math.nan
_INT_LIMIT_MPS2 = 3.0  # anti-windup: the integrator may cancel at most this disturbance
_THRUST_Z_MIN = 0.1  # keep a tenth of g upwards so attitude stays defined in free fall


@dataclass(frozen=True, slots=True)
class PositionSetpoint:
    """A PX4 ``trajectory_setpoint`` in ENU: ``nan`` components are not controlled.

    Attributes
    ----------
    p_m, v_mps, a_mps2 : tuple of 3 float
        Position (m, relative to home), velocity (m/s) and acceleration feed-forward
        (m/s^2), ENU. Where position is set, velocity is its feed-forward.
    yaw_rad : float
        Heading ENU (from east towards north); ``nan`` keeps the current heading.
    yaw_rate_radps : float
        Yaw rate feed-forward about world up (rad/s); ``nan`` is 0.
    """

    p_m: tuple[float, float, float] = (_NAN, _NAN, _NAN)
    v_mps: tuple[float, float, float] = (_NAN, _NAN, _NAN)
    a_mps2: tuple[float, float, float] = (_NAN, _NAN, _NAN)
    yaw_rad: float = _NAN
    yaw_rate_radps: float = _NAN


@dataclass(frozen=True, slots=True)
class AttitudeSetpoint:
    """An offboard attitude/rate setpoint in ENU/FLU (SET_ATTITUDE_TARGET, converted).

    Attributes
    ----------
    q_wxyz : tuple of 4 float or None
        Attitude body FLU -> world ENU; ``None`` when the sender ignores attitude (mask 128),
        then ``body_rates_radps`` are rate commands.
    body_rates_radps : tuple of 3 float
        Body rates FLU (rad/s); with an attitude they are feed-forward. Ignored axes are 0.
    thrust_norm : float or None
        Collective thrust normalised by the maximum (0..1); ``None`` when ignored (mask 64).
    """

    q_wxyz: tuple[float, float, float, float] | None
    body_rates_radps: tuple[float, float, float]
    thrust_norm: float | None


@dataclass(frozen=True, slots=True)
class RotorSetpoint:
    """Rotor speeds (rad/s, PX4 quad-X numbering 1..4 as ``onboard.control.vehicle``)."""

    rotor_radps: tuple[float, float, float, float]


Setpoint = PositionSetpoint | AttitudeSetpoint | RotorSetpoint


@dataclass(frozen=True, slots=True)
class ControlGains:
    """The MPC_* parameters as the controller uses them (SI units, radians)."""

    xy_p: float
    z_p: float
    xy_vel_p: float
    xy_vel_i: float
    z_vel_p: float
    z_vel_i: float
    vel_max_xy_mps: float
    vel_max_up_mps: float
    vel_max_dn_mps: float
    tilt_max_rad: float
    thr_hover: float
    thr_min: float
    thr_max: float


def gains_from_params(store: ParamStore, climb_rate_mps: float | None = None) -> ControlGains:
    """Gains from a parameter store; ``climb_rate_mps`` overrides MPC_Z_VEL_MAX_UP (takeoff)."""
    return ControlGains(
        xy_p=float(store["MPC_XY_P"]),
        z_p=float(store["MPC_Z_P"]),
        xy_vel_p=float(store["MPC_XY_VEL_P_ACC"]),
        xy_vel_i=float(store["MPC_XY_VEL_I_ACC"]),
        z_vel_p=float(store["MPC_Z_VEL_P_ACC"]),
        z_vel_i=float(store["MPC_Z_VEL_I_ACC"]),
        vel_max_xy_mps=float(store["MPC_XY_VEL_MAX"]),
        vel_max_up_mps=float(
            store["MPC_Z_VEL_MAX_UP"] if climb_rate_mps is None else climb_rate_mps
        ),
        vel_max_dn_mps=float(store["MPC_Z_VEL_MAX_DN"]),
        tilt_max_rad=math.radians(float(store["MPC_TILTMAX_AIR"])),
        thr_hover=float(store["MPC_THR_HOVER"]),
        thr_min=float(store["MPC_THR_MIN"]),
        thr_max=float(store["MPC_THR_MAX"]),
    )


@dataclass(frozen=True, slots=True)
class ControllerState:
    """Integral term of the velocity loop, already times its I gain (m/s^2, ENU)."""

    vel_int_mps2: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True, slots=True)
class ThrustAttitude:
    """Controller output for the quadrotor's attitude loop.

    Attributes
    ----------
    q_wxyz : tuple of 4 float
        Desired attitude, body FLU -> world ENU.
    thrust_norm : float
        Collective thrust normalised by the maximum (0..1).
    yaw_rate_ff_radps : float
        Yaw-rate feed-forward about body z (rad/s).
    """

    q_wxyz: tuple[float, float, float, float]
    thrust_norm: float
    yaw_rate_ff_radps: float


def _clamp(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


def thrust_yaw_to_quat(z_b: tuple[float, float, float], yaw_rad: float
                       ) -> tuple[float, float, float, float]:
    """Attitude with body z along ``z_b`` (unit, ENU, z_b[2] > 0) and heading ``yaw_rad``.

    Mellinger's construction (docs/quadrotor.md): ``x_C = (cos psi, sin psi, 0)``,
    ``y_B = z_B x x_C / |.|``, ``x_B = y_B x z_B``. That matrix is exactly the Z-X-Y Euler
    rotation ``Rz(psi) Rx(phi) Ry(theta)`` (its ``y_B`` is orthogonal to ``x_C``), so the
    quaternion is the product of three elementary ones: a few scalar operations instead of
    a matrix-to-quaternion conversion (a test pins the two against each other).

    Returns
    -------
    tuple of 4 float
        ``(w, x, y, z)``, body FLU -> world ENU.
    """
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    # z_B in the yawed frame: Rx(phi) Ry(theta) e_z = (sin th, -sin ph cos th, cos ph cos th).
    zx = c * z_b[0] + s * z_b[1]
    zy = -s * z_b[0] + c * z_b[1]
    zz = z_b[2]
    phi = math.atan2(-zy, zz)
    theta = math.atan2(zx, math.hypot(zy, zz))
    cz, sz = math.cos(0.5 * yaw_rad), math.sin(0.5 * yaw_rad)
    cx, sx = math.cos(0.5 * phi), math.sin(0.5 * phi)
    cy, sy = math.cos(0.5 * theta), math.sin(0.5 * theta)
    # q = qz(psi) * qx(phi) * qy(theta), Hamilton product written out.
    w = cz * cx * cy - sz * sx * sy
    x = cz * sx * cy - sz * cx * sy
    y = cz * cx * sy + sz * sx * cy
    z = sz * cx * cy + cz * sx * sy
    return (w, x, y, z) if w >= 0.0 else (-w, -x, -y, -z)


def position_control(
    ctrl: ControllerState,
    sp: PositionSetpoint,
    p_m: tuple[float, float, float],
    v_mps: tuple[float, float, float],
    yaw_now_rad: float,
    gains: ControlGains,
    dt_s: float,
) -> tuple[ControllerState, ThrustAttitude]:
    """One step of the position -> velocity -> acceleration -> thrust cascade.

    Parameters
    ----------
    ctrl : ControllerState
        Integrator state.
    sp : PositionSetpoint
        Setpoint, ENU; ``nan`` components free.
    p_m, v_mps : tuple of 3 float
        Estimated position (m) and velocity (m/s), ENU.
    yaw_now_rad : float
        Current heading ENU (rad), used when ``sp.yaw_rad`` is ``nan``.
    gains : ControlGains
    dt_s : float
        Control period (s, > 0) for the integrator.

    Returns
    -------
    (ControllerState, ThrustAttitude)
    """
    if not dt_s > 0:
        raise ValueError(f"dt_s must be > 0, got {dt_s}")
    kp = (gains.xy_p, gains.xy_p, gains.z_p)
    kv = (gains.xy_vel_p, gains.xy_vel_p, gains.z_vel_p)
    ki = (gains.xy_vel_i, gains.xy_vel_i, gains.z_vel_i)
    v_sp = [_NAN, _NAN, _NAN]
    for i in range(3):
        ff = sp.v_mps[i]
        if sp.p_m[i] == sp.p_m[i]:  # finite test without a call: nan != nan
            v_sp[i] = kp[i] * (sp.p_m[i] - p_m[i]) + (ff if ff == ff else 0.0)
        elif ff == ff:
            v_sp[i] = ff
    # Speed limits as PX4: horizontal norm, and separate climb/descent rates.
    if v_sp[0] == v_sp[0] and v_sp[1] == v_sp[1]:
        n = math.hypot(v_sp[0], v_sp[1])
        if n > gains.vel_max_xy_mps:
            v_sp[0] *= gains.vel_max_xy_mps / n
            v_sp[1] *= gains.vel_max_xy_mps / n
    if v_sp[2] == v_sp[2]:
        v_sp[2] = _clamp(v_sp[2], -gains.vel_max_dn_mps, gains.vel_max_up_mps)

    acc = [0.0, 0.0, 0.0]
    integ = list(ctrl.vel_int_mps2)
    for i in range(3):
        a_ff = sp.a_mps2[i]
        a_ff = a_ff if a_ff == a_ff else 0.0
        if v_sp[i] == v_sp[i]:
            err = v_sp[i] - v_mps[i]
            integ[i] = _clamp(integ[i] + ki[i] * err * dt_s, -_INT_LIMIT_MPS2, _INT_LIMIT_MPS2)
            acc[i] = kv[i] * err + integ[i] + a_ff
        else:
            integ[i] = 0.0
            acc[i] = a_ff

    # Thrust vector (specific force, ENU), tilt-limited as thesis (1.8) / MPC_TILTMAX_AIR.
    fx, fy, fz = acc[0], acc[1], max(acc[2] + GRAVITY_MPS2, _THRUST_Z_MIN * GRAVITY_MPS2)
    f_xy = math.hypot(fx, fy)
    f_xy_max = fz * math.tan(gains.tilt_max_rad)
    if f_xy > f_xy_max:
        fx, fy = fx * f_xy_max / f_xy, fy * f_xy_max / f_xy
    f_norm = math.sqrt(fx * fx + fy * fy + fz * fz)
    thrust = _clamp(gains.thr_hover * f_norm / GRAVITY_MPS2, gains.thr_min, gains.thr_max)

    yaw = sp.yaw_rad if sp.yaw_rad == sp.yaw_rad else yaw_now_rad
    q = thrust_yaw_to_quat((fx / f_norm, fy / f_norm, fz / f_norm), yaw)
    rate_ff = sp.yaw_rate_radps if sp.yaw_rate_radps == sp.yaw_rate_radps else 0.0
    return ControllerState((integ[0], integ[1], integ[2])), ThrustAttitude(q, thrust, rate_ff)


def navigator_setpoint(
    cmd: CommanderState,
    offboard: Setpoint | None,
    store: ParamStore,
) -> tuple[Setpoint | None, bool]:
    """What the vehicle flies now: the setpoint of the current mode.

    Parameters
    ----------
    cmd : CommanderState
        Commander state (mode, armed, latched navigation target).
    offboard : Setpoint or None
        Last offboard setpoint received (ENU/FLU), used in OFFBOARD only.
    store : ParamStore
        Parameters (MPC_LAND_SPEED).

    Returns
    -------
    (setpoint, takeoff)
        ``setpoint`` is ``None`` when the rotors must stop (disarmed, terminated) or idle on
        the ground; ``takeoff`` says the climb rate is limited to MPC_TKO_SPEED instead of
        MPC_Z_VEL_MAX_UP.
    """
    if not cmd.armed or cmd.terminated:
        return None, False
    mode = cmd.mode
    if mode is FlightMode.OFFBOARD:
        return offboard, False
    target = cmd.nav_target_m
    if target is None:  # mode entered since the last tick; hold still until it latches
        return PositionSetpoint(v_mps=(0.0, 0.0, 0.0)), False
    land_speed = float(store["MPC_LAND_SPEED"])
    if mode is FlightMode.LAND or (mode is FlightMode.RTL and cmd.rtl_descending):
        if cmd.landed:
            return None, False
        xy = (0.0, 0.0) if mode is FlightMode.RTL else (target[0], target[1])
        return PositionSetpoint(p_m=(xy[0], xy[1], _NAN), v_mps=(_NAN, _NAN, -land_speed)), False
    if mode is FlightMode.RTL:
        return PositionSetpoint(p_m=(0.0, 0.0, target[2])), False
    if mode is FlightMode.TAKEOFF:
        return PositionSetpoint(p_m=target), True
    if mode is FlightMode.ALTCTL:
        # Altitude mode without sticks: hold height, brake horizontally, let the wind drift it.
        return PositionSetpoint(p_m=(_NAN, _NAN, target[2]), v_mps=(0.0, 0.0, _NAN)), False
    if cmd.landed and not cmd.airborne_since_arming:
        # Armed on the ground in a hold mode: PX4 idles the motors instead of climbing.
        return None, False
    return PositionSetpoint(p_m=target), False
