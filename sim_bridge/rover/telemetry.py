"""PX4-rover-shaped HEARTBEAT, EXTENDED_SYS_STATE and AUTOPILOT_VERSION (pure).

The other streams are the PX4 personality's builders (:mod:`sim_bridge.px4.telemetry`):
they read position, velocity, attitude and the commander, which a rover has too.

* HEARTBEAT ``type`` is MAV_TYPE_GROUND_ROVER (10), ``autopilot`` PX4, modes as PX4.
* EXTENDED_SYS_STATE follows PX4's RoverLandDetector, which calls a rover landed exactly
  when it is disarmed: ON_GROUND disarmed, IN_AIR armed (so MAVSDK's ``in_air`` is true
  while a rover is armed, as against a real PX4 rover).
* AUTOPILOT_VERSION leaves out MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET: a rover does not
  fly attitude setpoints.
"""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink2

from sim_bridge.px4.telemetry import (
    BUILDERS,
    CAPABILITIES,
    PX4_FLIGHT_SW_VERSION,
    Snapshot,
    TelemetryContext,
    heartbeat,
    landed_state_message,
)

__all__ = ["ROVER_BUILDERS", "ROVER_CAPABILITIES", "rover_autopilot_version"]

_M = mavlink2
ROVER_CAPABILITIES = CAPABILITIES & ~_M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET


def _heartbeat(s: Snapshot, ctx: TelemetryContext) -> mavlink2.MAVLink_heartbeat_message:
    msg = heartbeat(s, ctx)
    msg.type = _M.MAV_TYPE_GROUND_ROVER
    return msg


def _extended_sys_state(s: Snapshot, ctx: TelemetryContext) -> mavlink2.MAVLink_message:
    return landed_state_message(not s.commander.armed, False, False)


ROVER_BUILDERS = {**BUILDERS, "HEARTBEAT": _heartbeat, "EXTENDED_SYS_STATE": _extended_sys_state}
"""The PX4 personality's builders with the rover's HEARTBEAT and landed state."""


def rover_autopilot_version(ctx: TelemetryContext) -> mavlink2.MAVLink_autopilot_version_message:
    """AUTOPILOT_VERSION of the PX4 personality without the attitude-setpoint capability."""
    return _M.MAVLink_autopilot_version_message(
        ROVER_CAPABILITIES, PX4_FLIGHT_SW_VERSION, 0, 0, 0, list(b"giveway\x00"), [0] * 8,
        [0] * 8, 0, 0, 0x6769766577610000 | ctx.sysid, [0] * 18,
    )
