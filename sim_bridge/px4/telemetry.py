"""Telemetry of the sim_bridge vehicle: vehicle snapshot -> PX4-shaped MAVLink messages (pure).

Each builder takes a :class:`Snapshot` (true state in ENU/FLU, commander state, what the
attitude loop is asked to fly) and a :class:`TelemetryContext` (identity, geodetic origin,
battery) and returns an unpacked pymavlink message in NED/FRD, as PX4 sends it. The shell
packs (and signs) them. Field conventions follow PX4's ``mavlink`` module streams.

The battery is not modelled: it reports a constant, full pack, so clients that refuse to
arm on a low battery are happy and nothing pretends to know the energy budget.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from onboard.control.frames import flu_to_frd, quat_enu_flu_to_ned_frd, quat_to_euler_zyx
from sim_bridge.px4.mavlink_io import GeoOrigin, enu_to_lla
from sim_bridge.px4.modes import CommanderState, FlightMode

__all__ = [
    "PX4_FLIGHT_SW_VERSION",
    "CAPABILITIES",
    "SENSORS_PRESENT",
    "TelemetryContext",
    "AttitudeTarget",
    "Snapshot",
    "heartbeat",
    "landed_state_message",
    "BUILDERS",
    "autopilot_version",
    "statustext",
]

_M = mavlink2
# PX4 encodes versions as major << 24 | minor << 16 | patch << 8 | type (255 = release).
PX4_FLIGHT_SW_VERSION = (1 << 24) | (14 << 16) | (0 << 8) | 255
CAPABILITIES = (
    _M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | _M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | _M.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | _M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    | _M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    | _M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | _M.MAV_PROTOCOL_CAPABILITY_FLIGHT_TERMINATION
)
SENSORS_PRESENT = (
    _M.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | _M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | _M.MAV_SYS_STATUS_SENSOR_3D_MAG
    | _M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | _M.MAV_SYS_STATUS_SENSOR_GPS
    | _M.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | _M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | _M.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | _M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | _M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | _M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | _M.MAV_SYS_STATUS_AHRS
    | _M.MAV_SYS_STATUS_SENSOR_BATTERY
    | _M.MAV_SYS_STATUS_GEOFENCE
)
_UINT16_MAX = 65535
_INT16_MAX = 32767
_AUTO_OR_OFFBOARD_FLAGS = (
    _M.MAV_MODE_FLAG_STABILIZE_ENABLED | _M.MAV_MODE_FLAG_GUIDED_ENABLED
    | _M.MAV_MODE_FLAG_AUTO_ENABLED
)  # 28: what PX4 adds to base_mode in AUTO and OFFBOARD modes


@dataclass(frozen=True, slots=True)
class TelemetryContext:
    """Fixed facts about the vehicle.

    Attributes
    ----------
    sysid : int
        MAVLink system id (1..254).
    origin : GeoOrigin
        Geodetic position of the local origin (home, where the vehicle started, ground).
    unix_time_at_boot_s : float
        Unix time of vehicle time 0 (s); SYSTEM_TIME reports ``unix_time_at_boot_s + t``.
    battery_cells : int
        Cells of the (unmodelled, always full) battery pack.
    """

    sysid: int
    origin: GeoOrigin
    unix_time_at_boot_s: float
    battery_cells: int = 4


@dataclass(frozen=True, slots=True)
class AttitudeTarget:
    """What the attitude loop is flying (ENU/FLU), for ATTITUDE_TARGET.

    ``q_wxyz`` body FLU -> ENU, ``body_rates_radps`` FLU, ``thrust_norm`` 0..1, and the
    type_mask of what was not controlled (128 attitude ignored, as MAVLink).
    """

    q_wxyz: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    body_rates_radps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    thrust_norm: float = 0.0
    type_mask: int = 0


@dataclass(frozen=True, slots=True)
class Snapshot:
    """The vehicle at time ``t_s`` (s since boot).

    Attributes
    ----------
    t_s : float
    p_m, v_mps : tuple of 3 float
        Position relative to the local origin (m) and velocity (m/s), ENU.
    q_wxyz : tuple of 4 float
        Attitude body FLU -> ENU.
    w_radps : tuple of 3 float
        Body rates FLU (rad/s).
    commander : CommanderState
    target : AttitudeTarget
    """

    t_s: float
    p_m: tuple[float, float, float]
    v_mps: tuple[float, float, float]
    q_wxyz: tuple[float, float, float, float]
    w_radps: tuple[float, float, float]
    commander: CommanderState
    target: AttitudeTarget


def _ms(t: float) -> int:
    return int(t * 1000.0) & 0xFFFFFFFF


def _q_ned(q_enu: tuple[float, float, float, float]) -> list[float]:
    return [float(c) for c in quat_enu_flu_to_ned_frd(np.asarray(q_enu))]


def _rates_frd(w_flu: tuple[float, float, float]) -> tuple[float, float, float]:
    return (w_flu[0], -w_flu[1], -w_flu[2])


def heartbeat(s: Snapshot, ctx: TelemetryContext) -> mavlink2.MAVLink_heartbeat_message:
    """HEARTBEAT with PX4's mode encoding (``custom_mode = main << 16 | sub << 24``)."""
    c = s.commander
    base = _M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if c.armed:
        base |= _M.MAV_MODE_FLAG_SAFETY_ARMED
    if c.mode.main in (FlightMode.OFFBOARD.main, FlightMode.HOLD.main):
        base |= _AUTO_OR_OFFBOARD_FLAGS
    if c.terminated:
        status = _M.MAV_STATE_FLIGHT_TERMINATION
    elif c.failsafe:
        status = _M.MAV_STATE_CRITICAL
    elif c.armed:
        status = _M.MAV_STATE_ACTIVE
    else:
        status = _M.MAV_STATE_STANDBY
    return _M.MAVLink_heartbeat_message(
        _M.MAV_TYPE_QUADROTOR, _M.MAV_AUTOPILOT_PX4, base, c.mode.custom_mode, status, 3
    )


