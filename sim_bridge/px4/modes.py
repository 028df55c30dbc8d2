"""PX4 flight modes and the commander state machine of the sim_bridge vehicle (pure).

This is the part of PX4's ``commander`` that a MAVLink client can observe: arming, mode
changes, the offboard-loss / data-link-loss / geofence failsafes and the auto-disarm
timers. It is a pure, time-explicit function::

    transition(state, event, t, config) -> Transition(state, result, texts)

so every failsafe is tested on a simulated clock; the socket shell in
``sim_bridge/vehicle.py`` only feeds it events and sends what it returns.

Mode encoding (PX4 ``px4_custom_mode.h``): ``custom_mode = (main << 16) | (sub << 24)``
with main modes MANUAL 1, ALTCTL 2, POSCTL 3, AUTO 4, ACRO 5, OFFBOARD 6, STABILIZED 7
and AUTO sub-modes READY 1, TAKEOFF 2, LOITER 3, MISSION 4, RTL 5, LAND 6.

Positions handed in by :class:`Tick` are ENU metres relative to the vehicle's home (its
local origin); "up" is ``p[2]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from enum import Enum, IntEnum

__all__ = [
    "MavResult",
    "Severity",
    "FlightMode",
    "FLYABLE_MODES",
    "StatusText",
    "CommanderConfig",
    "CommanderState",
    "ArmCommand",
    "ModeCommand",
    "TakeoffCommand",
    "LandCommand",
    "ReturnCommand",
    "SetpointArrived",
    "GcsHeartbeat",
    "Tick",
    "Event",
    "Transition",
    "initial_state",
    "transition",
    "offboard_loss_mode",
]

_TAKEOFF_DONE_TOL_M = 0.15  # PX4 navigator calls takeoff done within its acceptance radius
_RTL_ARRIVED_TOL_M = 0.5  # horizontal distance to home at which RTL starts descending


class MavResult(IntEnum):
    """MAV_RESULT values used in COMMAND_ACK."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4
    IN_PROGRESS = 5


class Severity(IntEnum):
    """MAV_SEVERITY values used in STATUSTEXT."""

    EMERGENCY = 0
    ALERT = 1
    CRITICAL = 2
    ERROR = 3
    WARNING = 4
    NOTICE = 5
    INFO = 6
    DEBUG = 7


