"""What a companion sends a PX4 rover: velocity setpoints, not attitude (pure).

PX4's rover offboard (``docs/en/flight_modes/offboard.md``, MAVLink section "Rover") drives
SET_POSITION_TARGET_LOCAL_NED velocities ``vx, vy`` and takes a differential rover's heading
from their direction; ``z`` and the accelerations are ignored and SET_ATTITUDE_TARGET is not
supported. OFFBOARD engages only after the setpoint stream has run at >= 2 Hz for more than
a second: :data:`ROVER_PRESTREAM_S` is the companion's margin over that rule.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from onboard.autopilot.translate import AUTOPILOT_COMPID, AttitudeTarget, attitude_target_message

__all__ = ["VELOCITY_TYPE_MASK", "ROVER_PRESTREAM_S", "VelocityTarget", "velocity_target",
           "velocity_target_message", "setpoint_message"]

#: SET_POSITION_TARGET_LOCAL_NED type_mask for "velocity only": position (1|2|4),
#: acceleration (64|128|256), yaw (1024) and yaw rate (2048) ignored.
VELOCITY_TYPE_MASK = 1 | 2 | 4 | 64 | 128 | 256 | 1024 | 2048
#: Setpoints stream this long before the OFFBOARD request: PX4 wants > 1 s at >= 2 Hz, and
#: the first setpoint may reach the vehicle up to a link delay after the companion sent it.
ROVER_PRESTREAM_S = 1.5


@dataclass(frozen=True, slots=True)
class VelocityTarget:
    """Fields of SET_POSITION_TARGET_LOCAL_NED (#84) for a rover, in MAVLink's NED.

    ``v_ned_mps`` (2,) is north, east [m/s]; ``clamped`` says a non-finite request was
    replaced by standing still.
    """

    v_ned_mps: np.ndarray
    clamped: bool = False
    type_mask: int = VELOCITY_TYPE_MASK


def velocity_target(v_enu_mps: np.ndarray) -> VelocityTarget:
    """A horizontal velocity (ENU, only east and north are read) as the wire's NED fields.

    A non-finite velocity becomes zero (stand still) and is flagged: a NaN on the wire
    would leave the rover on its last setpoint.
    """
    v = np.asarray(v_enu_mps, dtype=float)
    east, north = float(v[0]), float(v[1])
    if not (math.isfinite(east) and math.isfinite(north)):
        return VelocityTarget(np.zeros(2), clamped=True)
    return VelocityTarget(np.array([north, east]))


def velocity_target_message(time_boot_ms: int, sysid: int,
                            target: VelocityTarget) -> mavlink.MAVLink_message:
    """SET_POSITION_TARGET_LOCAL_NED (MAV_FRAME_LOCAL_NED) to the autopilot of ``sysid``."""
    vn, ve = (float(c) for c in target.v_ned_mps)
    return mavlink.MAVLink_set_position_target_local_ned_message(
        time_boot_ms & 0xFFFFFFFF, sysid, AUTOPILOT_COMPID, mavlink.MAV_FRAME_LOCAL_NED,
        target.type_mask, 0.0, 0.0, 0.0, vn, ve, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


def setpoint_message(time_boot_ms: int, sysid: int, target: AttitudeTarget | VelocityTarget
                     ) -> mavlink.MAVLink_message:
    """The message a core setpoint goes out as: SET_ATTITUDE_TARGET for a multicopter,
    SET_POSITION_TARGET_LOCAL_NED velocity for a rover."""
    if isinstance(target, VelocityTarget):
        return velocity_target_message(time_boot_ms, sysid, target)
    return attitude_target_message(time_boot_ms, sysid, target)
