"""The ArduCopter parameters of the sim_bridge vehicle and their C-cast wire encoding.

ArduPilot puts every parameter into PARAM_VALUE's ``float param_value`` as the value cast
to float (``(float)value``, MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST), whatever its
type: an INT8 of 8 travels as 8.0. PX4 instead copies the integer's bytes
(:func:`sim_bridge.px4.params.pack_param`); a client that uses the wrong one reads 1.1e-44
for 8. Names, types, defaults and units are ArduCopter 4.5's (cm, cm/s, centidegrees
where ArduPilot uses them); ranges are the documented ones, and unlike ArduPilot (which
stores anything its type holds) the bench vehicle refuses a value outside them.

The store and the definitions are :class:`sim_bridge.px4.params.ParamStore` /
``ParamDef``: autopilot-neutral values, shared with the PX4 personality.
"""

from __future__ import annotations

import math
import struct

from sim_bridge.px4.control import ControlGains
from sim_bridge.px4.params import (
    INTEGER_PARAM_TYPES,
    MAV_PARAM_TYPE_INT8,
    MAV_PARAM_TYPE_INT16,
    MAV_PARAM_TYPE_INT32,
    MAV_PARAM_TYPE_REAL32,
    ParamDef,
    ParamStore,
    default_store,
)

__all__ = [
    "COPTER_PARAM_DEFS",
    "GUID_OPTIONS_THRUST",
    "COMPANION_PARAMS",
    "copter_param_store",
    "pack_c_cast",
    "unpack_c_cast",
    "copter_gains",
]

_F32 = struct.Struct("<f")
GUID_OPTIONS_THRUST = 8  # GUID_OPTIONS bit 3: "SetAttitudeTarget interprets Thrust As Thrust"


def _p(name: str, ptype: int, default: float, lo: float, hi: float, desc: str) -> ParamDef:
    return ParamDef(name, ptype, default, lo, hi, desc)


_I8, _I16, _I32, _F = (MAV_PARAM_TYPE_INT8, MAV_PARAM_TYPE_INT16, MAV_PARAM_TYPE_INT32,
                       MAV_PARAM_TYPE_REAL32)

COPTER_PARAM_DEFS: tuple[ParamDef, ...] = (
    _p("SYSID_THISMAV", _I16, 1, 1, 255, "MAVLink system id of this vehicle (set from --sysid)"),
    _p("SYSID_MYGCS", _I16, 255, 1, 255, "system id of the ground station whose HEARTBEAT "
       "keeps the GCS failsafe quiet"),
    _p("FS_GCS_ENABLE", _I8, 0, 0, 7, "GCS failsafe: 0 off, 1 RTL, 2 RTL (continue in AUTO), "
       "3 SmartRTL or RTL, 4 SmartRTL or LAND, 5 LAND, 6 DO_LAND_START or RTL, 7 BRAKE or LAND"),
    _p("FS_GCS_TIMEOUT", _F, 5.0, 2.0, 120.0, "GCS heartbeat timeout (s)"),
    _p("GUID_OPTIONS", _I32, 0, 0, 4095, "GUIDED options bitmask; bit 3 (8): SET_ATTITUDE_TARGET "
       "thrust is thrust, not a climb rate"),
    _p("GUID_TIMEOUT", _F, 3.0, 0.1, 5.0, "GUIDED attitude/velocity setpoint timeout (s): then "
       "level and hold altitude"),
    _p("DISARM_DELAY", _I8, 10, 0, 127, "auto-disarm after this long landed while armed "
       "(s, 0 off)"),
    _p("LAND_SPEED", _I16, 50, 30, 200, "LAND descent rate (cm/s)"),
    _p("RTL_ALT", _I32, 1500, 200, 300000, "RTL return altitude above home (cm)"),
    _p("WPNAV_SPEED", _F, 1000.0, 20.0, 2000.0, "horizontal speed limit in GUIDED/RTL (cm/s)"),
    _p("WPNAV_SPEED_UP", _F, 250.0, 10.0, 1000.0, "climb rate limit, and climb rate at thrust 1 "
       "without GUID_OPTIONS bit 3 (cm/s)"),
    _p("WPNAV_SPEED_DN", _F, 150.0, 10.0, 500.0, "descent rate limit, and descent rate at "
       "thrust 0 without GUID_OPTIONS bit 3 (cm/s)"),
    _p("ANGLE_MAX", _I16, 3000, 1000, 8000, "lean angle limit (centidegrees)"),
    # ArduPilot learns MOT_THST_HOVER in flight; the bench vehicle starts with its own value.
    _p("MOT_THST_HOVER", _F, 0.35, 0.125, 0.6875, "hover throttle (0..1)"),
    _p("MOT_SPIN_MIN", _F, 0.15, 0.0, 0.3, "lowest throttle in flight (0..1)"),
    _p("PSC_POSXY_P", _F, 1.0, 0.5, 2.0, "horizontal position gain (1/s)"),
    _p("PSC_VELXY_P", _F, 2.0, 0.1, 6.0, "horizontal velocity gain (1/s)"),
    _p("PSC_VELXY_I", _F, 1.0, 0.02, 1.0, "horizontal velocity integral gain (1/s^2)"),
    _p("PSC_POSZ_P", _F, 1.0, 1.0, 3.0, "vertical position gain (1/s)"),
    _p("PSC_VELZ_P", _F, 5.0, 1.0, 8.0, "vertical velocity gain (1/s)"),
    _p("PSC_VELZ_I", _F, 0.0, 0.0, 10.0, "vertical velocity integral gain (1/s^2)"),
)

