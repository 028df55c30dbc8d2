"""The PX4 parameters of the sim_bridge vehicle: definitions, an immutable store, wire packing.

PX4 keeps parameters as INT32 or REAL32 and puts both into the ``float param_value`` of
PARAM_VALUE / PARAM_SET *bytewise* (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE): an
INT32 travels as the float whose four bytes are the integer's little-endian bytes, not as
its numeric value. :func:`pack_param` / :func:`unpack_param` do that at the wire edge.

Defaults and ranges are PX4's (v1.14 parameter reference) except where the bench vehicle
differs, which is said per parameter. The store is a frozen value: ``store.set(...)``
returns a new store, so the shell swaps it atomically and tests compare values.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field

from sim_bridge.px4.modes import CommanderConfig

__all__ = [
    "MAV_PARAM_TYPE_INT8",
    "MAV_PARAM_TYPE_INT16",
    "MAV_PARAM_TYPE_INT32",
    "MAV_PARAM_TYPE_REAL32",
    "ParamDef",
    "ParamStore",
    "PX4_PARAM_DEFS",
    "DEPLOY_PARAMS",
    "INTEGER_PARAM_TYPES",
    "default_store",
    "px4_param_store",
    "pack_param",
    "unpack_param",
    "commander_config",
]

MAV_PARAM_TYPE_INT8 = 2
MAV_PARAM_TYPE_INT16 = 4
MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9
# ArduPilot also keeps INT8/INT16 parameters (AP_Int8/AP_Int16); PX4 only INT32 and REAL32.
INTEGER_PARAM_TYPES = frozenset({MAV_PARAM_TYPE_INT8, MAV_PARAM_TYPE_INT16, MAV_PARAM_TYPE_INT32})
_TYPE_NAMES = {MAV_PARAM_TYPE_INT8: "INT8", MAV_PARAM_TYPE_INT16: "INT16",
               MAV_PARAM_TYPE_INT32: "INT32", MAV_PARAM_TYPE_REAL32: "REAL32"}
_F32 = struct.Struct("<f")
_I32 = struct.Struct("<i")


@dataclass(frozen=True, slots=True)
class ParamDef:
    """One parameter: name (<= 16 chars), MAV_PARAM_TYPE, default, allowed range, meaning."""

    name: str
    param_type: int
    default: float
    min_value: float
    max_value: float
    description: str

    def __post_init__(self) -> None:
        if not 0 < len(self.name) <= 16:
            raise ValueError(f"parameter name must have 1..16 characters, got {self.name!r}")
        if self.param_type not in INTEGER_PARAM_TYPES | {MAV_PARAM_TYPE_REAL32}:
            raise ValueError(f"{self.name}: param_type must be INT8 (2), INT16 (4), INT32 (6) "
                             f"or REAL32 (9)")
        if not self.min_value <= self.default <= self.max_value:
            raise ValueError(f"{self.name}: default {self.default} outside its range")


def _f(name: str, default: float, lo: float, hi: float, desc: str) -> ParamDef:
    return ParamDef(name, MAV_PARAM_TYPE_REAL32, default, lo, hi, desc)


def _i(name: str, default: int, lo: int, hi: int, desc: str) -> ParamDef:
    return ParamDef(name, MAV_PARAM_TYPE_INT32, default, lo, hi, desc)


PX4_PARAM_DEFS: tuple[ParamDef, ...] = (
    _i("MAV_SYS_ID", 1, 1, 254, "MAVLink system id (set from --sysid)"),
    _i("MAV_TYPE", 2, 2, 2, "MAV_TYPE: 2 quadrotor"),
    _f("COM_OF_LOSS_T", 1.0, 0.0, 60.0, "offboard setpoint timeout (s)"),
    _i("COM_OBL_RC_ACT", 0, 0, 7, "offboard loss action: 0 pos 1 alt 2 man 3 RTL 4 land "
       "5 hold 6 term 7 disarm"),
    _i("COM_DL_LOSS_T", 10, 5, 300, "data link (GCS heartbeat) timeout (s)"),
    # 4 is unused in PX4's NAV_DLL_ACT; commander_config treats it as 0 (disabled).
    _i("NAV_DLL_ACT", 0, 0, 6, "data link loss action: 0 off 1 hold 2 RTL 3 land 5 term 6 disarm"),
    _f("COM_DISARM_PRFLT", 10.0, -1.0, 20.0, "auto-disarm without takeoff (s, <= 0 off)"),
    _f("COM_DISARM_LAND", 2.0, -1.0, 20.0, "auto-disarm after landing (s, <= 0 off)"),
    _i("GF_ACTION", 2, 0, 5, "geofence action: 0 none 1 warn 2 hold 3 RTL 4 term 5 land"),
    _f("GF_MAX_HOR_DIST", 0.0, 0.0, 10000.0, "geofence horizontal radius from home (m, 0 off)"),
    _f("GF_MAX_VER_DIST", 0.0, 0.0, 10000.0, "geofence height above home (m, 0 off)"),
    _f("MIS_TAKEOFF_ALT", 2.5, 0.0, 80.0, "takeoff height above home (m)"),
    # Hover throttle: PX4's default is 0.5; here it is the vehicle's own value (the shell
    # overrides the default from the vehicle file), so position modes hover without learning.
    _f("MPC_THR_HOVER", 0.5, 0.1, 0.8, "hover thrust, normalised by the maximum"),
    _f("MPC_THR_MIN", 0.12, 0.05, 1.0, "minimum collective thrust in position modes"),
    _f("MPC_THR_MAX", 1.0, 0.0, 1.0, "maximum collective thrust in position modes"),
    _f("MPC_XY_P", 0.95, 0.0, 2.0, "horizontal position gain (1/s)"),
    _f("MPC_Z_P", 1.0, 0.0, 1.5, "vertical position gain (1/s)"),
    _f("MPC_XY_VEL_P_ACC", 1.8, 1.2, 5.0, "horizontal velocity gain (m/s^2 per m/s)"),
    _f("MPC_XY_VEL_I_ACC", 0.4, 0.0, 60.0, "horizontal velocity integral gain (1/s^2)"),
    _f("MPC_Z_VEL_P_ACC", 4.0, 2.0, 15.0, "vertical velocity gain (m/s^2 per m/s)"),
    _f("MPC_Z_VEL_I_ACC", 2.0, 0.2, 3.0, "vertical velocity integral gain (1/s^2)"),
    # PX4 allows 12 m/s; a bench vehicle that flies at most a few metres keeps it at 5.
    _f("MPC_XY_VEL_MAX", 5.0, 0.0, 20.0, "horizontal speed limit in position modes (m/s)"),
    _f("MPC_Z_VEL_MAX_UP", 3.0, 0.5, 8.0, "climb rate limit (m/s)"),
    _f("MPC_Z_VEL_MAX_DN", 1.5, 0.5, 4.0, "descent rate limit (m/s)"),
    _f("MPC_TKO_SPEED", 1.5, 1.0, 5.0, "takeoff climb rate (m/s)"),
    _f("MPC_LAND_SPEED", 0.7, 0.6, 3.0, "landing descent rate (m/s)"),
    _f("MPC_TILTMAX_AIR", 45.0, 20.0, 89.0, "tilt limit in position modes (deg)"),
    # External vision (params_external_vision.yaml). EV_CTRL 0 (PX4's default): the vehicle's
    # estimate is the truth, as if GNSS were perfect; bits 0/1 make it fuse mocap poses
    # (sim_bridge.px4.vision). PX4 needs a reboot after EV_DELAY; here it acts at once.
    _i("EKF2_EV_CTRL", 0, 0, 15, "external vision aiding: 1 hor pos 2 vert pos 4 vel 8 yaw"),
    _f("EKF2_EV_DELAY", 0.0, 0.0, 300.0, "vision delay relative to the IMU (ms)"),
    _i("EKF2_EV_NOISE_MD", 0, 0, 1, "vision noise: 0 message (params lower bound) 1 params"),
    _f("EKF2_EVP_NOISE", 0.1, 0.01, 10.0, "vision position noise (m)"),
    _f("EKF2_EVP_GATE", 5.0, 1.0, 100.0, "vision position innovation gate (SD)"),
    _i("EKF2_HGT_REF", 1, 0, 3, "height reference: 0 baro 1 GNSS 2 range 3 vision"),
    _i("EKF2_NOAID_TOUT", 5000000, 500000, 50000000,
       "time without aiding before the position is invalid (us)"),
)


DEPLOY_PARAMS: tuple[tuple[str, float], ...] = (
    ("COM_OF_LOSS_T", 0.5),
    ("COM_OBL_RC_ACT", 4),
    ("COM_DISARM_PRFLT", 10.0),
)
"""What docs/deploy.md section 2 sets on a companion-flown PX4 (offboard loss: land after
0.5 s): the bench vehicles fly with it, so the bench rehearses the flight's failsafes.
NAV_DLL_ACT stays at PX4's 0: without a ground station a GCS-heartbeat failsafe would be
armed by anyone's unsigned HEARTBEAT (PX4 accepts HEARTBEAT unsigned)."""


