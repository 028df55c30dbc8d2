"""ArduCopter GUIDED setpoints and the navigator of the ArduCopter personality (pure).

SET_ATTITUDE_TARGET's ``thrust`` is a climb-rate demand in ArduCopter unless GUID_OPTIONS
bit 3 is set (``GCS_MAVLINK_Copter::handle_set_attitude_target``): 0.5 holds altitude,
1 climbs at WPNAV_SPEED_UP, 0 descends at WPNAV_SPEED_DN, linearly in between.
:func:`climb_rate_from_thrust` is that mapping and :class:`ClimbAttitudeSetpoint` the
setpoint it produces; with bit 3 the setpoint stays a
:class:`sim_bridge.px4.control.AttitudeSetpoint` (thrust is thrust).

Attitude/rate setpoints older than GUID_TIMEOUT are replaced by "level, hold altitude"
(``ModeGuided::angle_control_run``); position setpoints do not time out. The flight
itself reuses the PX4 personality's position cascade (:mod:`sim_bridge.px4.control`)
with the PSC_* gains.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from sim_bridge.ardupilot.modes import CopterMode, CopterState
from sim_bridge.px4.control import AttitudeSetpoint, PositionSetpoint, Setpoint
from sim_bridge.px4.params import ParamStore

__all__ = ["ClimbAttitudeSetpoint", "climb_rate_from_thrust", "copter_setpoint"]

_NAN = math.nan
_GUIDED_MODES = frozenset({CopterMode.GUIDED, CopterMode.GUIDED_NOGPS})


@dataclass(frozen=True, slots=True)
class ClimbAttitudeSetpoint:
    """Attitude (or body rates, ``q_wxyz`` None) with a climb rate instead of a thrust (ENU/FLU).

    ``yaw_hold`` marks the timed-out stand-in: level, keep the current heading.
    """

    q_wxyz: tuple[float, float, float, float] | None
    body_rates_radps: tuple[float, float, float]
    climb_rate_mps: float
    yaw_hold: bool = False


def climb_rate_from_thrust(thrust: float | None, speed_up_cmps: float, speed_dn_cmps: float
                           ) -> float:
    """ArduCopter's thrust -> climb rate (m/s): thrust clipped to 0..1, 0.5 = hold."""
    if thrust is None or not math.isfinite(thrust):
        return 0.0
    x = min(max(thrust, 0.0), 1.0)
    if x >= 0.5:
        return (x - 0.5) * 2.0 * speed_up_cmps / 100.0
    return (x - 0.5) * 2.0 * speed_dn_cmps / 100.0


_LEVEL_HOLD = ClimbAttitudeSetpoint(None, (0.0, 0.0, 0.0), 0.0, yaw_hold=True)


def copter_setpoint(state: CopterState, guided: Setpoint | ClimbAttitudeSetpoint | None,
                    t: float, store: ParamStore
                    ) -> Setpoint | ClimbAttitudeSetpoint | None:
    """What the vehicle flies now; ``None``: rotors stopped (disarmed) or idle on the ground.

    Parameters
    ----------
    state : CopterState
    guided : setpoint or None
        Last GUIDED setpoint received since the mode was entered.
    t : float
        Vehicle time (s), for GUID_TIMEOUT.
    store : ParamStore
        LAND_SPEED, GUID_TIMEOUT.
    """
    if not state.armed:
        return None
    mode = state.mode
    on_ground = state.landed and not state.airborne_since_arming
    if mode in _GUIDED_MODES and isinstance(guided, (AttitudeSetpoint, ClimbAttitudeSetpoint)):
        if t - state.t_setpoint_s > float(store["GUID_TIMEOUT"]):
            guided = _LEVEL_HOLD
        lifting = (guided.climb_rate_mps > 0 if isinstance(guided, ClimbAttitudeSetpoint)
                   else (guided.thrust_norm or 0.0) > float(store["MOT_SPIN_MIN"]))
        return guided if lifting or not on_ground else None
    if mode is CopterMode.GUIDED_NOGPS:
        return None if on_ground else _LEVEL_HOLD
    if mode is CopterMode.GUIDED and isinstance(guided, PositionSetpoint):
        return guided
    target = state.nav_target_m
    if target is None:
        return PositionSetpoint(v_mps=(0.0, 0.0, 0.0))
    landing = mode is CopterMode.LAND or (mode is CopterMode.RTL and state.rtl_descending)
    if landing:
        if state.landed:
            return None
        xy = (0.0, 0.0) if mode is CopterMode.RTL else (target[0], target[1])
        rate = float(store["LAND_SPEED"]) / 100.0
        return PositionSetpoint(p_m=(xy[0], xy[1], _NAN), v_mps=(_NAN, _NAN, -rate))
    if mode is CopterMode.RTL:
        return PositionSetpoint(p_m=(0.0, 0.0, target[2]))
    if on_ground and not math.isfinite(state.takeoff_alt_m):
        return None  # armed on the ground, waiting for NAV_TAKEOFF: motors at idle
    return PositionSetpoint(p_m=target)
