"""PositionFilter: pinned to filterpy's KalmanFilter, consistent, gating, gaps, reset."""

import math

import numpy as np
import pytest
from filterpy.common import Q_continuous_white_noise
from filterpy.kalman import KalmanFilter

from onboard.control.estimation import (
    FilterNotInitialisedError,
    PositionFilter,
    process_noise,
    transition,
)
from onboard.trajectories.trajectory import Trajectory

# Same equations in a different association order: round-off ~1e-15 relative per step, which
# accumulates over the 3,000 steps. Measured on this suite: passes at 1e-11, fails at 1e-12 (the
# allclose metric, rtol = atol = tol). The tolerance is the tightest decade that passes, so a
# change of the filter's arithmetic that loses one more digit fails here.
PROCEDURE_TOL = 1e-11
DT = 0.004  # 250 Hz, the controller rate
POS_SIGMA = 0.02  # m, a motion-capture-class fix


def _filterpy_reference(f: PositionFilter) -> KalmanFilter:
    kf = KalmanFilter(dim_x=9, dim_z=6)
    kf.x = f.x.reshape(9, 1)
    kf.P = f.P.copy()
    return kf


def test_process_noise_is_filterpys_white_jerk_model():
    for dt, q in ((0.004, 5.0), (0.1, 0.3)):
        ref = Q_continuous_white_noise(3, dt, q**2)
        assert np.allclose(process_noise(dt, q)[::3, ::3], ref, rtol=1e-14, atol=0)
        assert np.allclose(transition(dt)[::3, ::3], [[1, dt, dt * dt / 2], [0, 1, dt], [0, 0, 1]])


def test_procedure_form_matches_filterpy_kalman_filter():
    """Irregular steps, position-only and position+velocity updates, predict-only gaps."""
    rng = np.random.default_rng(0)
    f = PositionFilter(DT, accel_noise=4.0, pos_sigma_m=POS_SIGMA, vel_sigma_mps=0.05,
                       gate_sigma=None)
    f.update(0.0, rng.normal(size=3))
    kf = _filterpy_reference(f)
    H_p = np.hstack([np.eye(3), np.zeros((3, 6))])
    H_pv = np.vstack([H_p, np.hstack([np.zeros((3, 3)), np.eye(3), np.zeros((3, 3))])])
    R_pv = np.diag([POS_SIGMA**2] * 3 + [0.05**2] * 3)
    t = 0.0
    for k in range(3000):
        dt = DT if k % 5 else rng.uniform(0.001, 0.05)
        t += dt
        kf.predict(F=transition(dt), Q=process_noise(dt, 4.0))
        z, v = rng.normal(size=3), rng.normal(size=3)
        if k % 11 == 0:
            f.predict(t)  # a missed measurement
        elif k % 3 == 0:
            f.update(t, z, v)
            kf.update(np.concatenate([z, v]).reshape(6, 1), R=R_pv, H=H_pv)
        else:
            f.update(t, z)
            kf.update(z.reshape(3, 1), R=POS_SIGMA**2 * np.eye(3), H=H_p)
        assert np.allclose(f.x, kf.x[:, 0], rtol=PROCEDURE_TOL, atol=PROCEDURE_TOL)
        assert np.allclose(f.P, kf.P, rtol=PROCEDURE_TOL, atol=PROCEDURE_TOL * kf.P.max())


def test_filter_is_consistent_on_its_own_model():
    """Truth drawn from the white-jerk model: mean NEES of position ~ 3 (chi-square, 3 dof)."""
    rng = np.random.default_rng(1)
    q = 2.0
    f = PositionFilter(DT, accel_noise=q, pos_sigma_m=POS_SIGMA, gate_sigma=None)
    x = np.zeros(9)
    F, Q = transition(DT), process_noise(DT, q)
    L = np.linalg.cholesky(Q + 1e-30 * np.eye(9))
    f.reset(0.0, x[:3], x[3:6], x[6:])
    nees = []
    for k in range(1, 4001):
        x = F @ x + L @ rng.standard_normal(9)
        est, _ = f.update(k * DT, x[:3] + POS_SIGMA * rng.standard_normal(3))
        e = est.p_m - x[:3]
        nees.append(e @ np.linalg.solve(est.cov_p, e))
    # Mean of 3000 chi2(3) samples, correlated over a few filter time constants: sampling
    # std ~ sqrt(6/3000 * ~20) ~ 0.2; [2.4, 3.6] is about 3 of those.
    assert 2.4 < np.mean(nees[1000:]) < 3.6


def _smooth_reference() -> Trajectory:
    """Rest to rest to (3, 1, 2) m and back, degree 9 (peak 2.0 m/s, 1.9 m/s^2)."""
    pts = np.array([[0, 0, 1]] * 5 + [[3, 1, 2]] * 5, dtype=float)
    return Trajectory.from_points([pts, pts[::-1]], [0.0, 4.0, 8.0])