def _attitude(s: Snapshot, ctx: TelemetryContext) -> mavlink2.MAVLink_message:
    roll, pitch, yaw = quat_to_euler_zyx(_q_ned(s.q_wxyz))
    p, q, r = _rates_frd(s.w_radps)
    return _M.MAVLink_attitude_message(_ms(s.t_s), roll, pitch, yaw, p, q, r)


def _attitude_quaternion(s: Snapshot, ctx: TelemetryContext) -> mavlink2.MAVLink_message:
    w, x, y, z = _q_ned(s.q_wxyz)
    p, q, r = _rates_frd(s.w_radps)
    return _M.MAVLink_attitude_quaternion_message(_ms(s.t_s), w, x, y, z, p, q, r, [0.0] * 4)


def _local_position_ned(s: Snapshot, ctx: TelemetryContext) -> mavlink2.MAVLink_message:
    (e, n, u), (ve, vn, vu) = s.p_m, s.v_mps
    return _M.MAVLink_local_position_ned_message(_ms(s.t_s), n, e, -u, vn, ve, -vu)


def _global_position_int(s: Snapshot, ctx: TelemetryContext) -> mavlink2.MAVLink_message:
    lat, lon, alt = enu_to_lla(ctx.origin, s.p_m)
    _, _, yaw_ned = quat_to_euler_zyx(_q_ned(s.q_wxyz))
    hdg = int(round(math.degrees(yaw_ned) * 100.0)) % 36000
    ve, vn, vu = s.v_mps
    return _M.MAVLink_global_position_int_message(
        _ms(s.t_s), int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000.0)),
        int(round(s.p_m[2] * 1000.0)), int(round(vn * 100)), int(round(ve * 100)),
        int(round(-vu * 100)), hdg,
    )


