"""The bench's emulated mocap datagram (``sim_bridge.mocap``), pure packing.

A lab's mocap stream is read by the ``motioncapture`` library; the bench's emulator sends
this instead, one datagram per rigid body and frame (74 bytes, little-endian):
magic ``GWMC``, version, body id (the vehicle's sysid), frame number, capture time (UNIX
s, the clock of the machine that captured), position (m) and attitude quaternion
(w, x, y, z) in the mocap frame. Defined here, on the reader's side, because ``onboard``
never imports the simulator.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

__all__ = ["MocapFrameMsg", "pack_frame", "unpack_frame", "WIRE_SIZE", "WireError"]

_FMT = struct.Struct("<4sBBId3d4d")
_MAGIC = b"GWMC"
_VERSION = 1
WIRE_SIZE = _FMT.size


class WireError(ValueError):
    """Bytes that are not an emulated mocap frame (the message says why)."""


@dataclass(frozen=True, slots=True)
class MocapFrameMsg:
    """One rigid body in one mocap frame, as captured (mocap frame, SI units)."""

    body_id: int
    frame: int
    t_capture_unix_s: float
    p_mocap_m: tuple[float, float, float]
    q_mocap_wxyz: tuple[float, float, float, float]


def pack_frame(m: MocapFrameMsg) -> bytes:
    return _FMT.pack(_MAGIC, _VERSION, m.body_id, m.frame % (1 << 32), m.t_capture_unix_s,
                     *m.p_mocap_m, *m.q_mocap_wxyz)


def unpack_frame(data: bytes) -> MocapFrameMsg:
    """Decode one datagram; :class:`WireError` for a wrong size, magic, version or a
    non-finite value (a hostile or corrupt datagram never reaches the autopilot)."""
    if len(data) != WIRE_SIZE:
        raise WireError(f"{len(data)} bytes, expected {WIRE_SIZE}")
    magic, version, body, frame, t, *vals = _FMT.unpack(data)
    if magic != _MAGIC or version != _VERSION:
        raise WireError(f"magic {magic!r} version {version}: not a giveway mocap frame v1")
    if not all(math.isfinite(x) for x in (t, *vals)):
        raise WireError("non-finite time, position or attitude")
    q = tuple(vals[3:])
    if abs(math.sqrt(sum(c * c for c in q)) - 1.0) > 1e-3:
        raise WireError(f"attitude {q} is not a unit quaternion")
    return MocapFrameMsg(body, frame, t, tuple(vals[:3]), q)
