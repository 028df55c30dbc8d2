"""Mocap frames to NED (onboard.mocap.frames): every right-handed axis spec, properties."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from onboard.control.frames import quat_normalize, quat_to_rotmat
from onboard.mocap.frames import PRESETS, MocapFrame, parse_axes

_LETTERS = "NSEWUD"
_AXIS = {"N": 0, "S": 0, "E": 1, "W": 1, "U": 2, "D": 2}


def _right_handed_specs() -> list[str]:
    out = []
    for spec in itertools.product(_LETTERS, repeat=3):
        if len({_AXIS[c] for c in spec}) == 3:
            try:
                parse_axes("".join(spec))
                out.append("".join(spec))
            except ValueError:
                pass
    return out


SPECS = _right_handed_specs()
finite = st.floats(-100.0, 100.0, allow_nan=False)
vec = st.tuples(finite, finite, finite)
quat = st.tuples(*[st.floats(-1.0, 1.0, allow_nan=False)] * 4).filter(
    lambda q: sum(c * c for c in q) > 1e-3)


def test_exactly_the_24_right_handed_frames_are_accepted():
    # 48 signed axis permutations; half are left-handed (mirror images), refused by name.
    assert len(SPECS) == 24
    with pytest.raises(ValueError, match="left-handed"):
        parse_axes("END")  # x east, y north, z down: the mirror of ENU
    with pytest.raises(ValueError, match="two mocap axes"):
        parse_axes("ENN")
    with pytest.raises(ValueError, match="3 letters"):
        parse_axes("XYZ")
    assert {PRESETS[k] for k in ("z_up", "y_up", "ned")} <= set(SPECS)


def test_known_frames():
    # Motive's Y-up with x east: a marker 1 m east, 2 m up, 3 m south.
    assert np.allclose(MocapFrame("y_up").position_ned_m((1.0, 2.0, 3.0)), (-3.0, 1.0, -2.0))
    # VICON/Qualisys Z-up with x east is ENU.
    assert np.allclose(MocapFrame("z_up").position_ned_m((1.0, 2.0, 3.0)), (2.0, 1.0, -3.0))
    # The home offset is subtracted: the autopilot's local frame stays home-relative.
    f = MocapFrame("z_up", (4.0, 3.0, 0.0))
    assert np.allclose(f.position_ned_m((3.0, 4.0, 1.0)), (0.0, 0.0, -1.0))


@settings(max_examples=200, deadline=None)
@given(st.sampled_from(SPECS), vec, vec)
def test_positions_round_trip_and_keep_distances(spec, p, home):
    f = MocapFrame(spec, home)
    q = f.position_ned_m(p)
    assert np.allclose(f.position_mocap_m(q), p, atol=1e-9)
    g = MocapFrame(spec)
    assert np.isclose(np.linalg.norm(g.position_ned_m(p)), np.linalg.norm(p))


@settings(max_examples=100, deadline=None)
@given(st.sampled_from(SPECS))
def test_the_up_letter_is_minus_down(spec):
    k = spec.index("U") if "U" in spec else spec.index("D")
    e = np.zeros(3)
    e[k] = 1.0
    assert np.allclose(MocapFrame(spec).position_ned_m(e), (0, 0, -1 if "U" in spec else 1))


@settings(max_examples=200, deadline=None)
@given(st.sampled_from(SPECS), quat, vec)
def test_attitude_is_the_same_rotation_seen_in_ned(spec, q, v):
    """Rotating a body vector in the mocap frame and converting it equals converting the
    attitude and rotating in NED; the conversion round-trips and keeps unit norm."""
    f = MocapFrame(spec)
    q = quat_normalize(q)
    q_ned = f.quat_ned_frd(q)
    assert np.isclose(np.linalg.norm(q_ned), 1.0)
    c = f.matrix
    lhs = quat_to_rotmat(q_ned) @ (c @ np.asarray(v))
    rhs = c @ (quat_to_rotmat(q) @ np.asarray(v))
    assert np.allclose(lhs, rhs, atol=1e-6)
    back = f.quat_mocap(q_ned)
    assert np.allclose(quat_to_rotmat(back), quat_to_rotmat(q), atol=1e-9)


def test_a_rigid_body_created_nose_north_reads_level_north():
    # Zero attitude in the mocap (body created facing the frame's N axis) is FRD = NED.
    for spec in SPECS:
        assert np.allclose(quat_to_rotmat(MocapFrame(spec).quat_ned_frd((1, 0, 0, 0))),
                           np.eye(3))
