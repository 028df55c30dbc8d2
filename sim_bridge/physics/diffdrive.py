"""Software differential-drive robot: a unicycle on two lagged, saturated wheels.

State (world ENU, see docs/conventions.md; yaw from +x (east) counter-clockwise)::

    x, y [m] position on the ground plane, z [m] the plane's height (constant),
    yaw [rad], v_left, v_right [m/s] wheel rim speeds

Dynamics (thesis Chapter 12 applies the method to such robots)::

    v_wheel_cmd = (v - w b / 2, v + w b / 2), scaled into |v_wheel| <= v_wheel_max
    dv_wheel/dt = (v_wheel_cmd - v_wheel) / tau,  |dv_wheel/dt| <= a_wheel_max
    v = (1 - slip) (v_right + v_left) / 2,  w = (1 - slip) (v_right - v_left) / b
    dx/dt = v cos(yaw), dy/dt = v sin(yaw), dyaw/dt = w

The wheel command is scaled as a pair, not clipped wheel by wheel, so that saturation
keeps the commanded path curvature (clipping one wheel alone would turn the robot off its
path). The lag is solved exactly for a held command and then rate-limited; the body moves
on the exact arc of the step's mean wheel speeds, so a constant command gives an exact
circle whatever ``dt_s``. ``slip`` is longitudinal slip (the ground sees that fraction less
than the wheel rims); ``noise_mps`` adds Gaussian noise to each wheel's ground speed, drawn
from the ``rng`` passed to :func:`step` so runs stay reproducible.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["DiffDriveParams", "DiffDriveState", "step", "wheel_commands", "body_limits"]

_OMEGA_EPS_RADPS = 1e-9  # below this the arc is a straight line (avoids v/w blowing up)


@dataclass(frozen=True, slots=True)
class DiffDriveParams:
    """Physical parameters of a differential-drive robot (all SI)."""

    track_width_m: float
    wheel_speed_max_mps: float
    wheel_accel_max_mps2: float
    wheel_time_constant_s: float = 0.0
    slip: float = 0.0
    noise_mps: float = 0.0
    ground_z_m: float = 0.0

    def __post_init__(self) -> None:
        for name in ("track_width_m", "wheel_speed_max_mps", "wheel_accel_max_mps2"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"DiffDriveParams.{name} must be finite and > 0, got {value}")
        for name in ("wheel_time_constant_s", "noise_mps"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"DiffDriveParams.{name} must be finite and >= 0, got {value}")
        if not (math.isfinite(self.slip) and 0.0 <= self.slip < 1.0):
            raise ValueError(f"DiffDriveParams.slip must be in [0, 1), got {self.slip}")
        if not math.isfinite(self.ground_z_m):
            raise ValueError(f"DiffDriveParams.ground_z_m must be finite, got {self.ground_z_m}")


@dataclass(frozen=True, slots=True)
class DiffDriveState:
    """True state of the simulated robot (world ENU)."""

    x_m: float
    y_m: float
    yaw_rad: float
    v_left_mps: float = 0.0
    v_right_mps: float = 0.0
    z_m: float = 0.0

    def __post_init__(self) -> None:
        for name in ("x_m", "y_m", "yaw_rad", "v_left_mps", "v_right_mps", "z_m"):
            value = getattr(self, name)
            if not math.isfinite(value):
                raise ValueError(f"DiffDriveState.{name} must be finite, got {value}")

    @property
    def p_enu_m(self) -> tuple[float, float, float]:
        return (self.x_m, self.y_m, self.z_m)

    def body_speeds(self, params: DiffDriveParams) -> tuple[float, float]:
        """Ground-truth (v [m/s], omega [rad/s]) of the body, slip included, noise not."""
        k = 1.0 - params.slip
        return (
            k * 0.5 * (self.v_right_mps + self.v_left_mps),
            k * (self.v_right_mps - self.v_left_mps) / params.track_width_m,
        )

    def v_enu_mps(self, params: DiffDriveParams) -> tuple[float, float, float]:
        v, _ = self.body_speeds(params)
        return (v * math.cos(self.yaw_rad), v * math.sin(self.yaw_rad), 0.0)


def body_limits(params: DiffDriveParams) -> tuple[float, float]:
    """The largest body speed [m/s] and turn rate [rad/s] the wheels allow (each alone)."""
    return params.wheel_speed_max_mps, 2.0 * params.wheel_speed_max_mps / params.track_width_m


def wheel_commands(params: DiffDriveParams, v_cmd_mps: float,
                   omega_cmd_radps: float) -> tuple[float, float]:
    """Wheel rim speed commands (left, right) for a body command, saturated as a pair."""
    if not (math.isfinite(v_cmd_mps) and math.isfinite(omega_cmd_radps)):
        raise ValueError(f"diff-drive command must be finite, got v={v_cmd_mps} "
                         f"omega={omega_cmd_radps}")
    half = 0.5 * omega_cmd_radps * params.track_width_m
    left, right = v_cmd_mps - half, v_cmd_mps + half
    peak = max(abs(left), abs(right))
    if peak > params.wheel_speed_max_mps:
        scale = params.wheel_speed_max_mps / peak
        left, right = left * scale, right * scale
    return left, right


def _lag(v0: float, u: float, params: DiffDriveParams, dt_s: float) -> float:
    tau = params.wheel_time_constant_s
    target = u if tau == 0.0 else u + (v0 - u) * math.exp(-dt_s / tau)
    max_dv = params.wheel_accel_max_mps2 * dt_s
    return v0 + min(max(target - v0, -max_dv), max_dv)


def step(state: DiffDriveState, v_cmd_mps: float, omega_cmd_radps: float, dt_s: float,
         rng: np.random.Generator | None, params: DiffDriveParams) -> DiffDriveState:
    """Advance the robot by ``dt_s`` with the body command held over the step.

    ``rng`` is needed only when ``params.noise_mps > 0``. The result keeps ``z_m`` on the
    ground plane ``params.ground_z_m``.
    """
    if not (math.isfinite(dt_s) and dt_s > 0.0):
        raise ValueError(f"dt_s must be finite and > 0, got {dt_s}")
    u_left, u_right = wheel_commands(params, v_cmd_mps, omega_cmd_radps)
    v_left = _lag(state.v_left_mps, u_left, params, dt_s)
    v_right = _lag(state.v_right_mps, u_right, params, dt_s)
    k = 1.0 - params.slip
    g_left = k * 0.5 * (state.v_left_mps + v_left)
    g_right = k * 0.5 * (state.v_right_mps + v_right)
    if params.noise_mps > 0.0:
        if rng is None:
            raise ValueError("step: params.noise_mps > 0 needs an rng")
        g_left += params.noise_mps * float(rng.standard_normal())
        g_right += params.noise_mps * float(rng.standard_normal())
    v = 0.5 * (g_right + g_left)
    w = (g_right - g_left) / params.track_width_m
    yaw0 = state.yaw_rad
    yaw1 = yaw0 + w * dt_s
    if abs(w) < _OMEGA_EPS_RADPS:
        mid = yaw0 + 0.5 * w * dt_s
        dx, dy = v * dt_s * math.cos(mid), v * dt_s * math.sin(mid)
    else:
        r = v / w
        dx, dy = r * (math.sin(yaw1) - math.sin(yaw0)), -r * (math.cos(yaw1) - math.cos(yaw0))
    yaw1 = math.atan2(math.sin(yaw1), math.cos(yaw1))
    return DiffDriveState(state.x_m + dx, state.y_m + dy, yaw1, v_left, v_right,
                          params.ground_z_m)
