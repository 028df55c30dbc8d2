"""ArduCopter facts the companion needs (pure): mode numbers and the parameters it requires.

ArduCopter's HEARTBEAT ``custom_mode`` is the mode number itself and MAV_CMD_DO_SET_MODE
takes it in p2 (p1 = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED). The companion flies attitude
setpoints in GUIDED_NOGPS (20), which needs no position estimate, and lands in LAND (9).
Parameters travel C-cast (PARAM_SET's ``param_value`` is the value as a float, not PX4's
bytes). GUID_OPTIONS bit 3 (8) makes SET_ATTITUDE_TARGET's thrust a thrust; without it
ArduCopter reads it as a climb-rate demand (0.5 = hold), and the 2-DOF controller's
collective thrust would become a climb rate: the supervisor sets and confirms it before
selecting the mode (docs/deploy.md, ArduPilot section).
"""

from __future__ import annotations

__all__ = [
    "COPTER_MODES",
    "COPTER_GUIDED_NOGPS",
    "COPTER_LAND",
    "GUID_OPTIONS_THRUST",
    "REQUIRED_COPTER_PARAMS",
    "decode_copter_mode",
]

COPTER_MODES = {0: "STABILIZE", 1: "ACRO", 2: "ALT_HOLD", 3: "AUTO", 4: "GUIDED", 5: "LOITER",
                6: "RTL", 7: "CIRCLE", 9: "LAND", 11: "DRIFT", 13: "SPORT", 14: "FLIP",
                15: "AUTOTUNE", 16: "POSHOLD", 17: "BRAKE", 18: "THROW", 19: "AVOID_ADSB",
                20: "GUIDED_NOGPS", 21: "SMART_RTL", 22: "FLOWHOLD", 23: "FOLLOW",
                24: "ZIGZAG", 25: "SYSTEMID", 26: "AUTOROTATE", 27: "AUTO_RTL", 28: "TURTLE"}
COPTER_GUIDED_NOGPS = 20
COPTER_LAND = 9
GUID_OPTIONS_THRUST = 8
#: (name, value, MAV_PARAM_TYPE) the companion sets and reads back before it flies.
REQUIRED_COPTER_PARAMS = (("GUID_OPTIONS", GUID_OPTIONS_THRUST, 6),)


def decode_copter_mode(custom_mode: int) -> str:
    """Name of an ArduCopter mode number; ``UNKNOWN(n)`` for one this table lacks."""
    return COPTER_MODES.get(int(custom_mode), f"UNKNOWN({int(custom_mode)})")
