"""Supervisor of the companion's hold on a PX4 or ArduCopter autopilot: a pure, time-explicit
state machine.

:func:`supervise` takes the vehicle from "nothing heard" through arming, setpoint
pre-streaming and the OFFBOARD request to OFFBOARD, and detects the failsafes: autopilot
heartbeat lost, OFFBOARD taken away by someone else (it never grabs control back), a
rejected or unanswered mode change.  It reads no clock and no socket: telemetry comes in
already parsed (:mod:`onboard.autopilot.translate`), commands go out as
:class:`~onboard.autopilot.translate.CommandRequest` for the link shell
(:class:`onboard.autopilot.link.AutopilotLink`) to send.

PX4 facts (``design/mavlink-vehicle.md``): OFFBOARD is accepted only after setpoints have
been arriving; clients declare a link lost after ~3 s without heartbeat.

ArduCopter (``SupervisorConfig.firmware = "ardupilot"``, :mod:`onboard.autopilot.ardupilot`):
"OFFBOARD" is GUIDED_NOGPS and "AUTO.LAND" is LAND. Two phases come before arming, because
ArduCopter arms in GUIDED_NOGPS but not in its boot mode STABILIZE without RC, and because
its thrust convention is a parameter: CONFIGURE sets GUID_OPTIONS = 8 and waits for the
PARAM_VALUE that confirms it, SELECT_MODE selects GUIDED_NOGPS and waits for the heartbeat.
A heartbeat from the other firmware than the configured one fails the start.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

from pymavlink.dialects.v20 import common as mavlink

from onboard.autopilot.ardupilot import COPTER_GUIDED_NOGPS, COPTER_LAND, REQUIRED_COPTER_PARAMS
from onboard.autopilot.translate import (
    PX4_MAIN_AUTO,
    PX4_MAIN_OFFBOARD,
    PX4_SUB_LAND,
    PX4_SUB_LOITER,
    AutopilotHeartbeat,
    CommandAck,
    CommandRequest,
    ParamSetRequest,
    ParamValue,
    Telemetry,
    arm_command,
    copter_mode_command,
    set_mode_command,
)

__all__ = [
    "Phase",
    "TERMINAL_PHASES",
    "SupervisorConfig",
    "LinkEvent",
    "SupervisorState",
    "SupervisorOutput",
    "initial_supervisor_state",
    "supervise",
    "FIRMWARES",
    "control_command",
    "land_command",
]


FIRMWARES = frozenset({"px4", "ardupilot"})
STREAM_RULE_S = 1.0  # PX4 rover: the setpoint stream must run this long before OFFBOARD


def control_command(cfg: SupervisorConfig) -> CommandRequest:
    """The mode our setpoints fly in: PX4 OFFBOARD (rovers too), ArduCopter GUIDED_NOGPS."""
    if cfg.firmware == "ardupilot":
        return copter_mode_command(COPTER_GUIDED_NOGPS)
    return set_mode_command(PX4_MAIN_OFFBOARD)


def land_command(cfg: SupervisorConfig) -> CommandRequest:
    """The autopilot's own landing: PX4 AUTO.LAND, ArduCopter LAND; a PX4 rover, which has
    no LAND, stops in HOLD (AUTO.LOITER)."""
    if cfg.ground:
        return set_mode_command(PX4_MAIN_AUTO, PX4_SUB_LOITER)
    if cfg.firmware == "ardupilot":
        return copter_mode_command(COPTER_LAND)
    return set_mode_command(PX4_MAIN_AUTO, PX4_SUB_LAND)


def _param_request(i: int) -> ParamSetRequest:
    name, value, ptype = REQUIRED_COPTER_PARAMS[i]
    return ParamSetRequest(name, float(value), ptype, f"set {name}={value:g}")


class Phase(enum.Enum):
    WAIT_HEARTBEAT = "wait_heartbeat"
    CONFIGURE = "configure"           # ArduCopter: required parameters set and confirmed
    SELECT_MODE = "select_mode"       # ArduCopter: GUIDED_NOGPS selected before arming
    ARMING = "arming"
    PRESTREAM = "prestream"
    REQUEST_OFFBOARD = "request_offboard"
    OFFBOARD = "offboard"
    LANDING = "landing"
    DONE = "done"
    CONTROL_TAKEN = "control_taken"   # someone else changed the mode / disarmed: hands off
    LINK_LOST = "link_lost"           # autopilot heartbeat lost
    FAILED = "failed"                 # could not arm / could not get OFFBOARD / no autopilot


TERMINAL_PHASES = frozenset({Phase.DONE, Phase.CONTROL_TAKEN, Phase.LINK_LOST, Phase.FAILED})
_STREAMING_PHASES = frozenset({Phase.ARMING, Phase.PRESTREAM, Phase.REQUEST_OFFBOARD,
                               Phase.OFFBOARD, Phase.LANDING})


@dataclass(frozen=True, slots=True)
class SupervisorConfig:
    """Timing of the autopilot supervisor; all durations in seconds.

    ``heartbeat_timeout_s`` 3 s is what MAVSDK and QGC use; ``command_retry_s`` 0.5 s
    and ``command_attempts`` 3 follow the MAVLink command protocol; ``prestream_s``
    must exceed PX4's requirement of setpoints before the OFFBOARD switch (it checks the
    last one is younger than COM_OF_LOSS_T, 2 Hz minimum) and stay well under the 10 s
    auto-disarm (COM_DISARM_PRFLT).
    """

    heartbeat_timeout_s: float = 3.0
    connect_timeout_s: float = 30.0
    command_retry_s: float = 0.5
    command_attempts: int = 3
    arm_timeout_s: float = 10.0
    prestream_s: float = 1.0
    offboard_timeout_s: float = 5.0
    land_timeout_s: float = 5.0
    firmware: str = "px4"  # "px4" | "ardupilot" (ArduCopter)
    ground: bool = False  # a PX4 rover: velocity setpoints, HOLD instead of LAND

    def __post_init__(self) -> None:
        if self.firmware not in FIRMWARES:
            raise ValueError(f"SupervisorConfig.firmware must be one of {sorted(FIRMWARES)}, "
                             f"got {self.firmware!r}")
        if self.ground and self.firmware != "px4":
            raise ValueError("SupervisorConfig.ground: ground robots are driven through a PX4 "
                             f"rover (firmware 'px4'), got firmware {self.firmware!r}")
        if self.ground and not self.prestream_s > STREAM_RULE_S:
            raise ValueError(f"SupervisorConfig.prestream_s must exceed {STREAM_RULE_S:g} s "
                             f"for a rover (PX4 wants setpoints at >= 2 Hz for over 1 s before "
                             f"OFFBOARD), got {self.prestream_s}")
        for name in ("heartbeat_timeout_s", "connect_timeout_s", "command_retry_s",
                     "arm_timeout_s", "prestream_s", "offboard_timeout_s", "land_timeout_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0.0 < value <= 600.0):
                raise ValueError(f"SupervisorConfig.{name} must be in (0, 600] s, got {value}")
        if not 1 <= self.command_attempts <= 20:
            raise ValueError(f"SupervisorConfig.command_attempts must be in 1..20, got "
                             f"{self.command_attempts}")


@dataclass(frozen=True, slots=True)
class _Pending:
    request: CommandRequest
    t_sent: float
    attempts: int


@dataclass(frozen=True, slots=True)
class LinkEvent:
    """Something the runtime logs: ``kind`` is a stable identifier, ``detail`` prose."""

    t: float
    kind: str
    detail: str


@dataclass(frozen=True, slots=True)
class SupervisorState:
    """State of :func:`supervise`: phase, when it was entered [s], last heartbeat, the
    command awaiting its ACK, and why a terminal phase was reached."""

    phase: Phase = Phase.WAIT_HEARTBEAT
    t_phase: float = 0.0
    heartbeat: AutopilotHeartbeat | None = None
    pending: _Pending | None = None
    reason: str = ""

    @property
    def streaming(self) -> bool:
        """Whether setpoints should go out now (before OFFBOARD they are proof of life)."""
        return self.phase in _STREAMING_PHASES

    @property
    def in_control(self) -> bool:
        """Whether our setpoints are what the vehicle flies."""
        return self.phase is Phase.OFFBOARD


@dataclass(frozen=True, slots=True)
class SupervisorOutput:
    commands: tuple[CommandRequest, ...] = ()
    events: tuple[LinkEvent, ...] = ()


def initial_supervisor_state(t: float) -> SupervisorState:
    return SupervisorState(phase=Phase.WAIT_HEARTBEAT, t_phase=t)


def supervise(state: SupervisorState, t: float, telemetry: Sequence[Telemetry],
              stop_requested: bool, cfg: SupervisorConfig) -> tuple[SupervisorState,
                                                                     SupervisorOutput]:
    """Advance the autopilot supervisor to time ``t`` [s].

    Parameters
    ----------
    state : SupervisorState
    t : float
        Now [s], non-decreasing across calls.
    telemetry : sequence of Telemetry
        Everything received from the autopilot since the last call (only heartbeats and
        command ACKs matter here).
    stop_requested : bool
        The runtime wants to end the flight (SIGINT/SIGTERM or mission end): land.
    cfg : SupervisorConfig

    Returns
    -------
    (SupervisorState, SupervisorOutput)
        The new state and the commands to send now plus events to log.
    """
    commands: list[CommandRequest] = []
    events: list[LinkEvent] = []

    def enter(s: SupervisorState, phase: Phase, reason: str = "",
              request: CommandRequest | None = None) -> SupervisorState:
        events.append(LinkEvent(t, f"autopilot.{phase.value}", reason or phase.value))
        pending = None
        if request is not None:
            commands.append(request)
            pending = _Pending(request, t, 1)
        return replace(s, phase=phase, t_phase=t, pending=pending, reason=reason)

    for item in telemetry:
        if isinstance(item, AutopilotHeartbeat):
            prev = state.heartbeat
            if prev is None or prev.custom_mode != item.custom_mode or prev.armed != item.armed:
                armed = "armed" if item.armed else "disarmed"
                events.append(LinkEvent(t, "autopilot.heartbeat", f"mode {item.mode}, {armed}"))
            state = replace(state, heartbeat=item)
            state = _on_heartbeat(state, item, cfg, enter)
        elif isinstance(item, CommandAck) and state.pending is not None \
                and item.command == state.pending.request.command:
            state = _on_ack(state, item, cfg, enter, events)
        elif isinstance(item, ParamValue) and state.phase is Phase.CONFIGURE:
            state = _on_param(state, item, cfg, enter)

    if state.phase in TERMINAL_PHASES:
        return state, SupervisorOutput(tuple(commands), tuple(events))

    hb = state.heartbeat
    if hb is not None and t - hb.t > cfg.heartbeat_timeout_s:
        # Downlink gone: our estimate is blind. Stop streaming so the autopilot's own
        # offboard-loss action (COM_OBL_RC_ACT) takes over, and ask once for a landing in
        # case only the downlink died.
        state = enter(state, Phase.LINK_LOST,
                      f"no autopilot heartbeat for {t - hb.t:.1f} s")
        commands.append(land_command(cfg))
        return state, SupervisorOutput(tuple(commands), tuple(events))

    if stop_requested and state.phase in (Phase.WAIT_HEARTBEAT,):
        state = enter(state, Phase.DONE, "stopped before the autopilot was found")
    elif stop_requested and state.phase in (Phase.ARMING, Phase.PRESTREAM,
                                            Phase.REQUEST_OFFBOARD, Phase.OFFBOARD):
        state = enter(state, Phase.LANDING, "stop requested",
                      land_command(cfg))

    phase, elapsed = state.phase, t - state.t_phase
    if phase is Phase.WAIT_HEARTBEAT and elapsed > cfg.connect_timeout_s:
        state = enter(state, Phase.FAILED, f"no autopilot heartbeat within {elapsed:.0f} s")
    elif phase is Phase.CONFIGURE and elapsed > cfg.arm_timeout_s:
        state = enter(state, Phase.FAILED, "required parameters not confirmed within "
                      f"{cfg.arm_timeout_s:.0f} s")
    elif phase is Phase.SELECT_MODE and elapsed > cfg.offboard_timeout_s:
        state = enter(state, Phase.FAILED, f"{control_command(cfg).label[9:]} not confirmed "
                      f"within {cfg.offboard_timeout_s:.0f} s")
    elif phase is Phase.ARMING and elapsed > cfg.arm_timeout_s:
        state = enter(state, Phase.FAILED, f"not armed within {cfg.arm_timeout_s:.0f} s")
    elif phase is Phase.PRESTREAM and elapsed >= cfg.prestream_s:
        state = enter(state, Phase.REQUEST_OFFBOARD, "setpoints streaming", control_command(cfg))
    elif phase is Phase.REQUEST_OFFBOARD and elapsed > cfg.offboard_timeout_s:
        state = enter(state, Phase.LANDING, "OFFBOARD not confirmed in time",
                      land_command(cfg))
    elif phase is Phase.LANDING and elapsed > cfg.land_timeout_s:
        state = enter(state, Phase.DONE, "landing not confirmed; autopilot failsafe remains")

    state = _retry(state, t, cfg, commands)
    return state, SupervisorOutput(tuple(commands), tuple(events))


def _on_heartbeat(state: SupervisorState, hb: AutopilotHeartbeat, cfg: SupervisorConfig,
                  enter) -> SupervisorState:
    phase = state.phase
    if phase is Phase.WAIT_HEARTBEAT:
        if hb.ardupilot != (cfg.firmware == "ardupilot"):
            seen = "ArduPilot" if hb.ardupilot else f"autopilot type {hb.autopilot}"
            return enter(state, Phase.FAILED, f"autopilot.firmware is {cfg.firmware!r} but "
                         f"the heartbeat is {seen}")
        if hb.ground_rover != cfg.ground:
            want = "a ground rover" if cfg.ground else "a multicopter"
            return enter(state, Phase.FAILED, f"the agent's vehicle is {want} but the "
                         f"autopilot's heartbeat has MAV_TYPE {hb.vehicle_type}")
        if hb.armed and hb.offboard:
            return enter(state, Phase.CONTROL_TAKEN,
                         f"vehicle already armed in {hb.mode}: another controller owns it")
        if cfg.firmware == "ardupilot":
            return enter(state, Phase.CONFIGURE, f"autopilot {hb.sysid} found (ArduPilot)",
                         _param_request(0))
        if hb.armed:
            return enter(state, Phase.PRESTREAM, "autopilot found, already armed")
        return enter(state, Phase.ARMING, f"autopilot {hb.sysid} found", arm_command(True))
    if phase is Phase.SELECT_MODE and hb.offboard:
        if hb.armed:
            return enter(state, Phase.PRESTREAM, f"{hb.mode} selected, already armed")
        return enter(state, Phase.ARMING, f"{hb.mode} selected", arm_command(True))
    if phase is Phase.ARMING and hb.armed:
        return enter(state, Phase.PRESTREAM, "armed")
    if phase in (Phase.PRESTREAM, Phase.REQUEST_OFFBOARD) and not hb.armed:
        return enter(state, Phase.FAILED, "disarmed before OFFBOARD (auto-disarm?)")
    if phase is Phase.REQUEST_OFFBOARD and hb.offboard:
        return enter(state, Phase.OFFBOARD, "OFFBOARD confirmed by heartbeat")
    if phase is Phase.OFFBOARD and (not hb.offboard or not hb.armed):
        # Someone else (RC, GCS, an autopilot failsafe) took the vehicle: never grab it back.
        armed = "" if hb.armed else ", disarmed"
        return enter(state, Phase.CONTROL_TAKEN, f"mode changed to {hb.mode}{armed}")
    stopped = hb.mode == "AUTO.LOITER" if cfg.ground else hb.landing
    if phase is Phase.LANDING and (not hb.armed or stopped):
        return enter(state, Phase.DONE, f"autopilot in {hb.mode}")
    return state


def _on_param(state: SupervisorState, pv: ParamValue, cfg: SupervisorConfig, enter
              ) -> SupervisorState:
    """CONFIGURE: the PARAM_VALUE echo of the required parameter being set, in order."""
    request = state.pending.request if state.pending is not None else None
    if not isinstance(request, ParamSetRequest) or pv.name != request.name:
        return state
    if pv.value != request.value:  # C-cast: the echo is the value itself
        return enter(state, Phase.FAILED, f"{pv.name} is {pv.value:g} after setting "
                     f"{request.value:g}")
    names = [name for name, _, _ in REQUIRED_COPTER_PARAMS]
    i = names.index(request.name) + 1
    confirmed = f"{request.name}={request.value:g} confirmed"
    if i < len(names):
        return enter(state, Phase.CONFIGURE, confirmed, _param_request(i))
    return enter(state, Phase.SELECT_MODE, confirmed, control_command(cfg))


def _on_ack(state: SupervisorState, ack: CommandAck, cfg: SupervisorConfig, enter,
            events: list[LinkEvent]) -> SupervisorState:
    label = state.pending.request.label
    if ack.result == mavlink.MAV_RESULT_ACCEPTED:
        events.append(LinkEvent(ack.t, "autopilot.ack", f"{label}: accepted"))
        return replace(state, pending=None)
    if ack.result == mavlink.MAV_RESULT_IN_PROGRESS:
        return replace(state, pending=replace(state.pending, t_sent=ack.t))
    if ack.result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED:
        # Keep the pending command: _retry resends it after command_retry_s; the phase
        # timeout bounds how long we keep trying.
        events.append(LinkEvent(ack.t, "autopilot.rejected", f"{label}: temporarily rejected"))
        return replace(state, pending=replace(state.pending, attempts=0))
    events.append(LinkEvent(ack.t, "autopilot.rejected", f"{label}: result {ack.result}"))
    if state.phase is Phase.ARMING:
        return enter(state, Phase.FAILED, f"arming refused (MAV_RESULT {ack.result})")
    if state.phase is Phase.SELECT_MODE:
        return enter(state, Phase.FAILED, f"{label} refused (MAV_RESULT {ack.result})")
    if state.phase is Phase.REQUEST_OFFBOARD:
        return enter(state, Phase.LANDING, f"OFFBOARD refused (MAV_RESULT {ack.result})",
                     land_command(cfg))
    if state.phase is Phase.LANDING:
        return enter(state, Phase.DONE, f"landing refused (MAV_RESULT {ack.result})")
    return replace(state, pending=None)


def _retry(state: SupervisorState, t: float, cfg: SupervisorConfig,
           commands: list[CommandRequest]) -> SupervisorState:
    pending = state.pending
    if pending is None or t - pending.t_sent < cfg.command_retry_s:
        return state
    if pending.attempts >= cfg.command_attempts:
        # Unanswered: give up on this command; the phase timeout decides what follows.
        return replace(state, pending=None)
    commands.append(pending.request)
    return replace(state, pending=_Pending(pending.request, t, pending.attempts + 1))
