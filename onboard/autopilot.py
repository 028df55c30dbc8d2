"""MAVLink link from the companion computer to a PX4 autopilot.

Three layers, from pure to I/O:

1. Pure translation at the frame boundary: PX4 mode words, telemetry messages ->
   frozen ENU/FLU dataclasses, :class:`ControlOutput`-like setpoints -> NED/FRD
   ``SET_ATTITUDE_TARGET`` fields.  No sockets, no clock.
2. :func:`supervise`, a pure, time-explicit state machine that takes the vehicle from
   "nothing heard" through arming, setpoint pre-streaming and the OFFBOARD request to
   OFFBOARD, and detects the failsafes: autopilot heartbeat lost, OFFBOARD taken away by
   someone else (it never grabs control back), a rejected or unanswered mode change.
3. :class:`AutopilotLink`, the socket/serial shell: URL adapters
   (``udp://:14540`` listen, ``udpout://host:port``, ``serial:///dev/ttyACM0:921600``),
   companion source id (vehicle sysid, compid 191), non-blocking reads and writes.  It
   opens nothing in ``__init__``.

PX4 facts used here are collected in ``design/mavlink-vehicle.md``: custom_mode is
``(main << 16) | (sub << 24)``; DO_SET_MODE takes the main/sub modes as small floats in
p2/p3 (packing the word into p2 silently does nothing); OFFBOARD is accepted only after
setpoints have been arriving; clients declare a link lost after ~3 s without heartbeat.
"""

from __future__ import annotations

import enum
import math
import os
import socket
import struct
import termios
import tty
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Protocol

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from onboard import frames

COMPANION_COMPID = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER  # 191
AUTOPILOT_COMPID = 1

# PX4 main modes and AUTO sub-modes (px4_custom_mode.h).
PX4_MAIN_MODES = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD",
                  7: "STABILIZED", 8: "RATTITUDE"}
PX4_AUTO_SUB_MODES = {1: "READY", 2: "TAKEOFF", 3: "LOITER", 4: "MISSION", 5: "RTL", 6: "LAND",
                      8: "FOLLOW_TARGET", 9: "PRECLAND"}
PX4_MAIN_OFFBOARD = 6
PX4_MAIN_AUTO = 4
PX4_SUB_LAND = 6
PX4_SUB_LOITER = 3

# SET_ATTITUDE_TARGET type_mask: ignore roll and pitch rate (PX4 uses only the yaw rate as
# feed-forward when the attitude is given), thrust and attitude are always given.
ATTITUDE_MASK_YAW_RATE_FF = 0b0000_0011

# Seconds between 1970-01-01 and 2015-01-01, the MAVLink 2 signing epoch.
_SIGNING_EPOCH_UNIX_S = 1420070400.0


# --------------------------------------------------------------------------- pure layer


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """Pack a PX4 main/sub mode pair into the HEARTBEAT ``custom_mode`` word."""
    if not (0 <= main <= 255 and 0 <= sub <= 255):
        raise ValueError(f"PX4 main/sub mode must be in 0..255, got main={main}, sub={sub}")
    return (main << 16) | (sub << 24)


def decode_px4_mode(custom_mode: int) -> str:
    """Name of a PX4 ``custom_mode`` word, e.g. ``"OFFBOARD"``, ``"AUTO.LAND"``.

    Unknown words decode to ``"UNKNOWN(0x........)"`` rather than raising: a heartbeat
    from a newer firmware must not stop the loop.
    """
    main = (custom_mode >> 16) & 0xFF
    sub = (custom_mode >> 24) & 0xFF
    name = PX4_MAIN_MODES.get(main)
    if name is None:
        return f"UNKNOWN(0x{custom_mode & 0xFFFFFFFF:08x})"
    if main == PX4_MAIN_AUTO:
        return f"AUTO.{PX4_AUTO_SUB_MODES.get(sub, str(sub))}"
    return name


