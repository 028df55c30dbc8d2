"""PX4 rover offboard rules and the differential rover's velocity controller (pure).

Facts (PX4 ``docs/en/flight_modes/offboard.md``, MAVLink section "Rover";
``src/modules/rover_differential/DifferentialVelControl``):

* SET_POSITION_TARGET_LOCAL_NED: a velocity ``vx, vy`` or a position ``x, y``; ``z``, ``vz``
  and the acceleration fields are ignored; a differential (or Ackermann) rover ignores
  ``yaw`` / ``yaw_rate`` and takes its heading from the velocity's direction
  (``bearing = atan2(vy, vx)``, speed ``|v|``).
* The heading is flown by a P controller on the heading error; while that error exceeds
  RD_TRANS_DRV_TRN the rover stops and turns on the spot, and drives again under
  RD_TRANS_TRN_DRV.
* The offboard stream must run at 2 Hz or more for over a second before OFFBOARD engages
  (:func:`stream_established`).

All vectors here are ENU (x east, y north) and yaw is ENU yaw (from east, counter-clockwise),
so ``bearing = atan2(v_north, v_east)``; the wire's NED is converted at the message edge.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from sim_bridge.px4.modes import CommanderState, FlightMode
from sim_bridge.px4.params import ParamStore

__all__ = [
    "STREAM_MIN_RATE_HZ",
    "STREAM_MIN_DURATION_S",
    "StreamState",
    "stream_arrival",
    "stream_established",
    "RoverVelocity",
    "RoverPosition",
    "RoverSetpoint",
    "DriveState",
    "DriveCommand",
    "rover_navigator",
    "velocity_control",
]

STREAM_MIN_RATE_HZ = 2.0
STREAM_MIN_DURATION_S = 1.0
_STOPPED_MPS = 1e-3  # a requested speed under this is "stand still", not a bearing


# --- the offboard stream gate -------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class StreamState:
    """Since when setpoints have arrived without a gap longer than 1 / STREAM_MIN_RATE_HZ,
    and when the last one arrived (s, vehicle time; -inf: never)."""

    t_start_s: float = -math.inf
    t_last_s: float = -math.inf


def stream_arrival(s: StreamState, t: float) -> StreamState:
    """A setpoint arrived at ``t``: a gap longer than the 2-Hz period restarts the stream."""
    if t - s.t_last_s > 1.0 / STREAM_MIN_RATE_HZ:
        return StreamState(t, t)
    return replace(s, t_last_s=t)


def stream_established(s: StreamState, t: float) -> bool:
    """Has the stream run at >= 2 Hz for more than a second, and is it still running at ``t``?"""
    return (t - s.t_last_s <= 1.0 / STREAM_MIN_RATE_HZ
            and t - s.t_start_s > STREAM_MIN_DURATION_S)


# --- setpoints ------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class RoverVelocity:
    """A horizontal velocity setpoint (m/s, ENU)."""

    v_mps: tuple[float, float]


@dataclass(frozen=True, slots=True)
class RoverPosition:
    """A horizontal position setpoint (m, ENU, relative to the local origin)."""

    p_m: tuple[float, float]


RoverSetpoint = RoverVelocity | RoverPosition


# --- navigator ------------------------------------------------------------------------------
_HOLDING = frozenset({FlightMode.HOLD, FlightMode.POSCTL})


def rover_navigator(commander: CommanderState, offboard: RoverSetpoint | None,
                    p_local_m: tuple[float, float], store: ParamStore
                    ) -> RoverVelocity | None:
    """The velocity the rover drives now; ``None``: disarmed (wheels unpowered).

    OFFBOARD drives the last setpoint (a position becomes a speed towards it); HOLD and
    POSCTL (no sticks) stand still; RTL drives home and stands still there.
    """
    if not commander.armed:
        return None
    mode = commander.mode
    target: tuple[float, float] | None = None
    if mode is FlightMode.OFFBOARD:
        if isinstance(offboard, RoverVelocity):
            return offboard
        if isinstance(offboard, RoverPosition):
            target = offboard.p_m
    elif mode is FlightMode.RTL:
        target = (0.0, 0.0)
    if target is None or mode in _HOLDING:
        return RoverVelocity((0.0, 0.0))
    dx, dy = target[0] - p_local_m[0], target[1] - p_local_m[1]
    dist = math.hypot(dx, dy)
    if dist <= float(store["NAV_ACC_RAD"]):
        return RoverVelocity((0.0, 0.0))
    speed = min(float(store["RO_POS_P"]) * dist, float(store["RO_SPEED_LIM"]))
    return RoverVelocity((speed * dx / dist, speed * dy / dist))


# --- velocity controller ----------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class DriveState:
    """Velocity controller memory: spot turning or driving, and the slewed speed setpoint."""

    spot_turning: bool = False
    speed_sp_mps: float = 0.0


@dataclass(frozen=True, slots=True)
class DriveCommand:
    """Body command for the wheels (m/s forward, rad/s counter-clockwise) and the heading
    being steered to (rad, ENU) for ATTITUDE_TARGET."""

    v_mps: float
    yaw_rate_radps: float
    yaw_sp_rad: float


def _wrap_pi(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


def velocity_control(state: DriveState, sp: RoverVelocity | None, yaw_rad: float,
                     store: ParamStore, dt_s: float) -> tuple[DriveState, DriveCommand]:
    """One period of the differential rover's velocity control (PX4 DifferentialVelControl).

    Parameters
    ----------
    state : DriveState
    sp : RoverVelocity or None
        What to drive (``None``: disarmed, wheels stop, memory reset).
    yaw_rad : float
        Current heading (ENU).
    store : ParamStore
        RO_* and RD_TRANS_* parameters.
    dt_s : float
        Control period (s).
    """
    if sp is None:
        return DriveState(), DriveCommand(0.0, 0.0, yaw_rad)
    vx, vy = sp.v_mps
    speed = math.hypot(vx, vy)
    if speed < _STOPPED_MPS:
        # PX4 would steer to atan2(0, 0) = north; standing still keeps the heading instead.
        bearing, error = yaw_rad, 0.0
    else:
        bearing = math.atan2(vy, vx)
        error = _wrap_pi(bearing - yaw_rad)
    spot = state.spot_turning
    if not spot and abs(error) > float(store["RD_TRANS_DRV_TRN"]):
        spot = True
    elif spot and abs(error) < float(store["RD_TRANS_TRN_DRV"]):
        spot = False
    target = 0.0 if spot else min(speed, float(store["RO_SPEED_LIM"]))
    up, down = float(store["RO_ACCEL_LIM"]), float(store["RO_DECEL_LIM"])
    prev = state.speed_sp_mps
    if target > prev and up > 0.0:
        target = min(target, prev + up * dt_s)
    elif target < prev and down > 0.0:
        target = max(target, prev - down * dt_s)
    rate_lim = math.radians(float(store["RO_YAW_RATE_LIM"]))
    yaw_rate = min(max(float(store["RO_YAW_P"]) * error, -rate_lim), rate_lim)
    return DriveState(spot, target), DriveCommand(target, yaw_rate, bearing)