def test_filter_reduces_noise_and_beats_finite_differences():
    """2 cm fixes at 250 Hz on a 3-D Bézier flight: figures are quoted in docs/vehicle.md."""
    rng = np.random.default_rng(2)
    traj = _smooth_reference()
    ts = np.arange(0.0, 8.0, DT)
    truth = traj.eval(ts)
    vel = traj.eval(ts, order=1)
    meas = truth + POS_SIGMA * rng.standard_normal(truth.shape)
    f = PositionFilter(DT, accel_noise=3.0, pos_sigma_m=POS_SIGMA)
    p_err, v_err = [], []
    for k, t in enumerate(ts):
        est, rep = f.update(t, meas[k])
        assert rep.accepted
        p_err.append(est.p_m - truth[k])
        v_err.append(est.v_mps - vel[k])
    settle = int(0.5 / DT)
    p_rms = np.sqrt(np.mean(np.square(p_err[settle:])))
    v_rms = np.sqrt(np.mean(np.square(v_err[settle:])))
    raw_rms = np.sqrt(np.mean(np.square(meas - truth)))
    fd = np.diff(meas, axis=0) / DT
    fd_rms = np.sqrt(np.mean(np.square(fd[settle:] - vel[1:][settle:])))
    print(f"\nraw position RMS {raw_rms * 100:.2f} cm, filtered {p_rms * 100:.2f} cm; velocity "
          f"RMS filtered {v_rms:.3f} m/s, finite differences {fd_rms:.2f} m/s")
    assert p_rms < 0.5 * raw_rms
    assert v_rms < 0.05 * fd_rms
    assert v_rms < 0.15  # m/s: the controller's kd_xy = 4 turns this into < 0.6 m/s^2 noise


def test_missing_measurements_grow_the_covariance_and_staleness():
    f = PositionFilter(DT, accel_noise=3.0, pos_sigma_m=POS_SIGMA)
    for k in range(100):
        f.update(k * DT, np.zeros(3))
    bounds, t = [], 99 * DT
    for k in range(1, 50):
        est = f.predict(t + k * DT)
        bounds.append(est.position_bound_m())
        assert est.staleness_s == pytest.approx(k * DT)
    assert np.all(np.diff(bounds) > 0.0)
    est, rep = f.update(t + 50 * DT, np.zeros(3))
    assert rep.accepted and est.staleness_s == 0.0 and est.position_bound_m() < bounds[-1]
    assert est.position_bound_m(k_sigma=3) == pytest.approx(3 * math.sqrt(est.cov_p[0, 0]))


def test_outliers_are_gated_with_a_reason_then_the_filter_reinitialises():
    f = PositionFilter(DT, accel_noise=3.0, pos_sigma_m=POS_SIGMA, max_rejects=5)
    rng = np.random.default_rng(3)
    for k in range(200):
        f.update(k * DT, POS_SIGMA * rng.standard_normal(3))
    before = f.estimate()
    est, rep = f.update(200 * DT, np.array([1.0, 0.0, 0.0]))
    assert not rep.accepted and rep.reason.startswith("gated") and rep.mahalanobis > 5.0
    assert np.linalg.norm(est.p_m - before.p_m) < 0.01  # prediction only
    for k in range(201, 204):
        assert not f.update(k * DT, np.array([1.0, 0.0, 0.0]))[1].accepted
    est, rep = f.update(204 * DT, np.array([1.0, 0.0, 0.0]))  # fifth in a row
    assert rep.accepted and rep.reason.startswith("reinitialised")
    assert est.p_m == pytest.approx([1.0, 0.0, 0.0])
    est, rep = f.update(205 * DT, np.array([np.nan, 0.0, 0.0]))
    assert not rep.accepted and "non-finite" in rep.reason


def test_reset_and_velocity_measurements():
    f = PositionFilter(DT, accel_noise=3.0, pos_sigma_m=POS_SIGMA, vel_sigma_mps=0.05)
    est = f.reset(10.0, [1.0, 2.0, 3.0], [0.5, 0.0, 0.0])
    assert est.t == 10.0 and est.v_mps == pytest.approx([0.5, 0.0, 0.0])
    assert est.cov_v[0, 0] == pytest.approx(0.05**2)
    for k in range(1, 100):
        est, rep = f.update(10.0 + k * DT, [1.0 + 0.5 * k * DT, 2.0, 3.0], [0.5, 0.0, 0.0])
        assert rep.accepted
    assert est.v_mps == pytest.approx([0.5, 0.0, 0.0], abs=1e-3)


def test_usage_errors():
    f = PositionFilter(DT, accel_noise=3.0, pos_sigma_m=POS_SIGMA)
    with pytest.raises(FilterNotInitialisedError):
        f.predict(0.0)
    f.update(1.0, np.zeros(3))
    with pytest.raises(ValueError, match="before"):
        f.predict(0.5)
    with pytest.raises(ValueError, match="vel_sigma_mps"):
        f.update(1.1, np.zeros(3), np.zeros(3))
    with pytest.raises(ValueError, match="shape"):
        f.update(1.1, np.zeros(2))
    with pytest.raises(ValueError, match="accel_noise"):
        PositionFilter(DT, accel_noise=-1.0, pos_sigma_m=POS_SIGMA)