def _f32(x: float) -> float:
    """Round to the nearest float32, as PX4 stores a REAL32."""
    return _F32.unpack(_F32.pack(x))[0]


def pack_param(value: float, param_type: int) -> float:
    """Value -> the ``param_value`` float of PARAM_VALUE/PARAM_SET (PX4 bytewise encoding).

    Parameters
    ----------
    value : float
        The parameter's value (an integer for INT32).
    param_type : int
        MAV_PARAM_TYPE_INT32 (6) or MAV_PARAM_TYPE_REAL32 (9).
    """
    if param_type == MAV_PARAM_TYPE_INT32:
        return _F32.unpack(_I32.pack(int(value)))[0]
    if param_type == MAV_PARAM_TYPE_REAL32:
        return _f32(float(value))
    raise ValueError(f"param_type must be 6 (INT32) or 9 (REAL32), got {param_type}")


def unpack_param(wire: float, param_type: int) -> float:
    """Inverse of :func:`pack_param`: the ``param_value`` float -> the value (int for INT32)."""
    if param_type == MAV_PARAM_TYPE_INT32:
        return _I32.unpack(_F32.pack(wire))[0]
    if param_type == MAV_PARAM_TYPE_REAL32:
        return _f32(float(wire))
    raise ValueError(f"param_type must be 6 (INT32) or 9 (REAL32), got {param_type}")