def _voltage_mv(ctx: TelemetryContext) -> int:
    return 4200 * ctx.battery_cells


def _sys_status(s: Snapshot, ctx: TelemetryContext) -> mavlink2.MAVLink_message:
    c = s.commander
    health = SENSORS_PRESENT
    if c.healthy and not c.terminated:
        health |= _M.MAV_SYS_STATUS_PREARM_CHECK  # MAVSDK's "armable"
    if c.geofence_breached:
        health &= ~_M.MAV_SYS_STATUS_GEOFENCE
    present = SENSORS_PRESENT | _M.MAV_SYS_STATUS_PREARM_CHECK
    return _M.MAVLink_sys_status_message(
        present, present, health, 100, min(_voltage_mv(ctx), _UINT16_MAX - 1), -1, 100,
        0, 0, 0, 0, 0, 0,
    )


def landed_state_message(on_ground: bool, taking_off: bool, landing: bool
                         ) -> mavlink2.MAVLink_extended_sys_state_message:
    """EXTENDED_SYS_STATE of a multicopter: on the ground (or disarmed), taking off, landing
    or in the air, in that order of precedence."""
    if on_ground:
        state = _M.MAV_LANDED_STATE_ON_GROUND
    elif taking_off:
        state = _M.MAV_LANDED_STATE_TAKEOFF
    elif landing:
        state = _M.MAV_LANDED_STATE_LANDING
    else:
        state = _M.MAV_LANDED_STATE_IN_AIR
    return _M.MAVLink_extended_sys_state_message(_M.MAV_VTOL_STATE_UNDEFINED, state)


def _extended_sys_state(s: Snapshot, ctx: TelemetryContext) -> mavlink2.MAVLink_message:
    c = s.commander
    return landed_state_message(
        c.landed or not c.armed, c.mode is FlightMode.TAKEOFF,
        c.mode is FlightMode.LAND or (c.mode is FlightMode.RTL and c.rtl_descending))


def _origin_int(ctx: TelemetryContext) -> tuple[int, int, int]:
    o = ctx.origin
    return int(round(o.lat_deg * 1e7)), int(round(o.lon_deg * 1e7)), int(round(o.alt_m * 1000))


def _home_position(s: Snapshot, ctx: TelemetryContext) -> mavlink2.MAVLink_message:
    lat, lon, alt = _origin_int(ctx)
    return _M.MAVLink_home_position_message(
        lat, lon, alt, 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
        int(s.t_s * 1e6),
    )


def _gps_global_origin(s: Snapshot, ctx: TelemetryContext) -> mavlink2.MAVLink_message:
    lat, lon, alt = _origin_int(ctx)
    return _M.MAVLink_gps_global_origin_message(lat, lon, alt, int(s.t_s * 1e6))


def _battery_status(s: Snapshot, ctx: TelemetryContext) -> mavlink2.MAVLink_message:
    cells = [4200] * min(ctx.battery_cells, 10) + [_UINT16_MAX] * (10 - min(ctx.battery_cells, 10))
    return _M.MAVLink_battery_status_message(
        0, _M.MAV_BATTERY_FUNCTION_ALL, _M.MAV_BATTERY_TYPE_LIPO, _INT16_MAX, cells, -1, -1, -1,
        100, 0, _M.MAV_BATTERY_CHARGE_STATE_OK, [0, 0, 0, 0], 0, 0,
    )


def _system_time(s: Snapshot, ctx: TelemetryContext) -> mavlink2.MAVLink_message:
    return _M.MAVLink_system_time_message(
        int((ctx.unix_time_at_boot_s + s.t_s) * 1e6), _ms(s.t_s)
    )


def _attitude_target(s: Snapshot, ctx: TelemetryContext) -> mavlink2.MAVLink_message:
    tg = s.target
    p, q, r = (float(c) for c in flu_to_frd(np.asarray(tg.body_rates_radps)))
    return _M.MAVLink_attitude_target_message(
        _ms(s.t_s), tg.type_mask, _q_ned(tg.q_wxyz), p, q, r, tg.thrust_norm
    )