@dataclass(frozen=True, slots=True)
class AutopilotHeartbeat:
    """HEARTBEAT of the autopilot (compid 1), stamped with the receive time ``t`` [s]."""

    t: float
    sysid: int
    armed: bool
    custom_mode: int
    system_status: int

    @property
    def mode(self) -> str:
        return decode_px4_mode(self.custom_mode)

    @property
    def offboard(self) -> bool:
        return (self.custom_mode >> 16) & 0xFF == PX4_MAIN_OFFBOARD


@dataclass(frozen=True, slots=True)
class LocalPosition:
    """LOCAL_POSITION_NED converted to the world frame.

    Attributes
    ----------
    t : float
        Receive time [s] on the runtime clock.
    time_boot_s : float
        Autopilot timestamp [s since its boot].
    p_enu_m : numpy.ndarray, shape (3,)
        Position [m; ENU, origin at the autopilot's local origin].
    v_enu_mps : numpy.ndarray, shape (3,)
        Velocity [m/s; ENU].
    """

    t: float
    time_boot_s: float
    p_enu_m: np.ndarray
    v_enu_mps: np.ndarray


@dataclass(frozen=True, slots=True)
class Attitude:
    """ATTITUDE_QUATERNION converted: ``q_wxyz`` rotates FLU body vectors into ENU,
    ``rates_flu_radps`` are body rates [rad/s; FLU]; ``t`` receive time [s]."""

    t: float
    time_boot_s: float
    q_wxyz: np.ndarray
    rates_flu_radps: np.ndarray


@dataclass(frozen=True, slots=True)
class CommandAck:
    """COMMAND_ACK addressed to us: ``result`` is a MAV_RESULT value."""

    t: float
    command: int
    result: int


@dataclass(frozen=True, slots=True)
class StatusText:
    """STATUSTEXT of the autopilot (severity 0 emergency .. 7 debug)."""

    t: float
    severity: int
    text: str


Telemetry = AutopilotHeartbeat | LocalPosition | Attitude | CommandAck | StatusText


def parse_message(msg: mavlink.MAVLink_message, t: float) -> Telemetry | None:
    """Translate one decoded MAVLink message into a frame-converted telemetry record.

    Parameters
    ----------
    msg : pymavlink message (already filtered to the autopilot by the caller)
    t : float
        Receive time [s] on the runtime clock.

    Returns
    -------
    Telemetry or None
        ``None`` for messages this stack does not use or with non-finite fields.
    """
    kind = msg.get_type()
    if kind == "HEARTBEAT":
        return AutopilotHeartbeat(
            t=t, sysid=msg.get_srcSystem(),
            armed=bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED),
            custom_mode=int(msg.custom_mode), system_status=int(msg.system_status))
    if kind == "LOCAL_POSITION_NED":
        p_ned = np.array([msg.x, msg.y, msg.z], dtype=float)
        v_ned = np.array([msg.vx, msg.vy, msg.vz], dtype=float)
        if not (np.all(np.isfinite(p_ned)) and np.all(np.isfinite(v_ned))):
            return None
        return LocalPosition(t=t, time_boot_s=msg.time_boot_ms * 1e-3,
                             p_enu_m=frames.ned_to_enu(p_ned), v_enu_mps=frames.ned_to_enu(v_ned))
    if kind == "ATTITUDE_QUATERNION":
        q_ned_frd = np.array([msg.q1, msg.q2, msg.q3, msg.q4], dtype=float)
        rates_frd = np.array([msg.rollspeed, msg.pitchspeed, msg.yawspeed], dtype=float)
        norm = float(np.linalg.norm(q_ned_frd))
        if not (math.isfinite(norm) and norm > 0.5 and np.all(np.isfinite(rates_frd))):
            return None
        return Attitude(t=t, time_boot_s=msg.time_boot_ms * 1e-3,
                        q_wxyz=frames.quat_ned_frd_to_enu_flu(q_ned_frd / norm),
                        rates_flu_radps=frames.frd_to_flu(rates_frd))
    if kind == "COMMAND_ACK":
        return CommandAck(t=t, command=int(msg.command), result=int(msg.result))
    if kind == "STATUSTEXT":
        text = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode("utf-8", "replace")
        return StatusText(t=t, severity=int(msg.severity), text=text.rstrip("\x00"))
    return None


