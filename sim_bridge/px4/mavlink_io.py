"""The wire edge of the sim_bridge vehicle: framing, stream schedule, geodesy, setpoint decoding.

All pure. The socket shell hands each UDP datagram to :func:`split_frames` (one datagram
is parsed on its own, so a truncated or garbage datagram can never poison the next one),
asks :func:`due_streams` which telemetry to send at time ``t`` and converts the NED/FRD
setpoints of the wire into the ENU/FLU types of ``sim_bridge.px4.control``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from onboard.control.frames import frd_to_flu, quat_ned_frd_to_enu_flu, yaw_ned_to_enu
from sim_bridge.px4.control import AttitudeSetpoint, PositionSetpoint

__all__ = [
    "MAVLINK_V1_MAGIC",
    "MAVLINK_V2_MAGIC",
    "split_frames",
    "split_stream",
    "DEFAULT_STREAM_RATES_HZ",
    "StreamSchedule",
    "default_schedule",
    "due_streams",
    "with_interval",
    "GeoOrigin",
    "enu_to_lla",
    "lla_to_enu",
    "attitude_setpoint_from_wire",
    "position_setpoint_from_wire",
]

MAVLINK_V1_MAGIC = 0xFE
MAVLINK_V2_MAGIC = 0xFD
_V1_OVERHEAD = 8  # 6 header + 2 CRC
_V2_OVERHEAD = 12  # 10 header + 2 CRC
_V2_SIGNATURE_LEN = 13
_IFLAG_SIGNED = 0x01


def split_frames(data: bytes) -> tuple[list[bytearray], int]:
    """Cut one datagram into candidate MAVLink frames by magic byte and length field.

    No CRC or signature check here (``MAVLink.decode`` does that); this only finds where
    frames start and end, skipping bytes that cannot start one.

    Parameters
    ----------
    data : bytes
        One UDP datagram.

    Returns
    -------
    (frames, skipped)
        Candidate frames in order, and how many bytes were skipped as garbage (including a
        truncated frame at the end).
    """
    frames, skipped, tail = split_stream(data)
    return frames, skipped + len(data) - tail


def split_stream(data: bytes) -> tuple[list[bytearray], int, int]:
    """:func:`split_frames` for a byte stream (TCP), where a frame may continue in the next
    read: returns ``(frames, skipped, tail)`` with ``data[tail:]`` the unfinished frame at
    the end (``tail == len(data)`` when there is none), to be kept for the next read.
    """
    frames: list[bytearray] = []
    skipped = 0
    i, n = 0, len(data)
    while i < n:
        magic = data[i]
        if magic == MAVLINK_V2_MAGIC and i + 3 <= n:
            length = _V2_OVERHEAD + data[i + 1]
            if data[i + 2] & _IFLAG_SIGNED:
                length += _V2_SIGNATURE_LEN
        elif magic == MAVLINK_V1_MAGIC and i + 2 <= n:
            length = _V1_OVERHEAD + data[i + 1]
        elif magic in (MAVLINK_V1_MAGIC, MAVLINK_V2_MAGIC):
            break  # a header cut short: the rest of it is in the next read
        else:
            i += 1
            skipped += 1
            continue
        if i + length > n:
            break
        frames.append(bytearray(data[i : i + length]))
        i += length
    return frames, skipped, i


# PX4's onboard-link stream rates (mavlink_main.cpp, MAVLINK_MODE_ONBOARD), Hz. HEARTBEAT 1 Hz.
DEFAULT_STREAM_RATES_HZ: dict[str, float] = {
    "HEARTBEAT": 1.0,
    "ATTITUDE": 100.0,
    "ATTITUDE_QUATERNION": 50.0,
    "LOCAL_POSITION_NED": 30.0,
    "GLOBAL_POSITION_INT": 50.0,
    "SYS_STATUS": 5.0,
    "EXTENDED_SYS_STATE": 5.0,
    "HOME_POSITION": 0.5,
    "BATTERY_STATUS": 0.5,
    "SYSTEM_TIME": 1.0,
    "ATTITUDE_TARGET": 10.0,
    "TIMESYNC": 10.0,
    "GPS_GLOBAL_ORIGIN": 0.1,
}


@dataclass(frozen=True, slots=True)
class StreamSchedule:
    """Telemetry streams: ``names[i]`` is sent every ``intervals_s[i]`` (inf = off), next at
    ``next_due_s[i]`` (s, vehicle clock). ``defaults_s`` restores an interval of 0 (MAVLink
    "default rate")."""

    names: tuple[str, ...]
    intervals_s: tuple[float, ...]
    next_due_s: tuple[float, ...]
    defaults_s: tuple[float, ...]

    def interval_s(self, name: str) -> float:
        """Current interval of stream ``name`` (s; inf when disabled)."""
        return self.intervals_s[self.names.index(name)]


def default_schedule(t0: float = 0.0, rates_hz: dict[str, float] | None = None) -> StreamSchedule:
    """Every stream at its PX4 rate, the first message of each due at ``t0`` (s)."""
    rates = DEFAULT_STREAM_RATES_HZ if rates_hz is None else rates_hz
    for name, hz in rates.items():
        if not hz > 0:
            raise ValueError(f"rate of {name} must be > 0 Hz, got {hz}")
    names = tuple(rates)
    intervals = tuple(1.0 / rates[n] for n in names)
    return StreamSchedule(names, intervals, (t0,) * len(names), intervals)


def due_streams(schedule: StreamSchedule, t: float) -> tuple[StreamSchedule, tuple[str, ...]]:
    """Streams due at ``t`` and the schedule advanced past them.

    A stream that fell more than one interval behind (the shell was descheduled) restarts
    from ``t`` instead of sending a burst: a late telemetry message is worth less than the
    next one.
    """
    names: list[str] = []
    nxt = list(schedule.next_due_s)
    for i, due in enumerate(nxt):
        if due <= t:
            names.append(schedule.names[i])
            due += schedule.intervals_s[i]
            nxt[i] = due if due > t else t + schedule.intervals_s[i]
    if not names:
        return schedule, ()
    return StreamSchedule(schedule.names, schedule.intervals_s, tuple(nxt), schedule.defaults_s), (
        tuple(names)
    )


def with_interval(schedule: StreamSchedule, name: str, interval_us: float, t: float
                  ) -> StreamSchedule:
    """SET_MESSAGE_INTERVAL semantics: ``interval_us`` -1 disables, 0 restores the default,
    > 0 sets the interval (us); the next message is due at ``t + interval``.

    Raises
    ------
    KeyError
        ``name`` is not a stream of this vehicle.
    ValueError
        ``interval_us`` is not -1, 0 or positive finite.
    """
    i = schedule.names.index(name) if name in schedule.names else -1
    if i < 0:
        raise KeyError(f"{name} is not a telemetry stream of this vehicle")
    if interval_us == -1:
        interval = math.inf
    elif interval_us == 0:
        interval = schedule.defaults_s[i]
    elif math.isfinite(interval_us) and interval_us > 0:
        interval = interval_us * 1e-6
    else:
        raise ValueError(f"interval_us must be -1, 0 or > 0, got {interval_us}")
    intervals = list(schedule.intervals_s)
    nxt = list(schedule.next_due_s)
    intervals[i] = interval
    nxt[i] = t + interval
    return StreamSchedule(schedule.names, tuple(intervals), tuple(nxt), schedule.defaults_s)


# --- geodesy --------------------------------------------------------------------------------
_WGS84_A_M = 6378137.0
_WGS84_E2 = 6.69437999014e-3


@dataclass(frozen=True, slots=True)
class GeoOrigin:
    """Geodetic origin of an ENU frame: latitude/longitude (deg, WGS84), altitude AMSL (m)."""

    lat_deg: float
    lon_deg: float
    alt_m: float

    def __post_init__(self) -> None:
        if not -90.0 < self.lat_deg < 90.0:
            raise ValueError(f"lat_deg must be in (-90, 90), got {self.lat_deg}")
        if not -180.0 <= self.lon_deg <= 180.0:
            raise ValueError(f"lon_deg must be in [-180, 180], got {self.lon_deg}")
        if not -500.0 <= self.alt_m <= 10000.0:
            raise ValueError(f"alt_m must be in [-500, 10000], got {self.alt_m}")

    def radii_m(self) -> tuple[float, float]:
        """Meridional and prime-vertical radii of curvature at the origin (m)."""
        s = math.sin(math.radians(self.lat_deg))
        w = math.sqrt(1.0 - _WGS84_E2 * s * s)
        return _WGS84_A_M * (1.0 - _WGS84_E2) / w**3, _WGS84_A_M / w


def enu_to_lla(origin: GeoOrigin, p_m: tuple[float, float, float]) -> tuple[float, float, float]:
    """ENU offset (m) -> (lat_deg, lon_deg, alt_m) on the tangent plane at ``origin``.

    A flat bench: the plane approximation with the WGS84 radii of curvature at the origin
    is off horizontally by about ``d^3 / R^2`` (under a millimetre at 1 km), and altitude
    ignores the Earth's curvature drop ``d^2 / (2 R)`` (8 cm at 1 km). Both directions use
    the same approximation, so they invert each other exactly.
    """
    m_rad, n_rad = origin.radii_m()
    lat = origin.lat_deg + math.degrees(p_m[1] / m_rad)
    lon = origin.lon_deg + math.degrees(p_m[0] / (n_rad * math.cos(math.radians(origin.lat_deg))))
    return lat, lon, origin.alt_m + p_m[2]


def lla_to_enu(origin: GeoOrigin, lat_deg: float, lon_deg: float, alt_m: float
               ) -> tuple[float, float, float]:
    """Inverse of :func:`enu_to_lla`."""
    m_rad, n_rad = origin.radii_m()
    north = math.radians(lat_deg - origin.lat_deg) * m_rad
    east = math.radians(lon_deg - origin.lon_deg) * n_rad * math.cos(math.radians(origin.lat_deg))
    return east, north, alt_m - origin.alt_m


# --- setpoints from the wire -----------------------------------------------------------------
# SET_ATTITUDE_TARGET type_mask bits (ATTITUDE_TARGET_TYPEMASK).
_IGNORE_ROLL_RATE, _IGNORE_PITCH_RATE, _IGNORE_YAW_RATE = 1, 2, 4
_IGNORE_THRUST, _IGNORE_ATTITUDE = 64, 128
# SET_POSITION_TARGET_* type_mask bits (POSITION_TARGET_TYPEMASK).
_PT_IGNORE_POS = (1, 2, 4)
_PT_IGNORE_VEL = (8, 16, 32)
_PT_IGNORE_ACC = (64, 128, 256)
_PT_FORCE, _PT_IGNORE_YAW, _PT_IGNORE_YAW_RATE = 512, 1024, 2048
MAV_FRAME_LOCAL_NED = 1


def _finite(*xs: float) -> bool:
    return all(math.isfinite(x) for x in xs)


def attitude_setpoint_from_wire(
    type_mask: int, q_ned_frd: tuple[float, float, float, float],
    rates_frd_radps: tuple[float, float, float], thrust: float,
) -> AttitudeSetpoint:
    """SET_ATTITUDE_TARGET fields (NED/FRD) -> :class:`AttitudeSetpoint` (ENU/FLU).

    Raises
    ------
    ValueError
        A field that is not ignored by ``type_mask`` is non-finite, the quaternion is far
        from unit norm, or ``thrust`` is outside 0..1.
    """
    q = None
    if not type_mask & _IGNORE_ATTITUDE:
        if not _finite(*q_ned_frd):
            raise ValueError(f"SET_ATTITUDE_TARGET.q must be finite, got {q_ned_frd}")
        n = math.sqrt(sum(c * c for c in q_ned_frd))
        if abs(n - 1.0) > 1e-2:  # clients send float32 unit quaternions; 1e-2 is a bad one
            raise ValueError(f"SET_ATTITUDE_TARGET.q must be a unit quaternion, |q| = {n}")
        q = tuple(float(c) for c in quat_ned_frd_to_enu_flu(np.asarray(q_ned_frd) / n))
    rates = [0.0, 0.0, 0.0]
    for i, bit in enumerate((_IGNORE_ROLL_RATE, _IGNORE_PITCH_RATE, _IGNORE_YAW_RATE)):
        if not type_mask & bit:
            if not math.isfinite(rates_frd_radps[i]):
                raise ValueError(f"SET_ATTITUDE_TARGET body rate {i} must be finite")
            rates[i] = float(rates_frd_radps[i])
    rates_flu = tuple(float(c) for c in frd_to_flu(rates))
    thr = None
    if not type_mask & _IGNORE_THRUST:
        if not (math.isfinite(thrust) and 0.0 <= thrust <= 1.0):
            raise ValueError(f"SET_ATTITUDE_TARGET.thrust must be in [0, 1], got {thrust}")
        thr = float(thrust)
    return AttitudeSetpoint(q, rates_flu, thr)  # type: ignore[arg-type]


def _ned3_to_enu(x: float, y: float, z: float, ignore: tuple[int, int, int], mask: int
                 ) -> tuple[float, float, float]:
    n = x if not mask & ignore[0] else math.nan
    e = y if not mask & ignore[1] else math.nan
    d = z if not mask & ignore[2] else math.nan
    return (e, n, -d)


def position_setpoint_from_wire(
    frame: int, type_mask: int, p_ned: tuple[float, float, float],
    v_ned: tuple[float, float, float], a_ned: tuple[float, float, float],
    yaw_ned_rad: float, yaw_rate_ned_radps: float,
) -> PositionSetpoint:
    """SET_POSITION_TARGET_LOCAL_NED fields -> :class:`PositionSetpoint` (ENU).

    Only MAV_FRAME_LOCAL_NED (1) is accepted. A used field that is ``nan`` stays ``nan``
    (PX4 reads nan as "not controlled"); an infinite one is an error.

    Raises
    ------
    ValueError
        Other frame, the force-setpoint bit, or an infinite used field.
    """
    if frame != MAV_FRAME_LOCAL_NED:
        raise ValueError(f"coordinate_frame must be 1 (MAV_FRAME_LOCAL_NED), got {frame}")
    if type_mask & _PT_FORCE:
        raise ValueError("force setpoints (type_mask bit 512) are not supported")
    p = _ned3_to_enu(*p_ned, _PT_IGNORE_POS, type_mask)
    v = _ned3_to_enu(*v_ned, _PT_IGNORE_VEL, type_mask)
    a = _ned3_to_enu(*a_ned, _PT_IGNORE_ACC, type_mask)
    for name, vec in (("position", p), ("velocity", v), ("acceleration", a)):
        if any(math.isinf(c) for c in vec):
            raise ValueError(f"SET_POSITION_TARGET_LOCAL_NED {name} must not be infinite")
    yaw = math.nan
    if not type_mask & _PT_IGNORE_YAW and math.isfinite(yaw_ned_rad):
        yaw = yaw_ned_to_enu(yaw_ned_rad)
    # A yaw rate about down (NED) is minus the rate about up (ENU).
    yaw_rate = math.nan
    if not type_mask & _PT_IGNORE_YAW_RATE and math.isfinite(yaw_rate_ned_radps):
        yaw_rate = -yaw_rate_ned_radps
    return PositionSetpoint(p_m=p, v_mps=v, a_mps2=a, yaw_rad=yaw, yaw_rate_radps=yaw_rate)
