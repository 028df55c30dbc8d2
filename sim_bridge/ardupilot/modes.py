"""ArduCopter flight modes and the arming/failsafe state machine of the sim_bridge vehicle (pure).

The part of ArduCopter a MAVLink client observes: mode numbers (HEARTBEAT ``custom_mode``
is the mode number itself, DO_SET_MODE takes it in param2), arming, NAV_TAKEOFF in GUIDED,
LAND and RTL, the GCS failsafe keyed on SYSID_MYGCS, and auto-disarm. Like
:func:`sim_bridge.px4.modes.transition` it is ``transition(state, event, t, config) ->
Transition`` with explicit time, and it takes the same autopilot-neutral events
(:mod:`sim_bridge.px4.modes`: arm, take-off, land, return, setpoint, tick) plus its own
:class:`CopterModeCommand` and :class:`MyGcsHeartbeat`.

ArduCopter facts used (4.5): GUIDED and GUIDED_NOGPS take SET_ATTITUDE_TARGET; take-off is
MAV_CMD_NAV_TAKEOFF in GUIDED only, armed and landed (param7 = metres above home), and the
vehicle stays in GUIDED at that height; LAND disarms once the land detector has seen the
vehicle down (LAND_DETECTOR_TRIGGER_SEC = 1 s); elsewhere DISARM_DELAY disarms a vehicle
that sits landed while armed; the GCS failsafe fires when FS_GCS_ENABLE != 0, a HEARTBEAT
from SYSID_MYGCS has been seen, none came for FS_GCS_TIMEOUT, and the vehicle is armed: a
landed vehicle is disarmed, a flying one goes to RTL or LAND as FS_GCS_ENABLE says.
Modes that need RC sticks (STABILIZE, ALT_HOLD, ACRO ...) are selectable but not armable:
the bench vehicle has no RC. Positions are ENU metres relative to home.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from enum import IntEnum

from sim_bridge.px4.modes import (
    ArmCommand,
    AutopilotState,
    LandCommand,
    MavResult,
    ReturnCommand,
    SetpointArrived,
    Severity,
    StatusText,
    TakeoffCommand,
    Tick,
    Transition,
)

__all__ = [
    "CopterMode",
    "FLYING_MODES",
    "ARMABLE_MODES",
    "FORCE_ARM_MAGICS",
    "CopterConfig",
    "CopterState",
    "CopterModeCommand",
    "MyGcsHeartbeat",
    "initial_copter_state",
    "copter_transition",
]

LAND_DETECTOR_TRIGGER_S = 1.0  # ArduCopter's land detector: landed this long = land complete
_TAKEOFF_DONE_TOL_M = 0.1  # take-off is done within 10 cm of its height (WP radius scale)
_RTL_ARRIVED_TOL_M = 0.5
FORCE_ARM_MAGICS = frozenset({2989, 21196})  # ArduPilot's force-arm param2 values


class CopterMode(IntEnum):
    """ArduCopter mode numbers (``Copter::Mode::Number``), the HEARTBEAT ``custom_mode``."""

    STABILIZE = 0
    ACRO = 1
    ALT_HOLD = 2
    AUTO = 3
    GUIDED = 4
    LOITER = 5
    RTL = 6
    CIRCLE = 7
    LAND = 9
    DRIFT = 11
    SPORT = 13
    FLIP = 14
    AUTOTUNE = 15
    POSHOLD = 16
    BRAKE = 17
    THROW = 18
    AVOID_ADSB = 19
    GUIDED_NOGPS = 20
    SMART_RTL = 21
    FLOWHOLD = 22
    FOLLOW = 23
    ZIGZAG = 24
    SYSTEMID = 25
    AUTOROTATE = 26
    AUTO_RTL = 27
    TURTLE = 28

    @property
    def custom_mode(self) -> int:
        return int(self)


# What this vehicle flies by itself; the others need sticks, a mission or sensors it lacks.
FLYING_MODES = frozenset({CopterMode.GUIDED, CopterMode.GUIDED_NOGPS, CopterMode.LOITER,
                          CopterMode.BRAKE, CopterMode.LAND, CopterMode.RTL})
ARMABLE_MODES = frozenset({CopterMode.GUIDED, CopterMode.GUIDED_NOGPS, CopterMode.LOITER})
_NEEDS_RC = frozenset({CopterMode.STABILIZE, CopterMode.ACRO, CopterMode.ALT_HOLD,
                       CopterMode.SPORT, CopterMode.DRIFT, CopterMode.FLIP, CopterMode.POSHOLD,
                       CopterMode.AUTOTUNE})
_FS_GCS_LAND = frozenset({4, 5, 7})  # SmartRTL-or-LAND, LAND, BRAKE-or-LAND: no SmartRTL here


@dataclass(frozen=True, slots=True)
class CopterConfig:
    """The ArduCopter parameters the state machine reads, in SI units.

    Attributes
    ----------
    my_gcs_sysid : int
        SYSID_MYGCS.
    gcs_failsafe : int
        FS_GCS_ENABLE (0 off).
    gcs_timeout_s : float
        FS_GCS_TIMEOUT (s).
    disarm_delay_s : float
        DISARM_DELAY (s, 0 off).
    rtl_alt_m : float
        RTL_ALT (m above home).
    """

    my_gcs_sysid: int = 255
    gcs_failsafe: int = 0
    gcs_timeout_s: float = 5.0
    disarm_delay_s: float = 10.0
    rtl_alt_m: float = 15.0

    def __post_init__(self) -> None:
        if not 0 <= self.gcs_failsafe <= 7:
            raise ValueError(f"gcs_failsafe (FS_GCS_ENABLE) must be in 0..7, "
                             f"got {self.gcs_failsafe}")
        if not (math.isfinite(self.gcs_timeout_s) and self.gcs_timeout_s > 0):
            raise ValueError(f"gcs_timeout_s (FS_GCS_TIMEOUT) must be > 0, "
                             f"got {self.gcs_timeout_s}")


@dataclass(frozen=True, slots=True)
class CopterState(AutopilotState):
    """What ArduCopter's mode logic remembers besides :class:`AutopilotState`.

    ``terminated`` and ``geofence_breached`` stay False (no termination, no fence here).
    ``takeoff_alt_m`` is the GUIDED take-off height while one is under way (``nan``
    otherwise); ``nav_target_m`` the ENU hold target of GUIDED/LOITER/BRAKE/LAND/RTL.
    """

    mode: CopterMode = CopterMode.STABILIZE
    gcs_lost: bool = False
    takeoff_alt_m: float = math.nan


def initial_copter_state() -> CopterState:
    """Power-on: disarmed, landed, in STABILIZE (ArduCopter's boot mode)."""
    return CopterState()


@dataclass(frozen=True, slots=True)
class CopterModeCommand:
    """MAV_CMD_DO_SET_MODE / SET_MODE with an ArduCopter mode number."""

    number: int


@dataclass(frozen=True, slots=True)
class MyGcsHeartbeat:
    """A HEARTBEAT from system SYSID_MYGCS (the vehicle filters the sysid)."""


def _text(severity: Severity, text: str) -> tuple[StatusText, ...]:
    return (StatusText(severity, text),)


def _enter(s: CopterState, mode: CopterMode, failsafe: str = "") -> CopterState:
    return replace(s, mode=mode, nav_target_m=None, takeoff_alt_m=math.nan,
                   rtl_descending=False, failsafe=failsafe)


def _disarm(s: CopterState) -> CopterState:
    return replace(s, armed=False, t_armed_s=math.nan, t_landed_s=math.nan,
                   airborne_since_arming=False, takeoff_alt_m=math.nan)


def _arm(s: CopterState, ev: ArmCommand, t: float) -> Transition:
    if ev.arm:
        if s.armed:
            return Transition(s, MavResult.ACCEPTED)
        if not ev.force:
            if not s.healthy:
                return Transition(s, MavResult.FAILED, _text(Severity.CRITICAL,
                                                             "PreArm: vehicle not healthy"))
            if s.mode in _NEEDS_RC:
                return Transition(s, MavResult.FAILED, _text(
                    Severity.CRITICAL, f"Arm: {s.mode.name} needs RC, the bench has none"))
            if s.mode not in ARMABLE_MODES:
                return Transition(s, MavResult.FAILED, _text(Severity.CRITICAL,
                                                             "Arm: Mode not armable"))
        s = replace(s, armed=True, t_armed_s=t, airborne_since_arming=not s.landed,
                    t_landed_s=t if s.landed else math.nan, failsafe="")
        return Transition(s, MavResult.ACCEPTED)
    if not s.armed:
        return Transition(s, MavResult.ACCEPTED)
    if not s.landed and not ev.force:
        return Transition(s, MavResult.FAILED, _text(Severity.CRITICAL,
                                                     "Disarm: not landed (force to disarm)"))
    return Transition(_disarm(s), MavResult.ACCEPTED)


def _set_mode(s: CopterState, number: int) -> Transition:
    try:
        mode = CopterMode(number)
    except ValueError:
        return Transition(s, MavResult.FAILED, _text(Severity.WARNING, f"Unknown mode {number}"))
    if mode not in FLYING_MODES and not (mode in _NEEDS_RC and not s.armed):
        return Transition(s, MavResult.FAILED, _text(
            Severity.WARNING, f"Mode change to {mode.name} failed: not on the bench vehicle"))
    if mode is s.mode and not s.failsafe:
        return Transition(s, MavResult.ACCEPTED)
    return Transition(_enter(s, mode), MavResult.ACCEPTED)


def _takeoff(s: CopterState, alt_m: float) -> Transition:
    if s.mode is not CopterMode.GUIDED or not s.armed or not s.landed:
        return Transition(s, MavResult.FAILED)  # ArduCopter: do_user_takeoff() refused
    if not (math.isfinite(alt_m) and alt_m > 0):
        return Transition(s, MavResult.FAILED)
    return Transition(replace(s, takeoff_alt_m=float(alt_m), nav_target_m=None),
                      MavResult.ACCEPTED)


def _gcs_failsafe(s: CopterState, t: float, config: CopterConfig) -> tuple[CopterState, tuple]:
    lost = t - s.t_gcs_heartbeat_s > config.gcs_timeout_s
    if s.gcs_lost and not lost:
        return replace(s, gcs_lost=False), _text(Severity.WARNING, "GCS Failsafe Cleared")
    if (s.gcs_lost or not lost or config.gcs_failsafe == 0 or not s.armed
            or not math.isfinite(s.t_gcs_heartbeat_s)):
        return s, ()
    s = replace(s, gcs_lost=True)
    if s.landed:
        return _disarm(s), _text(Severity.WARNING, "GCS Failsafe - Disarming")
    mode = CopterMode.LAND if config.gcs_failsafe in _FS_GCS_LAND else CopterMode.RTL
    return _enter(s, mode, "gcs"), _text(Severity.WARNING, f"GCS Failsafe: {mode.name}")


def _tick(s: CopterState, ev: Tick, t: float, config: CopterConfig) -> Transition:
    texts: list[StatusText] = []
    x, y, z = ev.p_m
    if s.healthy != ev.healthy or s.landed != ev.landed:
        s = replace(s, healthy=ev.healthy, landed=ev.landed)
    if s.armed:
        if not ev.landed:
            if not s.airborne_since_arming or not math.isnan(s.t_landed_s):
                s = replace(s, airborne_since_arming=True, t_landed_s=math.nan)
        elif math.isnan(s.t_landed_s):
            s = replace(s, t_landed_s=t)
    if s.nav_target_m is None and s.mode in FLYING_MODES - {CopterMode.GUIDED_NOGPS}:
        z_hold = s.takeoff_alt_m if math.isfinite(s.takeoff_alt_m) else z
        if s.mode is CopterMode.RTL:
            z_hold = max(z, config.rtl_alt_m)
        s = replace(s, nav_target_m=(x, y, z_hold))
    if math.isfinite(s.takeoff_alt_m) and z >= s.takeoff_alt_m - _TAKEOFF_DONE_TOL_M:
        s = replace(s, takeoff_alt_m=math.nan)  # GUIDED keeps holding the latched height
    if (s.mode is CopterMode.RTL and not s.rtl_descending and s.nav_target_m is not None
            and math.hypot(x, y) < _RTL_ARRIVED_TOL_M and z >= s.nav_target_m[2] - 0.2):
        s = replace(s, rtl_descending=True)
    s, more = _gcs_failsafe(s, t, config)
    texts.extend(more)
    if s.armed and not math.isnan(s.t_landed_s):
        landing = s.mode is CopterMode.LAND or (s.mode is CopterMode.RTL and s.rtl_descending)
        down_s = t - s.t_landed_s
        if landing and s.airborne_since_arming and down_s >= LAND_DETECTOR_TRIGGER_S:
            s = _disarm(s)
            texts.extend(_text(Severity.INFO, "Disarming: landed"))
        elif (config.disarm_delay_s > 0 and down_s >= config.disarm_delay_s
              and not math.isfinite(s.takeoff_alt_m)):
            s = _disarm(s)
            texts.extend(_text(Severity.INFO, "Disarming: auto-disarm after DISARM_DELAY"))
    return Transition(s, None, tuple(texts))


CopterEvent = (ArmCommand | CopterModeCommand | TakeoffCommand | LandCommand | ReturnCommand
               | SetpointArrived | MyGcsHeartbeat | Tick)


def copter_transition(state: CopterState, event: CopterEvent, t: float, config: CopterConfig
                      ) -> Transition:
    """Advance the ArduCopter state machine by one event at time ``t`` (s, non-decreasing).

    Commands get a :class:`MavResult` (ArduPilot answers a refused command FAILED, not
    DENIED); ticks run the take-off/RTL progress, the GCS failsafe and the auto-disarm.
    """
    if isinstance(event, Tick):
        return _tick(state, event, t, config)
    if isinstance(event, SetpointArrived):
        return Transition(replace(state, t_setpoint_s=t))
    if isinstance(event, MyGcsHeartbeat):
        return Transition(replace(state, t_gcs_heartbeat_s=t))
    if isinstance(event, ArmCommand):
        return _arm(state, event, t)
    if isinstance(event, CopterModeCommand):
        return _set_mode(state, event.number)
    if isinstance(event, TakeoffCommand):
        return _takeoff(state, event.alt_m)
    if isinstance(event, LandCommand):
        return _set_mode(state, CopterMode.LAND)
    if isinstance(event, ReturnCommand):
        return _set_mode(state, CopterMode.RTL)
    raise TypeError(f"unknown copter event {event!r}")