COMPANION_PARAMS: tuple[tuple[str, float], ...] = (
    ("GUID_OPTIONS", GUID_OPTIONS_THRUST),
    ("GUID_TIMEOUT", 0.5),
)
"""What docs/deploy.md's ArduPilot section sets for a companion flying attitude setpoints:
thrust means thrust (the 2-DOF controller commands collective thrust), and a lost stream
levels the vehicle after 0.5 s rather than 3 s (as PX4's COM_OF_LOSS_T = 0.5)."""


def copter_param_store(sysid: int, hover_thrust: float) -> ParamStore:
    """Defaults of a vehicle with MAVLink ``sysid`` and hover throttle (clamped to the range)."""
    hover = min(max(float(hover_thrust), 0.125), 0.6875)
    return default_store(COPTER_PARAM_DEFS).set("SYSID_THISMAV", sysid).set(
        "MOT_THST_HOVER", hover)


def pack_c_cast(value: float, param_type: int) -> float:
    """Value -> ``param_value``: the value cast to float32, whatever the type (ArduPilot)."""
    if param_type not in INTEGER_PARAM_TYPES | {MAV_PARAM_TYPE_REAL32}:
        raise ValueError(f"param_type must be 2, 4, 6 or 9, got {param_type}")
    return _F32.unpack(_F32.pack(float(value)))[0]


def unpack_c_cast(wire: float, param_type: int) -> float:
    """``param_value`` -> value: integral floats of an integer type become ints; a
    fractional one stays a float so the store refuses it by name."""
    value = _F32.unpack(_F32.pack(float(wire)))[0]
    if param_type in INTEGER_PARAM_TYPES and math.isfinite(value) and value == int(value):
        return int(value)
    return value


def copter_gains(store: ParamStore) -> ControlGains:
    """The PSC_*/WPNAV_*/ANGLE_MAX/MOT_* parameters in the shared controller's SI units."""
    return ControlGains(
        xy_p=float(store["PSC_POSXY_P"]),
        z_p=float(store["PSC_POSZ_P"]),
        xy_vel_p=float(store["PSC_VELXY_P"]),
        xy_vel_i=float(store["PSC_VELXY_I"]),
        z_vel_p=float(store["PSC_VELZ_P"]),
        z_vel_i=float(store["PSC_VELZ_I"]),
        vel_max_xy_mps=float(store["WPNAV_SPEED"]) / 100.0,
        vel_max_up_mps=float(store["WPNAV_SPEED_UP"]) / 100.0,
        vel_max_dn_mps=float(store["WPNAV_SPEED_DN"]) / 100.0,
        tilt_max_rad=math.radians(float(store["ANGLE_MAX"]) / 100.0),
        thr_hover=float(store["MOT_THST_HOVER"]),
        thr_min=float(store["MOT_SPIN_MIN"]),
        thr_max=1.0,
    )