def _timesync(s: Snapshot, ctx: TelemetryContext) -> mavlink2.MAVLink_message:
    # A request (tc1 = 0) stamped with the vehicle clock in ns, as PX4's Timesync sends.
    return _M.MAVLink_timesync_message(0, int(s.t_s * 1e9))


BUILDERS: dict[str, Callable[[Snapshot, TelemetryContext], mavlink2.MAVLink_message]] = {
    "HEARTBEAT": heartbeat,
    "ATTITUDE": _attitude,
    "ATTITUDE_QUATERNION": _attitude_quaternion,
    "LOCAL_POSITION_NED": _local_position_ned,
    "GLOBAL_POSITION_INT": _global_position_int,
    "SYS_STATUS": _sys_status,
    "EXTENDED_SYS_STATE": _extended_sys_state,
    "HOME_POSITION": _home_position,
    "BATTERY_STATUS": _battery_status,
    "SYSTEM_TIME": _system_time,
    "ATTITUDE_TARGET": _attitude_target,
    "TIMESYNC": _timesync,
    "GPS_GLOBAL_ORIGIN": _gps_global_origin,
}
"""Stream name -> builder; the names are the keys of ``mavlink_io.DEFAULT_STREAM_RATES_HZ``."""


def autopilot_version(ctx: TelemetryContext) -> mavlink2.MAVLink_autopilot_version_message:
    """AUTOPILOT_VERSION: PX4 v1.14 personality, capabilities MAVSDK looks for.

    ``flight_custom_version`` carries ``b"giveway"`` where PX4 puts its git hash, so a log
    shows this is the bench vehicle, not a PX4 build.
    """
    custom = list(b"giveway\x00")
    return _M.MAVLink_autopilot_version_message(
        CAPABILITIES, PX4_FLIGHT_SW_VERSION, 0, 0, 0, custom, [0] * 8, [0] * 8, 0, 0,
        0x6769766577610000 | ctx.sysid, [0] * 18,
    )


#: Characters in one STATUSTEXT's ``text`` field.
STATUSTEXT_CHUNK = 50


def statustext(severity: int, text: str) -> mavlink2.MAVLink_statustext_message:
    """One STATUSTEXT of at most 50 ASCII characters (``id`` 0: the only chunk)."""
    data = text.encode("ascii", "replace")
    if len(data) > STATUSTEXT_CHUNK:
        raise ValueError(f"statustext of {len(data)} characters: send it with "
                         f"statustext_chunks")
    return _M.MAVLink_statustext_message(int(severity), data, 0, 0)


def statustext_chunks(severity: int, text: str, msg_id: int
                      ) -> list[mavlink2.MAVLink_statustext_message]:
    """STATUSTEXT of any length, as PX4's STATUSTEXT stream sends it.

    Up to 50 characters: one message with ``id`` 0 (the MAVLink "only chunk" value).
    Longer: 50-character chunks sharing ``msg_id`` (1..65535) with ``chunk_seq`` 0, 1, ...;
    the receiver knows the end by a chunk shorter than 50 characters (NUL-terminated), so a
    text of an exact multiple of 50 gets an empty last chunk.
    """
    data = text.encode("ascii", "replace")
    if len(data) <= STATUSTEXT_CHUNK:
        return [statustext(severity, text)]
    if not 1 <= msg_id <= 0xFFFF:
        raise ValueError(f"msg_id of a chunked STATUSTEXT must be in 1..65535, got {msg_id}")
    parts = [data[i:i + STATUSTEXT_CHUNK] for i in range(0, len(data), STATUSTEXT_CHUNK)]
    if len(parts[-1]) == STATUSTEXT_CHUNK:
        parts.append(b"")
    return [_M.MAVLink_statustext_message(int(severity), part, msg_id, seq)
            for seq, part in enumerate(parts)]