@dataclass(frozen=True, slots=True)
class ParamStore:
    """Immutable parameter set: ``defs[i]`` has value ``values[i]`` (index = PARAM_VALUE index)."""

    defs: tuple[ParamDef, ...]
    values: tuple[float, ...]
    # name -> index, derived from defs (read at every control period: no linear search)
    _index: dict[str, int] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if len(self.defs) != len(self.values):
            raise ValueError("defs and values must have the same length")
        index = {d.name: i for i, d in enumerate(self.defs)}
        if len(index) != len(self.defs):
            raise ValueError("parameter names must be unique")
        object.__setattr__(self, "_index", index)

    def __len__(self) -> int:
        return len(self.defs)

    def index(self, name: str) -> int:
        """Index of ``name``; ``KeyError`` if there is no such parameter."""
        try:
            return self._index[name]
        except KeyError:
            raise KeyError(f"no parameter named {name!r}") from None

    def __getitem__(self, name: str) -> float:
        return self.values[self.index(name)]

    def set(self, name: str, value: float) -> ParamStore:
        """A store with ``name`` set to ``value``.

        Raises
        ------
        KeyError
            Unknown name.
        ValueError
            Value not finite, not an integer for an INT32, or outside ``[min, max]``.
        """
        i = self.index(name)
        d = self.defs[i]
        if not math.isfinite(value):
            raise ValueError(f"{name} must be finite, got {value}")
        if d.param_type in INTEGER_PARAM_TYPES:
            if value != int(value):
                raise ValueError(f"{name} is an integer ({_TYPE_NAMES[d.param_type]}), got {value}")
            value = int(value)
        else:
            value = _f32(float(value))
        if not d.min_value <= value <= d.max_value:
            raise ValueError(f"{name} must be in [{d.min_value}, {d.max_value}], got {value}")
        return ParamStore(self.defs, self.values[:i] + (value,) + self.values[i + 1 :])


def default_store(defs: tuple[ParamDef, ...]) -> ParamStore:
    """Every parameter of ``defs`` at its default (integers as int, REAL32 as float32)."""
    return ParamStore(defs, tuple(
        int(d.default) if d.param_type in INTEGER_PARAM_TYPES else _f32(d.default) for d in defs
    ))


def px4_param_store(sysid: int, hover_thrust: float) -> ParamStore:
    """The default store of a vehicle with MAVLink ``sysid`` and hover thrust (0.1..0.8)."""
    store = default_store(PX4_PARAM_DEFS)
    return store.set("MAV_SYS_ID", sysid).set("MPC_THR_HOVER", hover_thrust)


def commander_config(store: ParamStore) -> CommanderConfig:
    """The commander's view of the parameters (COM_*, NAV_DLL_ACT, GF_*)."""
    return CommanderConfig(
        # COM_OF_LOSS_T = 0 in PX4 means "immediately"; one 250 Hz period stands for that.
        offboard_loss_timeout_s=max(float(store["COM_OF_LOSS_T"]), 4e-3),
        offboard_loss_action=int(store["COM_OBL_RC_ACT"]),
        datalink_loss_timeout_s=float(store["COM_DL_LOSS_T"]),
        datalink_loss_action=int(store["NAV_DLL_ACT"]) if store["NAV_DLL_ACT"] != 4 else 0,
        disarm_preflight_s=float(store["COM_DISARM_PRFLT"]),
        disarm_land_s=float(store["COM_DISARM_LAND"]),
        geofence_action=int(store["GF_ACTION"]),
        geofence_max_hor_m=float(store["GF_MAX_HOR_DIST"]),
        geofence_max_ver_m=float(store["GF_MAX_VER_DIST"]),
    )
