"""This project's rotor-level command over MAVLink (a project convention, not PX4's).

PX4 removed SET_ACTUATOR_CONTROL_TARGET (#139) in v1.14 and MAVLink common has no message
that sets rotor speeds, so a bench vehicle that takes rotor commands needs a convention of
its own. This is it, and only ``giveway sim-bridge`` understands it; sending it to a real
PX4 or ArduPilot does nothing (they drop #139) and nothing here claims otherwise.

The message is MAVLink common SET_ACTUATOR_CONTROL_TARGET (#139), unchanged on the wire
(CRC extra and field layout of common.xml), used with these project rules:

=================  ===========================================================
field              meaning in this convention
=================  ===========================================================
``group_mlx``      :data:`ROTOR_GROUP` (200). PX4 used groups 0..3 for normalised
                   control groups; 200 marks "rotor speeds" so a receiver never
                   mistakes the two. Any other group is not a rotor command.
``target_system``  the vehicle's sysid; ``target_component`` 1 (autopilot) or 0.
``time_usec``      sender clock (us), informational.
``controls[0:4]``  rotor speed commands in **rad/s** (not the common.xml -1..1
                   range), rotors numbered as PX4's quad-X mixer and
                   ``onboard.control.vehicle`` (1 front-right CCW, 2 rear-left CCW,
                   3 front-left CW, 4 rear-right CW). Finite, 0 <= n <= 1e5.
``controls[4:8]``  0.
=================  ===========================================================

Like any offboard setpoint it counts as proof of life for COM_OF_LOSS_T and acts only in
OFFBOARD; the vehicle applies its rotor limits (thesis (1.9)) and motor lag.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink2

__all__ = [
    "ROTOR_COMMAND_MSG_ID",
    "ROTOR_GROUP",
    "ROTOR_RADPS_MAX",
    "RotorCommandMessage",
    "rotor_command_message",
    "decode_rotor_command",
]

ROTOR_COMMAND_MSG_ID = mavlink2.MAVLINK_MSG_ID_SET_ACTUATOR_CONTROL_TARGET  # 139
ROTOR_GROUP = 200
ROTOR_RADPS_MAX = 1e5  # a sanity bound (about 1e6 rpm): catches rpm-for-rad/s slips only


@dataclass(frozen=True, slots=True)
class RotorCommandMessage:
    """A decoded rotor command: ``rotor_radps`` (4,) rad/s for rotors 1..4, sender time (us)."""

    target_system: int
    target_component: int
    time_usec: int
    rotor_radps: tuple[float, float, float, float]


def _check_rotors(rotor_radps: Sequence[float]) -> tuple[float, float, float, float]:
    values = tuple(float(x) for x in rotor_radps)
    if len(values) != 4:
        raise ValueError(f"rotor_radps must have 4 entries (rotors 1..4), got {len(values)}")
    for i, x in enumerate(values):
        if not (math.isfinite(x) and 0.0 <= x <= ROTOR_RADPS_MAX):
            raise ValueError(f"rotor_radps[{i}] must be finite in [0, {ROTOR_RADPS_MAX}], got {x}")
    return values  # type: ignore[return-value]


def rotor_command_message(
    target_system: int, rotor_radps: Sequence[float], time_usec: int = 0, target_component: int = 1
) -> mavlink2.MAVLink_set_actuator_control_target_message:
    """Build the rotor command for vehicle ``target_system``.

    Parameters
    ----------
    target_system : int
        Vehicle sysid, 1..254.
    rotor_radps : sequence of 4 float
        Rotor speed commands (rad/s), rotors 1..4.
    time_usec : int
        Sender time (us).
    target_component : int
        1 (autopilot, default) or 0 (broadcast).

    Returns
    -------
    MAVLink_set_actuator_control_target_message
        Ready for ``MAVLink.send`` / ``.pack``.
    """
    if not 1 <= int(target_system) <= 254:
        raise ValueError(f"target_system must be in 1..254, got {target_system}")
    if target_component not in (0, 1):
        raise ValueError(f"target_component must be 0 or 1, got {target_component}")
    rotors = _check_rotors(rotor_radps)
    return mavlink2.MAVLink_set_actuator_control_target_message(
        int(time_usec), ROTOR_GROUP, int(target_system), int(target_component),
        list(rotors) + [0.0, 0.0, 0.0, 0.0],
    )


def decode_rotor_command(msg: object) -> RotorCommandMessage | None:
    """The rotor command carried by ``msg``, or ``None`` if ``msg`` is not one.

    Raises
    ------
    ValueError
        ``msg`` is a rotor command (#139 with group 200) with invalid speeds.
    """
    if getattr(msg, "id", None) != ROTOR_COMMAND_MSG_ID or msg.group_mlx != ROTOR_GROUP:
        return None
    return RotorCommandMessage(
        int(msg.target_system),
        int(msg.target_component),
        int(msg.time_usec),
        _check_rotors(msg.controls[:4]),
    )
