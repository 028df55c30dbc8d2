"""Pure MAVLink translation at the frame boundary between the autopilot (PX4 or ArduCopter)
and this stack.

PX4 and ArduCopter mode words, telemetry messages -> frozen ENU/FLU dataclasses,
controller setpoints (ENU/FLU) -> NED/FRD ``SET_ATTITUDE_TARGET`` fields, and the
COMMAND_LONG / PARAM_SET builders the supervisor (:mod:`onboard.autopilot.supervisor`)
issues.  No sockets, no clock: the link shell is :class:`onboard.autopilot.link.AutopilotLink`.

PX4 facts used here are collected in ``design/mavlink-vehicle.md``: custom_mode is
``(main << 16) | (sub << 24)``; DO_SET_MODE takes the main/sub modes as small floats in
p2/p3 (packing the word into p2 silently does nothing).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from onboard.autopilot.ardupilot import COPTER_GUIDED_NOGPS, COPTER_MODES, decode_copter_mode
from onboard.control import frames

__all__ = [
    "COMPANION_COMPID",
    "AUTOPILOT_COMPID",
    "PX4_MAIN_MODES",
    "PX4_AUTO_SUB_MODES",
    "PX4_MAIN_OFFBOARD",
    "PX4_MAIN_AUTO",
    "PX4_SUB_LAND",
    "PX4_SUB_LOITER",
    "ATTITUDE_MASK_YAW_RATE_FF",
    "px4_custom_mode",
    "decode_px4_mode",
    "AutopilotHeartbeat",
    "LocalPosition",
    "Attitude",
    "CommandAck",
    "StatusText",
    "ParamValue",
    "Telemetry",
    "parse_message",
    "AttitudeTarget",
    "attitude_target",
    "CommandRequest",
    "ParamSetRequest",
    "param_set_message",
    "request_message",
    "command_long_message",
    "attitude_target_message",
    "companion_heartbeat_message",
    "arm_command",
    "set_mode_command",
    "copter_mode_command",
]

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
    autopilot: int = mavlink.MAV_AUTOPILOT_PX4  # HEARTBEAT.autopilot: which mode encoding
    vehicle_type: int = mavlink.MAV_TYPE_QUADROTOR  # HEARTBEAT.type (10: ground rover)

    @property
    def ground_rover(self) -> bool:
        return self.vehicle_type == mavlink.MAV_TYPE_GROUND_ROVER

    @property
    def ardupilot(self) -> bool:
        return self.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA

    @property
    def mode(self) -> str:
        if self.ardupilot:
            return decode_copter_mode(self.custom_mode)
        return decode_px4_mode(self.custom_mode)

    @property
    def offboard(self) -> bool:
        """In the mode our attitude setpoints fly in: PX4 OFFBOARD, ArduCopter GUIDED_NOGPS."""
        if self.ardupilot:
            return self.custom_mode == COPTER_GUIDED_NOGPS
        return (self.custom_mode >> 16) & 0xFF == PX4_MAIN_OFFBOARD

    @property
    def landing(self) -> bool:
        return self.mode == ("LAND" if self.ardupilot else "AUTO.LAND")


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


@dataclass(frozen=True, slots=True)
class ParamValue:
    """PARAM_VALUE: ``name``, the raw ``param_value`` float (C-cast on ArduPilot, bytewise
    on PX4: the reader knows which) and its MAV_PARAM_TYPE."""

    t: float
    name: str
    value: float
    param_type: int


Telemetry = AutopilotHeartbeat | LocalPosition | Attitude | CommandAck | StatusText | ParamValue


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
            custom_mode=int(msg.custom_mode), system_status=int(msg.system_status),
            autopilot=int(msg.autopilot), vehicle_type=int(msg.type))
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
    if kind == "PARAM_VALUE":
        name = msg.param_id if isinstance(msg.param_id, str) else bytes(msg.param_id).decode(
            "ascii", "replace")
        return ParamValue(t=t, name=name.rstrip("\x00"), value=float(msg.param_value),
                          param_type=int(msg.param_type))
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


@dataclass(frozen=True, slots=True)
class ParamSetRequest:
    """A PARAM_SET to send, C-cast (ArduPilot): the autopilot answers with PARAM_VALUE.
    ``command`` -1 so that no COMMAND_ACK is ever taken for its answer."""

    name: str
    value: float
    param_type: int
    label: str
    command: int = -1


def param_set_message(sysid: int, request: ParamSetRequest) -> mavlink.MAVLink_message:
    """PARAM_SET addressed to the autopilot of ``sysid``, the value cast to float."""
    return mavlink.MAVLink_param_set_message(sysid, AUTOPILOT_COMPID, request.name.encode(),
                                             float(request.value), request.param_type)


def request_message(sysid: int, request: CommandRequest | ParamSetRequest
                    ) -> mavlink.MAVLink_message:
    """The message a supervisor request goes out as: PARAM_SET or COMMAND_LONG."""
    if isinstance(request, ParamSetRequest):
        return param_set_message(sysid, request)
    return command_long_message(sysid, request)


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


def copter_mode_command(number: int) -> CommandRequest:
    """MAV_CMD_DO_SET_MODE (176) with an ArduCopter mode number in p2."""
    if number not in COPTER_MODES:
        raise ValueError(f"ArduCopter has no mode number {number}")
    return CommandRequest(mavlink.MAV_CMD_DO_SET_MODE,
                          (float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(number),
                           0.0, 0.0, 0.0, 0.0, 0.0), f"set mode {COPTER_MODES[number]}")


def set_mode_command(main: int, sub: int = 0) -> CommandRequest:
    """MAV_CMD_DO_SET_MODE (176) with PX4 main/sub mode as small floats in p2/p3."""
    px4_custom_mode(main, sub)  # validates the range
    name = decode_px4_mode(px4_custom_mode(main, sub))
    return CommandRequest(mavlink.MAV_CMD_DO_SET_MODE,
                          (float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(main),
                           float(sub), 0.0, 0.0, 0.0, 0.0), f"set mode {name}")