class FlightMode(Enum):
    """PX4 flight modes as ``(main_mode, sub_mode)`` pairs (sub 0 for non-AUTO modes)."""

    MANUAL = (1, 0)
    ALTCTL = (2, 0)
    POSCTL = (3, 0)
    READY = (4, 1)
    TAKEOFF = (4, 2)
    HOLD = (4, 3)  # AUTO_LOITER, which QGroundControl and MAVSDK call "Hold"
    MISSION = (4, 4)
    RTL = (4, 5)
    LAND = (4, 6)
    ACRO = (5, 0)
    OFFBOARD = (6, 0)
    STABILIZED = (7, 0)

    @property
    def main(self) -> int:
        return self.value[0]

    @property
    def sub(self) -> int:
        return self.value[1]

    @property
    def custom_mode(self) -> int:
        """The HEARTBEAT ``custom_mode`` word: ``(main << 16) | (sub << 24)``."""
        return (self.main << 16) | (self.sub << 24)

    @classmethod
    def from_main_sub(cls, main: int, sub: int) -> FlightMode | None:
        """Mode for a DO_SET_MODE ``(param2, param3)`` pair; ``None`` if PX4 has no such mode.

        PX4 ignores the sub mode outside AUTO, and AUTO with sub 0 means LOITER there.
        """
        if main != 4:
            sub = 0
        elif sub == 0:
            sub = 3
        for mode in cls:
            if mode.value == (main, sub):
                return mode
        return None

    @classmethod
    def from_custom_mode(cls, custom_mode: int) -> FlightMode | None:
        """Inverse of :attr:`custom_mode` (``None`` for a word no PX4 mode has)."""
        return cls.from_main_sub((custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF)


# Modes this vehicle flies by itself. The manual modes need RC sticks, which a bench vehicle
# has not got, and MISSION needs an uploaded mission: PX4 refuses them in that situation.
FLYABLE_MODES = frozenset(
    {
        FlightMode.POSCTL,
        FlightMode.ALTCTL,
        FlightMode.HOLD,
        FlightMode.TAKEOFF,
        FlightMode.LAND,
        FlightMode.RTL,
        FlightMode.OFFBOARD,
    }
)
_ARMABLE_MODES = frozenset(
    {FlightMode.POSCTL, FlightMode.ALTCTL, FlightMode.HOLD, FlightMode.TAKEOFF, FlightMode.OFFBOARD}
)


@dataclass(frozen=True, slots=True)
class StatusText:
    """One STATUSTEXT to send: MAV_SEVERITY and at most 50 characters of text."""

    severity: Severity
    text: str


@dataclass(frozen=True, slots=True)
class CommanderConfig:
    """The PX4 parameters the commander reads (names as in PX4), in SI units.

    Attributes
    ----------
    offboard_loss_timeout_s : float
        COM_OF_LOSS_T: setpoints older than this mean "offboard lost" (s, > 0).
    offboard_loss_action : int
        COM_OBL_RC_ACT: 0 position, 1 altitude, 2 manual, 3 return, 4 land, 5 hold,
        6 terminate, 7 disarm.
    datalink_loss_timeout_s : float
        COM_DL_LOSS_T (s): GCS heartbeats older than this mean "data link lost".
    datalink_loss_action : int
        NAV_DLL_ACT: 0 disabled, 1 hold, 2 return, 3 land, 5 terminate, 6 disarm.
    disarm_preflight_s : float
        COM_DISARM_PRFLT: disarm if no takeoff this long after arming (s; <= 0 disables).
    disarm_land_s : float
        COM_DISARM_LAND: disarm this long after landing (s; <= 0 disables).
    geofence_action : int
        GF_ACTION: 0 none, 1 warning, 2 hold, 3 return, 4 terminate, 5 land.
    geofence_max_hor_m, geofence_max_ver_m : float
        GF_MAX_HOR_DIST / GF_MAX_VER_DIST from home (m; 0 disables that limit).
    geofence_box_m : ((x, y, z), (x, y, z)) or None
        An inclusion fence: the box (ENU relative to home, as :class:`Tick` positions) the
        vehicle must stay in, the scenario's flight volume on the bench (PX4 takes it as an
        uploaded inclusion polygon with its altitude range; the same GF_ACTION applies).
        ``None``: none.
    """

    offboard_loss_timeout_s: float = 1.0
    offboard_loss_action: int = 0
    datalink_loss_timeout_s: float = 10.0
    datalink_loss_action: int = 0
    disarm_preflight_s: float = 10.0
    disarm_land_s: float = 2.0
    geofence_action: int = 2
    geofence_max_hor_m: float = 0.0
    geofence_max_ver_m: float = 0.0
    geofence_box_m: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.offboard_loss_timeout_s) and self.offboard_loss_timeout_s > 0):
            raise ValueError(
                f"offboard_loss_timeout_s (COM_OF_LOSS_T) must be > 0 s, got "
                f"{self.offboard_loss_timeout_s}"
            )
        if not 0 <= self.offboard_loss_action <= 7:
            raise ValueError(
                f"offboard_loss_action (COM_OBL_RC_ACT) must be in 0..7, got "
                f"{self.offboard_loss_action}"
            )
        if self.datalink_loss_action not in (0, 1, 2, 3, 5, 6):
            raise ValueError(
                "datalink_loss_action (NAV_DLL_ACT) must be one of 0, 1, 2, 3, 5, 6, got "
                f"{self.datalink_loss_action}"
            )
        if not 0 <= self.geofence_action <= 5:
            raise ValueError(
                f"geofence_action (GF_ACTION) must be in 0..5, got {self.geofence_action}"
            )
        for name in ("geofence_max_hor_m", "geofence_max_ver_m"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0 (0 disables), got {getattr(self, name)}")
        if self.geofence_box_m is not None:
            lo, hi = self.geofence_box_m
            if len(lo) != 3 or len(hi) != 3 or not all(a < b for a, b in zip(lo, hi, strict=True)):
                raise ValueError(f"geofence_box_m needs min < max on 3 axes, got "
                                 f"{self.geofence_box_m}")

    def outside_fence(self, p_m: tuple[float, float, float]) -> bool:
        """``p_m`` (ENU from home) is beyond the circle, the height or the box fence."""
        x, y, z = p_m
        if self.geofence_max_hor_m > 0 and math.hypot(x, y) > self.geofence_max_hor_m:
            return True
        if self.geofence_max_ver_m > 0 and z > self.geofence_max_ver_m:
            return True
        box = self.geofence_box_m
        return box is not None and not all(
            lo <= q <= hi for lo, hi, q in zip(*box, p_m, strict=True))


@dataclass(frozen=True, slots=True)
class AutopilotState:
    """What every autopilot personality's arming, land detector and failsafes remember,
    in one immutable value (the shared SYS_STATUS and telemetry builders read it).

    Times are seconds on the vehicle's clock; ``-inf`` means "never".

    Attributes
    ----------
    armed : bool
    t_armed_s : float
        When the vehicle was armed (``nan`` while disarmed).
    t_setpoint_s : float
        Arrival of the last offboard setpoint (proof of life, any mode).
    t_gcs_heartbeat_s : float
        Arrival of the last ground-station HEARTBEAT.
    airborne_since_arming : bool
        The land detector saw the vehicle in the air since it was armed.
    landed : bool
        The land detector's last answer.
    t_landed_s : float
        Since when the vehicle has been landed while armed and after flying (``nan`` otherwise).
    healthy : bool
        Pre-arm checks pass (estimate valid, not crashed).
    failsafe : str
        Name of the active failsafe ("" none); cleared by a mode a user selects.
    geofence_breached : bool
        Latched, so the geofence failsafe fires once per occurrence.
    terminated : bool
        Flight termination: rotors off until restart, arming refused.
    nav_target_m : tuple of float or None
        ENU target of the position-holding modes, latched at the first tick after the mode
        was entered.
    rtl_descending : bool
        RTL reached home horizontally and is landing.
    """

    armed: bool = False
    t_armed_s: float = math.nan
    t_setpoint_s: float = -math.inf
    t_gcs_heartbeat_s: float = -math.inf
    airborne_since_arming: bool = False
    landed: bool = True
    t_landed_s: float = math.nan
    healthy: bool = True
    failsafe: str = ""
    geofence_breached: bool = False
    terminated: bool = False
    nav_target_m: tuple[float, float, float] | None = None
    rtl_descending: bool = False


@dataclass(frozen=True, slots=True)
class CommanderState(AutopilotState):
    """What PX4's commander and navigator remember (:class:`AutopilotState` and these).

    Attributes
    ----------
    mode : FlightMode
    datalink_lost, position_lost : bool
        Latched, so the data-link and position-loss failsafes fire once per occurrence.
    takeoff_alt_m : float
        TAKEOFF target height above home (m).
    """

    mode: FlightMode = FlightMode.HOLD
    datalink_lost: bool = False
    position_lost: bool = False
    takeoff_alt_m: float = 2.5

    def offboard_signal_fresh(self, t: float, config: CommanderConfig) -> bool:
        """Setpoints younger than COM_OF_LOSS_T at time ``t`` (s)?"""
        return t - self.t_setpoint_s <= config.offboard_loss_timeout_s


def initial_state() -> CommanderState:
    """A vehicle just powered on: disarmed, landed, in HOLD (PX4's default without RC)."""
    return CommanderState()


# --- events -------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class ArmCommand:
    """MAV_CMD_COMPONENT_ARM_DISARM: ``arm`` (param1 == 1), ``force`` (param2 == 21196)."""

    arm: bool
    force: bool = False


@dataclass(frozen=True, slots=True)
class ModeCommand:
    """MAV_CMD_DO_SET_MODE with a decoded PX4 mode."""

    mode: FlightMode


@dataclass(frozen=True, slots=True)
class TakeoffCommand:
    """MAV_CMD_NAV_TAKEOFF, the altitude already made relative to home (m, > 0)."""

    alt_m: float


@dataclass(frozen=True, slots=True)
class LandCommand:
    """MAV_CMD_NAV_LAND."""


@dataclass(frozen=True, slots=True)
class ReturnCommand:
    """MAV_CMD_NAV_RETURN_TO_LAUNCH."""


@dataclass(frozen=True, slots=True)
class SetpointArrived:
    """A SET_ATTITUDE_TARGET / SET_POSITION_TARGET_* / rotor command arrived (proof of life)."""


@dataclass(frozen=True, slots=True)
class GcsHeartbeat:
    """A HEARTBEAT from a ground station (MAV_TYPE_GCS): proof the data link is alive."""


@dataclass(frozen=True, slots=True)
class Tick:
    """One control period: what the land detector and estimator say now.

    Attributes
    ----------
    p_m : tuple of float
        Position ENU relative to home (m).
    landed : bool
        Land detector output (on the ground, not moving).
    healthy : bool
        Pre-arm checks pass (estimate valid, vehicle not crashed).
    position_valid : bool
        The local position estimate is valid (False: external vision lost for
        EKF2_NOAID_TOUT, ``sim_bridge.px4.vision``).
    """

    p_m: tuple[float, float, float]
    landed: bool
    healthy: bool = True
    position_valid: bool = True


Event = (
    ArmCommand
    | ModeCommand
    | TakeoffCommand
    | LandCommand
    | ReturnCommand
    | SetpointArrived
    | GcsHeartbeat
    | Tick
)


@dataclass(frozen=True, slots=True)
class Transition:
    """Result of :func:`transition`: the new state, the COMMAND_ACK result for a command
    event (``None`` for the others) and the STATUSTEXTs to send, in order."""

    state: CommanderState
    result: MavResult | None = None
    texts: tuple[StatusText, ...] = ()


# --- the state machine --------------------------------------------------------------------
def _info(text: str) -> StatusText:
    return StatusText(Severity.INFO, text)


def _warn(text: str) -> StatusText:
    return StatusText(Severity.WARNING, text)


def _crit(text: str) -> StatusText:
    return StatusText(Severity.CRITICAL, text)


def _enter_mode(s: CommanderState, mode: FlightMode, failsafe: str = "") -> CommanderState:
    return replace(s, mode=mode, nav_target_m=None, rtl_descending=False, failsafe=failsafe)


def _disarm(s: CommanderState) -> CommanderState:
    return replace(s, armed=False, t_armed_s=math.nan, t_landed_s=math.nan,
                   airborne_since_arming=False)


# COM_OBL_RC_ACT -> mode. Without RC sticks PX4 degrades "position"/"manual" to what holds
# the vehicle still; here POSCTL holds position by itself and "manual" becomes HOLD.
_OFFBOARD_LOSS_MODE = {
    0: FlightMode.POSCTL,
    1: FlightMode.ALTCTL,
    2: FlightMode.HOLD,
    3: FlightMode.RTL,
    4: FlightMode.LAND,
    5: FlightMode.HOLD,
}
_DATALINK_LOSS_MODE = {1: FlightMode.HOLD, 2: FlightMode.RTL, 3: FlightMode.LAND}
_GEOFENCE_MODE = {2: FlightMode.HOLD, 3: FlightMode.RTL, 5: FlightMode.LAND}


def offboard_loss_mode(action: int) -> FlightMode | None:
    """Mode COM_OBL_RC_ACT ``action`` switches to (``None``: terminate 6 / disarm 7)."""
    return _OFFBOARD_LOSS_MODE.get(action)


def _failsafe(
    s: CommanderState, mode: FlightMode | None, terminate: bool, name: str, reason: str
) -> tuple[CommanderState, tuple[StatusText, ...]]:
    """Apply a failsafe action: switch to ``mode``, or terminate, or (both None/False) disarm."""
    # After a disarm the mode goes to HOLD so that a stale OFFBOARD does not fire again.
    if terminate:
        s = _enter_mode(_disarm(s), FlightMode.HOLD, failsafe=name)
        return replace(s, terminated=True), (_crit(f"{reason}: flight termination"),)
    if mode is None:
        s = _enter_mode(_disarm(s), FlightMode.HOLD, failsafe=name)
        return s, (_crit(f"{reason}: disarming"),)
    return _enter_mode(s, mode, failsafe=name), (_crit(f"{reason}: switching to {mode.name}"),)


def _arm(s: CommanderState, ev: ArmCommand, t: float, config: CommanderConfig) -> Transition:
    if ev.arm:
        if s.armed:
            return Transition(s, MavResult.ACCEPTED)  # idempotent: a retried arm is no news
        if s.terminated:
            return Transition(s, MavResult.DENIED, (_crit("Arming denied: flight terminated"),))
        if not ev.force:
            if not s.healthy:
                return Transition(
                    s, MavResult.TEMPORARILY_REJECTED, (_crit("Arming denied: pre-arm checks"),)
                )
            if s.mode not in _ARMABLE_MODES:
                return Transition(
                    s,
                    MavResult.TEMPORARILY_REJECTED,
                    (_crit(f"Arming denied: not in {s.mode.name}"),),
                )
            if s.mode is FlightMode.OFFBOARD and not s.offboard_signal_fresh(t, config):
                return Transition(
                    s,
                    MavResult.TEMPORARILY_REJECTED,
                    (_crit("Arming denied: no offboard signal"),),
                )
        s = replace(s, armed=True, t_armed_s=t, airborne_since_arming=not s.landed,
                    t_landed_s=math.nan, failsafe="")
        return Transition(s, MavResult.ACCEPTED, (_info("Armed by external command"),))
    if not s.armed:
        return Transition(s, MavResult.ACCEPTED)
    if not s.landed and not ev.force:
        return Transition(
            s, MavResult.TEMPORARILY_REJECTED, (_crit("Disarming denied: not landed"),)
        )
    return Transition(_disarm(s), MavResult.ACCEPTED, (_info("Disarmed by external command"),))


def _set_mode(s: CommanderState, mode: FlightMode, t: float, config: CommanderConfig
              ) -> Transition:
    if mode not in FLYABLE_MODES:
        reason = "no manual control" if mode is not FlightMode.MISSION else "no mission"
        return Transition(
            s, MavResult.DENIED, (_crit(f"Switching to {mode.name} denied: {reason}"),)
        )
    if mode is FlightMode.OFFBOARD and not s.offboard_signal_fresh(t, config):
        return Transition(
            s, MavResult.TEMPORARILY_REJECTED, (_crit("Switching to OFFBOARD denied: no signal"),)
        )
    if mode is s.mode and not s.failsafe:
        return Transition(s, MavResult.ACCEPTED)  # idempotent: keep the latched target
    return Transition(_enter_mode(s, mode), MavResult.ACCEPTED, (_info(f"Mode: {mode.name}"),))


def _tick(s: CommanderState, ev: Tick, t: float, config: CommanderConfig) -> Transition:
    texts: list[StatusText] = []
    x, y, z = ev.p_m
    # Ticks run at 250 Hz and mostly change nothing: replace() only what differs.
    if s.healthy != ev.healthy or s.landed != ev.landed:
        s = replace(s, healthy=ev.healthy, landed=ev.landed)

    # Land detector bookkeeping.
    if s.armed:
        if not ev.landed:
            if not s.airborne_since_arming or not math.isnan(s.t_landed_s):
                s = replace(s, airborne_since_arming=True, t_landed_s=math.nan)
        elif s.airborne_since_arming and math.isnan(s.t_landed_s):
            s = replace(s, t_landed_s=t)
            texts.append(_info("Landing detected"))

    # Latch the target of a position-holding mode once, at its first tick.
    if s.nav_target_m is None:
        if s.mode is FlightMode.TAKEOFF:
            s = replace(s, nav_target_m=(x, y, s.takeoff_alt_m))
        elif s.mode is not FlightMode.OFFBOARD:
            s = replace(s, nav_target_m=(x, y, z))

    # Navigator progress.
    if s.armed and s.mode is FlightMode.TAKEOFF and s.nav_target_m is not None:
        if z >= s.nav_target_m[2] - _TAKEOFF_DONE_TOL_M:
            # Hold at the takeoff altitude, not wherever the acceptance radius was crossed.
            s = replace(_enter_mode(s, FlightMode.HOLD), nav_target_m=s.nav_target_m)
            texts.append(_info("Takeoff complete: HOLD"))
    if s.mode is FlightMode.RTL and not s.rtl_descending and math.hypot(x, y) < _RTL_ARRIVED_TOL_M:
        s = replace(s, rtl_descending=True)
        texts.append(_info("RTL: landing at home"))

    # Failsafes, most severe reason first; each switches at most once per occurrence.
    if s.mode is FlightMode.OFFBOARD and not s.offboard_signal_fresh(t, config):
        action = config.offboard_loss_action
        if s.armed:
            s, more = _failsafe(
                s, offboard_loss_mode(action), action == 6, "offboard_loss", "Offboard lost"
            )
        else:
            s, more = _enter_mode(s, FlightMode.HOLD, "offboard_loss"), (
                _warn("Offboard lost: switching to HOLD"),
            )
        texts.extend(more)

    s = _position_loss(s, ev, texts)

    gcs_lost = t - s.t_gcs_heartbeat_s > config.datalink_loss_timeout_s
    if s.datalink_lost and not gcs_lost:
        s = replace(s, datalink_lost=False)
        texts.append(_info("Data link regained"))
    elif (
        not s.datalink_lost
        and gcs_lost
        and math.isfinite(s.t_gcs_heartbeat_s)
        and config.datalink_loss_action != 0
        and s.armed
    ):
        act = config.datalink_loss_action
        s, more = _failsafe(
            replace(s, datalink_lost=True),
            _DATALINK_LOSS_MODE.get(act),
            act == 5,
            "datalink_loss",
            "Data link lost",
        )
        texts.extend(more)

    outside = config.outside_fence((x, y, z))
    if s.geofence_breached and not outside:
        s = replace(s, geofence_breached=False)
    elif outside and not s.geofence_breached and s.armed and config.geofence_action != 0:
        s = replace(s, geofence_breached=True)
        act = config.geofence_action
        if act == 1:
            texts.append(_warn("Geofence breached"))
        else:
            s, more = _failsafe(
                s, _GEOFENCE_MODE.get(act), act == 4, "geofence", "Geofence breached"
            )
            texts.extend(more)

    # Auto-disarm timers.
    if s.armed:
        if (
            not s.airborne_since_arming
            and config.disarm_preflight_s > 0
            and t - s.t_armed_s >= config.disarm_preflight_s
        ):
            s = _disarm(s)
            texts.append(_info("Disarmed: no takeoff after arming"))
        elif (
            not math.isnan(s.t_landed_s)
            and config.disarm_land_s > 0
            and t - s.t_landed_s >= config.disarm_land_s
        ):
            s = _disarm(s)
            texts.append(_info("Disarmed after landing"))
    return Transition(s, None, tuple(texts))


def _position_loss(s: CommanderState, ev: Tick, texts: list[StatusText]) -> CommanderState:
    """PX4's mode fallback when the local position becomes invalid in flight: every mode
    this vehicle flies needs it, so ``checkModeFallback`` asks for RTL, which needs it too,
    and the failsafe degrades to Land and then to Descend (land on the IMU alone). Descend
    reports the AUTO/LAND custom mode; here it is LAND flown on the dead-reckoned estimate."""
    if s.position_lost and ev.position_valid:
        texts.append(_info("Local position regained"))
        return replace(s, position_lost=False)
    if not ev.position_valid and not s.position_lost and s.armed and not s.landed:
        s, more = _failsafe(replace(s, position_lost=True), FlightMode.LAND, False,
                            "position_loss", "Local position lost (vision)")
        texts.extend(more)
    return s


def transition(
    state: CommanderState, event: Event, t: float, config: CommanderConfig
) -> Transition:
    """Advance the commander by one event at time ``t``.

    Parameters
    ----------
    state : CommanderState
        Current state (not modified).
    event : Event
        A command (gets a :class:`MavResult`), a proof-of-life event, or a :class:`Tick`
        (failsafe evaluation, once per control period).
    t : float
        Vehicle time (s), non-decreasing across calls.
    config : CommanderConfig
        Parameter values in force.

    Returns
    -------
    Transition
        New state, ACK result (commands only) and STATUSTEXTs, one per transition.
    """
    if isinstance(event, Tick):
        return _tick(state, event, t, config)
    if isinstance(event, SetpointArrived):
        return Transition(replace(state, t_setpoint_s=t))
    if isinstance(event, GcsHeartbeat):
        return Transition(replace(state, t_gcs_heartbeat_s=t))
    if isinstance(event, ArmCommand):
        return _arm(state, event, t, config)
    if isinstance(event, ModeCommand):
        return _set_mode(state, event.mode, t, config)
    if isinstance(event, TakeoffCommand):
        if not (math.isfinite(event.alt_m) and event.alt_m > 0):
            return Transition(
                state, MavResult.DENIED, (_crit(f"Takeoff denied: altitude {event.alt_m:.3g} m"),)
            )
        if state.mode is FlightMode.TAKEOFF and state.takeoff_alt_m == event.alt_m:
            return Transition(state, MavResult.ACCEPTED)
        s = replace(_enter_mode(state, FlightMode.TAKEOFF), takeoff_alt_m=float(event.alt_m))
        return Transition(s, MavResult.ACCEPTED, (_info(f"Mode: TAKEOFF to {event.alt_m:.1f} m"),))
    if isinstance(event, LandCommand):
        return _set_mode(state, FlightMode.LAND, t, config)
    if isinstance(event, ReturnCommand):
        return _set_mode(state, FlightMode.RTL, t, config)
    raise TypeError(f"unknown commander event {event!r}")
