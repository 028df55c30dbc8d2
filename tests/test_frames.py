"""Frames: quaternion algebra against scipy's Rotation (independent reference), ENU/NED, FLU/FRD."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from onboard.control import frames as fr

# Double-precision products of a few unit-norm terms: error ~1e-15; 1e-12 leaves margin.
TOL = 1e-12


def _random_quats(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _scipy(q):  # scipy uses (x, y, z, w)
    return Rotation.from_quat([q[1], q[2], q[3], q[0]])


def test_multiply_and_rotmat_match_scipy():
    qs = _random_quats(50)
    for a, b in zip(qs[:25], qs[25:], strict=True):
        ref = (_scipy(a) * _scipy(b)).as_matrix()
        assert np.allclose(fr.quat_to_rotmat(fr.quat_multiply(a, b)), ref, atol=TOL)
        assert np.allclose(fr.quat_to_rotmat(a), _scipy(a).as_matrix(), atol=TOL)


def test_rotmat_roundtrip_and_conjugate():
    for q in _random_quats(200, seed=1):
        back = fr.quat_from_rotmat(fr.quat_to_rotmat(q))
        assert np.allclose(back, q if q[0] >= 0 else -q, atol=1e-10)
        ident = fr.quat_multiply(q, fr.quat_conjugate(q))
        assert np.allclose(ident, fr.Q_IDENTITY, atol=TOL)


def test_rotate_vectorised_matches_matrix():
    q = _random_quats(1, seed=2)[0]
    v = np.random.default_rng(3).normal(size=(7, 3))
    assert np.allclose(fr.quat_rotate(q, v), v @ _scipy(q).as_matrix().T, atol=TOL)
    assert np.allclose(fr.quat_rotate(q, v[0]), _scipy(q).apply(v[0]), atol=TOL)


def test_euler_zyx_matches_scipy_and_roundtrips():
    rng = np.random.default_rng(4)
    for _ in range(50):
        r, p, y = rng.uniform(-3, 3), rng.uniform(-1.5, 1.5), rng.uniform(-3, 3)
        q = fr.quat_from_euler_zyx(r, p, y)
        ref = Rotation.from_euler("ZYX", [y, p, r]).as_matrix()
        assert np.allclose(fr.quat_to_rotmat(q), ref, atol=TOL)
        assert np.allclose(fr.quat_to_euler_zyx(q), (r, p, y), atol=1e-9)


def test_enu_ned_and_flu_frd_vectors():
    assert np.allclose(fr.enu_to_ned([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0])
    assert np.allclose(fr.flu_to_frd([1.0, 2.0, 3.0]), [1.0, -2.0, -3.0])
    v = np.random.default_rng(5).normal(size=(4, 3))
    assert np.allclose(fr.ned_to_enu(fr.enu_to_ned(v)), v)
    assert np.allclose(fr.frd_to_flu(fr.flu_to_frd(v)), v)


def test_attitude_conversion_consistent_with_vector_maps():
    """v_ned = R_ned_frd v_frd must equal enu_to_ned(R_enu_flu frd_to_flu(v_frd))."""
    v_frd = np.array([0.3, -1.2, 0.7])
    for q in _random_quats(30, seed=6):
        q_ned = fr.quat_enu_flu_to_ned_frd(q)
        lhs = fr.quat_rotate(q_ned, v_frd)
        rhs = fr.enu_to_ned(fr.quat_rotate(q, fr.frd_to_flu(v_frd)))
        assert np.allclose(lhs, rhs, atol=TOL)
        back = fr.quat_ned_frd_to_enu_flu(q_ned)
        assert np.allclose(fr.quat_to_rotmat(back), fr.quat_to_rotmat(q), atol=TOL)


def test_level_headings_map_as_mavlink_expects():
    # Facing north in ENU is yaw pi/2; in NED it is yaw 0 and the attitude is identity.
    q_north = fr.quat_from_yaw(math.pi / 2)
    assert np.allclose(fr.quat_enu_flu_to_ned_frd(q_north), fr.Q_IDENTITY, atol=TOL)
    # Facing east: ENU identity, NED yaw +pi/2 (clockwise from north).
    q_ned = fr.quat_enu_flu_to_ned_frd(fr.Q_IDENTITY)
    assert fr.quat_to_euler_zyx(q_ned) == pytest.approx((0.0, 0.0, math.pi / 2), abs=1e-12)
    for yaw in np.linspace(-3, 3, 13):
        assert fr.yaw_enu_to_ned(yaw) == pytest.approx(
            fr.yaw_from_quat(fr.quat_enu_flu_to_ned_frd(fr.quat_from_yaw(yaw))), abs=1e-9
        )
        assert fr.yaw_ned_to_enu(fr.yaw_enu_to_ned(yaw)) == pytest.approx(yaw, abs=1e-12)


def test_tilt_angle():
    assert fr.tilt_angle_rad(fr.quat_from_euler_zyx(0.3, 0.0, 1.0)) == pytest.approx(0.3)
    assert fr.tilt_angle_rad(fr.quat_from_axis_angle([1, 1, 0], 0.5)) == pytest.approx(0.5)


@pytest.mark.parametrize(
    "call",
    [
        lambda: fr.quat_multiply([1, 0, 0], [1, 0, 0, 0]),
        lambda: fr.quat_normalize([0, 0, 0, 0]),
        lambda: fr.quat_from_rotmat(np.diag([1.0, 1.0, -1.0])),
        lambda: fr.enu_to_ned([1.0, 2.0]),
        lambda: fr.quat_from_axis_angle([0, 0, 0], 1.0),
        lambda: fr.quat_to_rotmat([np.nan, 0, 0, 0]),
    ],
)
def test_bad_input_raises(call):
    with pytest.raises(ValueError):
        call()