@dataclass(frozen=True, slots=True)
class AttitudeTarget:
    """Fields of SET_ATTITUDE_TARGET (#82), already in MAVLink frames.

    Attributes
    ----------
    q_ned_frd_wxyz : numpy.ndarray, shape (4,)
        Attitude setpoint rotating FRD body vectors into NED.
    body_rates_frd_radps : numpy.ndarray, shape (3,)
        Body-rate feed-forward [rad/s; FRD] (only yaw is used, see ``type_mask``).
    thrust_norm : float
        Collective thrust normalised to 0..1 (PX4's hover is ``MPC_THR_HOVER``).
    clamped : bool
        True if the requested thrust was outside 0..1 or non-finite and was clamped.
    type_mask : int
    """

    q_ned_frd_wxyz: np.ndarray
    body_rates_frd_radps: np.ndarray
    thrust_norm: float
    clamped: bool
    type_mask: int = ATTITUDE_MASK_YAW_RATE_FF


def attitude_target(q_sp_wxyz: np.ndarray, thrust_norm: float,
                    body_rates_ff_radps: np.ndarray) -> AttitudeTarget:
    """Convert a controller output (ENU/FLU) to SET_ATTITUDE_TARGET fields (NED/FRD).

    Parameters
    ----------
    q_sp_wxyz : array, shape (4,)
        Attitude setpoint rotating FLU into ENU (the controller's ``q_sp_wxyz``).
    thrust_norm : float
        Collective thrust, normalised (hover = the vehicle's hover_thrust_norm).
    body_rates_ff_radps : array, shape (3,)
        Body-rate feed-forward [rad/s; FLU].

    A non-finite or zero quaternion is replaced by level attitude and flagged as clamped;
    a setpoint the autopilot cannot take must never reach the wire as NaN.
    """
    q = np.asarray(q_sp_wxyz, dtype=float)
    rates = np.asarray(body_rates_ff_radps, dtype=float)
    clamped = False
    norm = float(np.linalg.norm(q)) if q.shape == (4,) else 0.0
    if not (math.isfinite(norm) and norm > 1e-6):
        q, norm, clamped = np.array([1.0, 0.0, 0.0, 0.0]), 1.0, True
    if rates.shape != (3,) or not np.all(np.isfinite(rates)):
        rates, clamped = np.zeros(3), True
    thrust = float(thrust_norm)
    if not math.isfinite(thrust):
        thrust, clamped = 0.0, True
    if thrust < 0.0 or thrust > 1.0:
        thrust, clamped = min(max(thrust, 0.0), 1.0), True
    return AttitudeTarget(q_ned_frd_wxyz=frames.quat_enu_flu_to_ned_frd(q / norm),
                          body_rates_frd_radps=frames.flu_to_frd(rates),
                          thrust_norm=thrust, clamped=clamped)


@dataclass(frozen=True, slots=True)
class CommandRequest:
    """A COMMAND_LONG to send: MAV_CMD id and its seven float parameters."""

    command: int
    params: tuple[float, float, float, float, float, float, float]
    label: str


def command_long_message(sysid: int, request: CommandRequest) -> mavlink.MAVLink_message:
    """COMMAND_LONG addressed to the autopilot (compid 1) of system ``sysid``."""
    return mavlink.MAVLink_command_long_message(sysid, AUTOPILOT_COMPID, request.command, 0,
                                                *request.params)


def attitude_target_message(time_boot_ms: int, sysid: int,
                            target: AttitudeTarget) -> mavlink.MAVLink_message:
    """SET_ATTITUDE_TARGET (#82) addressed to the autopilot of system ``sysid``."""
    q = [float(v) for v in target.q_ned_frd_wxyz]
    r = target.body_rates_frd_radps
    return mavlink.MAVLink_set_attitude_target_message(
        time_boot_ms & 0xFFFFFFFF, sysid, AUTOPILOT_COMPID, target.type_mask, q,
        float(r[0]), float(r[1]), float(r[2]), float(target.thrust_norm))


def companion_heartbeat_message() -> mavlink.MAVLink_message:
    """Companion HEARTBEAT: type ONBOARD_CONTROLLER, autopilot INVALID, state ACTIVE."""
    return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                                             mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                             mavlink.MAV_STATE_ACTIVE, 3)


