"""Parameters of the PX4 rover personality: the commander's PX4 parameters plus the rover's.

The commander part (COM_*, NAV_DLL_ACT, GF_*) is :data:`sim_bridge.px4.params.PX4_PARAM_DEFS`
itself, taken by name, so both personalities share definitions and the bytewise packing.
The multicopter tuning (MPC_*, MIS_TAKEOFF_ALT) is left out: a rover has none of it.

Rover tuning follows PX4's differential-rover modules (v1.16 names; ``RD_TRANS_*`` from
``src/modules/rover_differential/module.yaml``): ``RO_SPEED_LIM`` caps the speed,
``RO_ACCEL_LIM`` / ``RO_DECEL_LIM`` slew it, ``RO_YAW_P`` turns heading error into a yaw
rate capped by ``RO_YAW_RATE_LIM``, and the rover spot-turns (speed 0) while the heading
error exceeds ``RD_TRANS_DRV_TRN`` until it is back under ``RD_TRANS_TRN_DRV``.
"""

from __future__ import annotations

from sim_bridge.px4.params import (
    MAV_PARAM_TYPE_INT32,
    MAV_PARAM_TYPE_REAL32,
    PX4_PARAM_DEFS,
    ParamDef,
    ParamStore,
    default_store,
)

__all__ = ["ROVER_PARAM_DEFS", "ROVER_DEPLOY_PARAMS", "rover_param_store"]

_SHARED = ("MAV_SYS_ID", "COM_OF_LOSS_T", "COM_OBL_RC_ACT", "COM_DL_LOSS_T", "NAV_DLL_ACT",
           "COM_DISARM_PRFLT", "COM_DISARM_LAND", "GF_ACTION", "GF_MAX_HOR_DIST",
           "GF_MAX_VER_DIST")
_BY_NAME = {d.name: d for d in PX4_PARAM_DEFS}

ROVER_PARAM_DEFS: tuple[ParamDef, ...] = (
    *(_BY_NAME[n] for n in _SHARED),
    ParamDef("MAV_TYPE", MAV_PARAM_TYPE_INT32, 10, 10, 10, "MAV_TYPE: 10 ground rover"),
    ParamDef("RO_SPEED_LIM", MAV_PARAM_TYPE_REAL32, 1.0, 0.0, 100.0,
             "speed limit of the velocity controller (m/s)"),
    ParamDef("RO_ACCEL_LIM", MAV_PARAM_TYPE_REAL32, 1.0, 0.0, 100.0,
             "speed setpoint slew when speeding up (m/s^2, 0 off)"),
    ParamDef("RO_DECEL_LIM", MAV_PARAM_TYPE_REAL32, 2.0, 0.0, 100.0,
             "speed setpoint slew when slowing down (m/s^2, 0 off)"),
    ParamDef("RO_YAW_P", MAV_PARAM_TYPE_REAL32, 1.0, 0.0, 100.0,
             "yaw rate per heading error (1/s)"),
    ParamDef("RO_YAW_RATE_LIM", MAV_PARAM_TYPE_REAL32, 90.0, 0.0, 10000.0,
             "yaw rate limit (deg/s)"),
    ParamDef("RD_TRANS_DRV_TRN", MAV_PARAM_TYPE_REAL32, 0.174533, 0.001, 3.14159,
             "heading error that stops driving and turns on the spot (rad)"),
    ParamDef("RD_TRANS_TRN_DRV", MAV_PARAM_TYPE_REAL32, 0.0872665, 0.001, 3.14159,
             "heading error under which a spot turn drives on (rad)"),
    ParamDef("RO_POS_P", MAV_PARAM_TYPE_REAL32, 1.0, 0.0, 100.0,
             "speed per metre of distance to a position setpoint (1/s)"),
    ParamDef("NAV_ACC_RAD", MAV_PARAM_TYPE_REAL32, 0.1, 0.05, 200.0,
             "acceptance radius of position setpoints and RTL (m)"),
)

ROVER_DEPLOY_PARAMS: tuple[tuple[str, float], ...] = (
    ("COM_OF_LOSS_T", 0.5),
    ("COM_OBL_RC_ACT", 5),
    ("COM_DISARM_PRFLT", 10.0),
    ("RO_YAW_P", 10.0),
    ("RO_YAW_RATE_LIM", 180.0),
    ("RO_SPEED_LIM", 1.0),
)
"""What docs/deploy.md's rover section sets on a companion-driven PX4 rover: offboard loss
after 0.5 s goes to HOLD (5; LAND, the multicopter's choice, does not exist for rovers), and
a heading loop that keeps the heading error of a turning velocity setpoint under
RD_TRANS_DRV_TRN (at gain 1 a 0.3 rad/s turn lags 0.3 rad and the rover would stop to spot
turn every few steps) and turns as fast as small robots' wheels allow (a TurtleBot3 Burger's
2.75 rad/s = 158 deg/s). The bench rovers drive with it."""


def rover_param_store(sysid: int) -> ParamStore:
    """The default store of a rover with MAVLink ``sysid``."""
    return default_store(ROVER_PARAM_DEFS).set("MAV_SYS_ID", sysid)
