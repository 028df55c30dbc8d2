"""ArduCopter-shaped HEARTBEAT, EXTENDED_SYS_STATE and AUTOPILOT_VERSION (pure).

The other streams are the shared builders of :mod:`sim_bridge.px4.telemetry` (they only
read the state fields both personalities have). HEARTBEAT is what pymavlink and MAVSDK
recognise ArduCopter by: ``autopilot`` MAV_AUTOPILOT_ARDUPILOTMEGA (3), ``type``
MAV_TYPE_QUADROTOR, ``custom_mode`` the mode number, ``base_mode`` as
``GCS_MAVLINK_Copter::base_mode()``.
"""

from __future__ import annotations

import math

from pymavlink.dialects.v20 import common as mavlink2

from sim_bridge.ardupilot.modes import CopterMode
from sim_bridge.px4.telemetry import (
    BUILDERS,
    Snapshot,
    TelemetryContext,
    landed_state_message,
)

__all__ = ["ARDUCOPTER_SW_VERSION", "COPTER_CAPABILITIES", "COPTER_BUILDERS",
           "copter_autopilot_version"]

_M = mavlink2
ARDUCOPTER_SW_VERSION = (4 << 24) | (5 << 16) | (7 << 8) | _M.FIRMWARE_VERSION_TYPE_OFFICIAL
COPTER_CAPABILITIES = (
    _M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | _M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | _M.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | _M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
    | _M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    | _M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
)
_GUIDED_FLAG_MODES = frozenset({CopterMode.AUTO, CopterMode.RTL, CopterMode.LOITER,
                                CopterMode.GUIDED, CopterMode.CIRCLE, CopterMode.POSHOLD,
                                CopterMode.BRAKE, CopterMode.SMART_RTL, CopterMode.FOLLOW,
                                CopterMode.AVOID_ADSB})


def _heartbeat(s: Snapshot, ctx: TelemetryContext) -> mavlink2.MAVLink_heartbeat_message:
    c = s.commander
    base = (_M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | _M.MAV_MODE_FLAG_STABILIZE_ENABLED
            | _M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED)
    if c.mode in _GUIDED_FLAG_MODES:
        base |= _M.MAV_MODE_FLAG_GUIDED_ENABLED
    if c.armed:
        base |= _M.MAV_MODE_FLAG_SAFETY_ARMED
    status = (_M.MAV_STATE_CRITICAL if c.failsafe else
              _M.MAV_STATE_ACTIVE if c.armed else _M.MAV_STATE_STANDBY)
    return _M.MAVLink_heartbeat_message(
        _M.MAV_TYPE_QUADROTOR, _M.MAV_AUTOPILOT_ARDUPILOTMEGA, base, int(c.mode), status, 3)


def _extended_sys_state(s: Snapshot, ctx: TelemetryContext) -> mavlink2.MAVLink_message:
    c = s.commander
    return landed_state_message(
        c.landed or not c.armed, math.isfinite(c.takeoff_alt_m),
        c.mode is CopterMode.LAND or (c.mode is CopterMode.RTL and c.rtl_descending))


COPTER_BUILDERS = {**BUILDERS, "HEARTBEAT": _heartbeat, "EXTENDED_SYS_STATE": _extended_sys_state}
"""The PX4 personality's builders with ArduCopter's HEARTBEAT and landed state."""


def copter_autopilot_version(ctx: TelemetryContext) -> mavlink2.MAVLink_autopilot_version_message:
    """AUTOPILOT_VERSION of an ArduCopter 4.5.7 with C-cast parameters; ``b"giveway"`` in the
    custom version says it is the bench vehicle."""
    return _M.MAVLink_autopilot_version_message(
        COPTER_CAPABILITIES, ARDUCOPTER_SW_VERSION, 0, 0, 0, list(b"giveway\x00"), [0] * 8,
        [0] * 8, 0, 0, 0x6769766577610000 | ctx.sysid, [0] * 18,
    )