def arm_command(arm: bool = True) -> CommandRequest:
    """MAV_CMD_COMPONENT_ARM_DISARM (400), p1 = 1 arm / 0 disarm, never forced."""
    return CommandRequest(mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
                          (1.0 if arm else 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
                          "arm" if arm else "disarm")


def set_mode_command(main: int, sub: int = 0) -> CommandRequest:
    """MAV_CMD_DO_SET_MODE (176) with PX4 main/sub mode as small floats in p2/p3."""
    px4_custom_mode(main, sub)  # validates the range
    name = decode_px4_mode(px4_custom_mode(main, sub))
    return CommandRequest(mavlink.MAV_CMD_DO_SET_MODE,
                          (float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(main),
                           float(sub), 0.0, 0.0, 0.0, 0.0), f"set mode {name}")


# ------------------------------------------------------------- supervisor (pure, timed)


class Phase(enum.Enum):
    WAIT_HEARTBEAT = "wait_heartbeat"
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

    def __post_init__(self) -> None:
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
            state = _on_heartbeat(state, item, enter)
        elif isinstance(item, CommandAck) and state.pending is not None \
                and item.command == state.pending.request.command:
            state = _on_ack(state, item, cfg, enter, events)

    if state.phase in TERMINAL_PHASES:
        return state, SupervisorOutput(tuple(commands), tuple(events))

    hb = state.heartbeat
    if hb is not None and t - hb.t > cfg.heartbeat_timeout_s:
        # Downlink gone: our estimate is blind. Stop streaming so the autopilot's own
        # offboard-loss action (COM_OBL_RC_ACT) takes over, and ask once for a landing in
        # case only the downlink died.
        state = enter(state, Phase.LINK_LOST,
                      f"no autopilot heartbeat for {t - hb.t:.1f} s")
        commands.append(set_mode_command(PX4_MAIN_AUTO, PX4_SUB_LAND))
        return state, SupervisorOutput(tuple(commands), tuple(events))

    if stop_requested and state.phase in (Phase.WAIT_HEARTBEAT,):
        state = enter(state, Phase.DONE, "stopped before the autopilot was found")
    elif stop_requested and state.phase in (Phase.ARMING, Phase.PRESTREAM,
                                            Phase.REQUEST_OFFBOARD, Phase.OFFBOARD):
        state = enter(state, Phase.LANDING, "stop requested",
                      set_mode_command(PX4_MAIN_AUTO, PX4_SUB_LAND))

    phase, elapsed = state.phase, t - state.t_phase
    if phase is Phase.WAIT_HEARTBEAT and elapsed > cfg.connect_timeout_s:
        state = enter(state, Phase.FAILED, f"no autopilot heartbeat within {elapsed:.0f} s")
    elif phase is Phase.ARMING and elapsed > cfg.arm_timeout_s:
        state = enter(state, Phase.FAILED, f"not armed within {cfg.arm_timeout_s:.0f} s")
    elif phase is Phase.PRESTREAM and elapsed >= cfg.prestream_s:
        state = enter(state, Phase.REQUEST_OFFBOARD, "setpoints streaming",
                      set_mode_command(PX4_MAIN_OFFBOARD))
    elif phase is Phase.REQUEST_OFFBOARD and elapsed > cfg.offboard_timeout_s:
        state = enter(state, Phase.LANDING, "OFFBOARD not confirmed in time",
                      set_mode_command(PX4_MAIN_AUTO, PX4_SUB_LAND))
    elif phase is Phase.LANDING and elapsed > cfg.land_timeout_s:
        state = enter(state, Phase.DONE, "landing not confirmed; autopilot failsafe remains")

    state = _retry(state, t, cfg, commands)
    return state, SupervisorOutput(tuple(commands), tuple(events))


def _on_heartbeat(state: SupervisorState, hb: AutopilotHeartbeat, enter) -> SupervisorState:
    phase = state.phase
    if phase is Phase.WAIT_HEARTBEAT:
        if hb.armed and hb.offboard:
            return enter(state, Phase.CONTROL_TAKEN,
                         "vehicle already armed in OFFBOARD: another controller owns it")
        if hb.armed:
            return enter(state, Phase.PRESTREAM, "autopilot found, already armed")
        return enter(state, Phase.ARMING, f"autopilot {hb.sysid} found", arm_command(True))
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
    if phase is Phase.LANDING and (not hb.armed or hb.mode == "AUTO.LAND"):
        return enter(state, Phase.DONE, f"autopilot in {hb.mode}")
    return state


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
    if state.phase is Phase.REQUEST_OFFBOARD:
        return enter(state, Phase.LANDING, f"OFFBOARD refused (MAV_RESULT {ack.result})",
                     set_mode_command(PX4_MAIN_AUTO, PX4_SUB_LAND))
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


# ------------------------------------------------------------------------- I/O shell


@dataclass(frozen=True, slots=True)
class LinkUrl:
    """A parsed autopilot URL: ``kind`` is ``udpin``, ``udpout`` or ``serial``."""

    kind: str
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 0


_BAUDS = {9600: termios.B9600, 19200: termios.B19200, 38400: termios.B38400,
          57600: termios.B57600, 115200: termios.B115200, 230400: termios.B230400,
          460800: termios.B460800, 921600: termios.B921600, 1500000: termios.B1500000,
          3000000: termios.B3000000}


def parse_link_url(url: str) -> LinkUrl:
    """Parse an autopilot URL.

    ``udp://[host]:port`` (also ``udpin://``) listens on the port and answers the address
    the autopilot's frames come from (PX4 SITL and the bench vehicles send first);
    ``udpout://host:port`` sends to a fixed
    address; ``serial:///dev/ttyACM0:921600`` opens a serial device at that baud rate.
    """
    scheme, sep, rest = url.partition("://")
    if not sep:
        raise ValueError(f"autopilot url {url!r}: expected scheme://..., e.g. udp://:14540")
    if scheme == "serial":
        device, colon, baud_text = rest.rpartition(":")
        if not colon or not device.startswith("/"):
            raise ValueError(f"autopilot url {url!r}: expected serial:///dev/DEVICE:BAUD")
        if not baud_text.isdigit() or int(baud_text) not in _BAUDS:
            raise ValueError(f"autopilot url {url!r}: baud must be one of {sorted(_BAUDS)}")
        return LinkUrl("serial", device=device, baud=int(baud_text))
    if scheme not in ("udp", "udpin", "udpout"):
        raise ValueError(f"autopilot url {url!r}: scheme must be udp, udpin, udpout or serial")
    host, colon, port_text = rest.rpartition(":")
    if not colon or not port_text.isdigit() or not 1 <= int(port_text) <= 65535:
        raise ValueError(f"autopilot url {url!r}: port must be in 1..65535")
    if scheme == "udpout" and not host:
        raise ValueError(f"autopilot url {url!r}: udpout needs a host")
    kind = "udpout" if scheme == "udpout" else "udpin"
    return LinkUrl(kind, host=host or ("0.0.0.0" if kind == "udpin" else ""), port=int(port_text))


class _Transport(Protocol):
    datagrams: bool

    def fileno(self) -> int: ...
    def read(self, max_chunks: int) -> list[tuple[bytes, object]]: ...
    def reply_to(self, source: object) -> None: ...
    def write(self, data: bytes) -> None: ...
    def close(self) -> None: ...


class _UdpTransport:
    """Non-blocking UDP; in listen mode replies go to the autopilot's address, learnt
    from the last datagram that carried a valid frame of our autopilot (never from
    garbage: a datagram from anyone must not redirect our setpoints)."""

    datagrams = True

    def __init__(self, url: LinkUrl) -> None:
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._peer: tuple[str, int] | None = None
        try:
            self._sock.setblocking(False)
            if url.kind == "udpin":
                self._sock.bind((url.host, url.port))
            else:
                self._peer = (url.host, url.port)
        except OSError as exc:
            self._sock.close()
            raise OSError(exc.errno, f"autopilot link udp {url.host}:{url.port}: "
                          f"{exc.strerror}") from None
        self._fixed_peer = url.kind == "udpout"
        self.send_errors = 0

    def fileno(self) -> int:
        return self._sock.fileno()

    def read(self, max_chunks: int) -> list[tuple[bytes, object]]:
        chunks: list[tuple[bytes, object]] = []
        while len(chunks) < max_chunks:
            try:
                data, addr = self._sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return chunks
            except OSError:  # e.g. ECONNREFUSED surfaced by an ICMP error: nothing to read
                return chunks
            chunks.append((data, addr))
        return chunks

    def reply_to(self, source: object) -> None:
        if not self._fixed_peer:
            self._peer = source  # type: ignore[assignment]

    def write(self, data: bytes) -> None:
        if self._peer is None:
            return  # nobody has talked to us yet: PX4 SITL and the bench vehicle start it
        try:
            self._sock.sendto(data, self._peer)
        except OSError:
            self.send_errors += 1  # full buffer or ICMP unreachable: the stream is lossy anyway

    def close(self) -> None:
        self._sock.close()


class _SerialTransport:
    """Raw non-blocking serial port configured with termios (no pyserial needed)."""

    datagrams = False

    def __init__(self, url: LinkUrl) -> None:
        self._fd = os.open(url.device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        try:
            tty.setraw(self._fd)
            attrs = termios.tcgetattr(self._fd)
            attrs[4] = attrs[5] = _BAUDS[url.baud]
            termios.tcsetattr(self._fd, termios.TCSANOW, attrs)
        except termios.error:
            pass  # a pty (tests, socat) has no baud rate; a real UART accepts it
        self.send_errors = 0

    def fileno(self) -> int:
        return self._fd

    def read(self, max_chunks: int) -> list[tuple[bytes, object]]:
        chunks: list[tuple[bytes, object]] = []
        while len(chunks) < max_chunks:
            try:
                data = os.read(self._fd, 4096)
            except (BlockingIOError, InterruptedError):
                return chunks
            if not data:
                return chunks
            chunks.append((data, None))
        return chunks

    def reply_to(self, source: object) -> None:
        pass  # a serial line has one peer

    def write(self, data: bytes) -> None:
        try:
            os.write(self._fd, data)
        except (BlockingIOError, InterruptedError):
            self.send_errors += 1  # UART full: drop this frame rather than stall the loop

    def close(self) -> None:
        os.close(self._fd)


@dataclass(slots=True)
class LinkCounters:
    """Traffic counters of an :class:`AutopilotLink` (for the /loop topic)."""

    chunks_in: int = 0
    frames_in: int = 0
    malformed_in: int = 0
    foreign_in: int = 0
    frames_out: int = 0
    extra: dict = field(default_factory=dict)


class _Sink:
    """File-like object pymavlink writes packed frames to."""

    def __init__(self) -> None:
        self.transport: _Transport | None = None

    def write(self, data: bytes) -> None:
        if self.transport is not None:
            self.transport.write(bytes(data))


class AutopilotLink:
    """MAVLink 2 link to one autopilot, as a companion computer (compid 191).

    Parameters
    ----------
    url : str
        See :func:`parse_link_url`.
    sysid : int
        The vehicle's MAVLink system id (1..254); the companion uses it as its own sysid
        and only listens to the autopilot (compid 1) of that system.
    signing_key : bytes, optional
        32-byte MAVLink 2 signing key: outgoing frames are signed (PX4 with signing
        enabled ignores unsigned commands).

    Nothing is opened in ``__init__``; call :meth:`open`.
    """

    def __init__(self, url: str, sysid: int, signing_key: bytes | None = None) -> None:
        if not 1 <= sysid <= 254:
            raise ValueError(f"sysid must be in 1..254, got {sysid}")
        if signing_key is not None and len(signing_key) != 32:
            raise ValueError(f"signing_key must be 32 bytes, got {len(signing_key)}")
        self.url = parse_link_url(url)
        self.sysid = sysid
        self._signing_key = signing_key
        self._sink = _Sink()
        self._tx = mavlink.MAVLink(self._sink, srcSystem=sysid, srcComponent=COMPANION_COMPID)
        self._rx = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=COMPANION_COMPID)
        self._rx.robust_parsing = True
        self._transport: _Transport | None = None
        self.counters = LinkCounters()
        # A flood (or a fuzzer) must not hold the control loop: at most this many
        # datagrams are read per poll; the kernel buffer drops the excess.
        self.max_chunks_per_poll = 512

    def open(self, unix_time_s: float) -> None:
        """Open the socket or device; ``unix_time_s`` seeds the signing timestamp."""
        self._transport = (_SerialTransport(self.url) if self.url.kind == "serial"
                           else _UdpTransport(self.url))
        self._sink.transport = self._transport
        if self._signing_key is not None:
            self._tx.signing.secret_key = self._signing_key
            self._tx.signing.sign_outgoing = True
            self._tx.signing.link_id = 0
            self._tx.signing.timestamp = int((unix_time_s - _SIGNING_EPOCH_UNIX_S) * 1e5)

    def fileno(self) -> int:
        if self._transport is None:
            raise RuntimeError("AutopilotLink.open() has not been called")
        return self._transport.fileno()

    def poll(self, t: float) -> list[Telemetry]:
        """Read everything waiting (never blocks) and return it converted, stamped ``t``."""
        if self._transport is None:
            raise RuntimeError("AutopilotLink.open() has not been called")
        out: list[Telemetry] = []
        for chunk, source in self._transport.read(self.max_chunks_per_poll):
            ours = False
            for msg in self._decode(chunk):
                if msg.get_srcSystem() != self.sysid or msg.get_srcComponent() != AUTOPILOT_COMPID:
                    self.counters.foreign_in += 1
                    continue
                ours = True
                if msg.get_type() == "COMMAND_ACK" and getattr(msg, "target_system", 0) not in (
                        0, self.sysid):
                    continue
                item = parse_message(msg, t)
                if item is not None:
                    out.append(item)
            if ours:
                self._transport.reply_to(source)
        return out

    def _decode(self, chunk: bytes) -> list[mavlink.MAVLink_message]:
        self.counters.chunks_in += 1
        if self._transport is not None and self._transport.datagrams and (
                not chunk or chunk[0] not in (mavlink.PROTOCOL_MARKER_V2,
                                              mavlink.PROTOCOL_MARKER_V1)):
            # A MAVLink datagram starts with a frame: anything else is garbage, dropped
            # before the (slow, pure-Python) parser sees it.
            self.counters.malformed_in += 1
            return []
        try:
            msgs = self._rx.parse_buffer(chunk) or []
        except (mavlink.MAVError, struct.error, ValueError, TypeError, IndexError) as exc:
            self.counters.malformed_in += 1
            self.counters.extra["last_error"] = str(exc)[:200]
            msgs = []
        if self._transport is not None and self._transport.datagrams:
            # A UDP datagram carries whole frames: a truncated tail is garbage and must
            # not glue onto the next datagram.
            self._rx.buf = bytearray()
            self._rx.buf_index = 0
            self._rx.expected_length = mavlink.HEADER_LEN_V1 + 2
        good = []
        for msg in msgs:
            if isinstance(msg, mavlink.MAVLink_bad_data | mavlink.MAVLink_unknown):
                self.counters.malformed_in += 1
            else:
                self.counters.frames_in += 1
                good.append(msg)
        return good

    # -- sending ------------------------------------------------------------------

    def _send(self, msg: mavlink.MAVLink_message) -> None:
        if self._transport is None:
            raise RuntimeError("AutopilotLink.open() has not been called")
        self._tx.send(msg)
        self.counters.frames_out += 1

    def send_heartbeat(self) -> None:
        """Companion HEARTBEAT, sent at 1 Hz by the runtime."""
        self._send(companion_heartbeat_message())

    def send_attitude_target(self, time_boot_ms: int, target: AttitudeTarget) -> None:
        self._send(attitude_target_message(time_boot_ms, self.sysid, target))

    def send_command(self, request: CommandRequest) -> None:
        self._send(command_long_message(self.sysid, request))

    def close(self) -> None:
        if self._transport is not None:
            self._transport.close()
            self._transport = None
            self._sink.transport = None
