"""One simulated quadrotor's control step as two compiled calls: sense, then act.

The lockstep (``sim_bridge.lockstep.QuadrotorVehicle``) flies each vehicle through the
onboard filter (``onboard.control.estimation.PositionFilter``), the flatness controller
(``onboard.control.controller.FlatnessController``) and the physics
(``sim_bridge.physics.quadrotor.Quadrotor``). Called through those objects, a vehicle step
cost ~130 us, nearly all of it Python around kernels of a few microseconds (argument
checks, small arrays, frozen dataclasses). Here the same kernels run inside two compiled
functions on one float64 buffer that holds the vehicle's whole memory:

* :func:`sense_kernel`: the fix (true state plus the caller's standard normals, drawn from
  the vehicle's own numpy stream in the order ``SensorNoise.measure`` draws them) through
  ``_kf_measure``, or a prediction (``_kf_predict_to``), or nothing (stale telemetry: hold);
* :func:`act_kernel`: ``_control_law`` on the estimate and the reference, then ``_hold``
  (the RK4 physics under the rotor command) for one control period;
* :func:`span_kernel`: both vehicles of the lockstep through both for a span of control
  periods in which nothing else happens (``sim_bridge.quiet_spans``).

The arithmetic is the objects' own, operation for operation, so the results are bit for bit
those of the object path (tests/test_closed_loop_kernels.py flies both and compares), and,
as every kernel (``onboard.control.jit``), identical compiled or interpreted.
"""

from __future__ import annotations

import math

import numpy as np

from onboard.control.controller import _control_law
from onboard.control.estimation import _DT_TOL_S as DT_TOL_S
from onboard.control.estimation import _kf_measure, _kf_predict_to
from onboard.control.jit import kernel
from sim_bridge.physics.quadrotor import _hold

__all__ = ["SENSE_FIX", "SENSE_PREDICT", "SENSE_HOLD", "BUFFER_SIZE", "new_buffer",
           "sense_kernel", "act_kernel", "span_kernel"]

#: Modes of :func:`sense_kernel`: a fix arrives; none arrives (predict on); stale (hold).
SENSE_FIX, SENSE_PREDICT, SENSE_HOLD = 0, 1, 2
#: :func:`sense_kernel`'s answer to a time the filter cannot take.
SENSE_REFUSED = -2

# Buffer layout. Flags are 0.0/1.0; "no controller step yet" is a NaN time.
X = 0            # physics state (17): p, v, q (w, x, y, z), body rates, rotor speeds
CRASHED, ON_GROUND = 17, 18
F_X, F_P = 19, 28  # filter state p, v, a (9) and per-axis covariance (9, row-major)
F_T, F_TMEAS, F_REJECTS = 37, 38, 39
C_T, C_INT = 40, 41  # controller: time of its last step, integral (3)
C_HAS_MODEL, C_MODEL, C_CMD = 44, 45, 49  # rotor model (4) and the commands sent (4)
C_LIMITED, C_HAS_PREV, C_AFB = 53, 54, 55  # low-passed feedback acceleration (3)
O_ROTOR, O_QSP, O_THRUST, O_TILT = 58, 62, 66, 67  # the last step's outputs
BUFFER_SIZE = 68


def new_buffer(state: np.ndarray, filter_x: tuple[float, ...], filter_P: tuple[float, ...],
               filter_t: float, filter_t_meas: float, filter_rejects: int) -> np.ndarray:
    """The buffer of a vehicle in physics ``state`` (17,) whose filter holds
    ``PositionFilter.kernel_state()``, before its first controller step."""
    b = np.zeros(BUFFER_SIZE)
    b[X:X + 17] = state
    b[F_X:F_X + 9] = filter_x
    b[F_P:F_P + 9] = filter_P
    b[F_T], b[F_TMEAS], b[F_REJECTS] = filter_t, filter_t_meas, filter_rejects
    b[C_T] = math.nan
    return b


@kernel
def sense_kernel(b, z, t, mode, kc, sigma_p, sigma_v):
    """Update the buffer's filter at ``t``: the fix ``truth + sigma z`` (z: 6 standard
    normals), a prediction, or nothing, by ``mode``. Returns the ``_kf_measure`` status
    (``-1`` without a fix), or ``SENSE_REFUSED``, touching nothing, for a ``t`` that is not
    finite or is before the estimate."""
    x = (b[F_X], b[F_X + 1], b[F_X + 2], b[F_X + 3], b[F_X + 4], b[F_X + 5], b[F_X + 6],
         b[F_X + 7], b[F_X + 8])
    P = (b[F_P], b[F_P + 1], b[F_P + 2], b[F_P + 3], b[F_P + 4], b[F_P + 5], b[F_P + 6],
         b[F_P + 7], b[F_P + 8])
    if not (math.isfinite(t) and t >= b[F_T] - DT_TOL_S):
        return SENSE_REFUSED  # PositionFilter raises here: the caller does
    if mode == SENSE_HOLD:
        return -1
    status = -1
    t_x, t_meas, rejects = b[F_T], b[F_TMEAS], int(b[F_REJECTS])
    zp = (b[0] + sigma_p * z[0], b[1] + sigma_p * z[1], b[2] + sigma_p * z[2])
    zv = (b[3] + sigma_v * z[3], b[4] + sigma_v * z[4], b[5] + sigma_v * z[5])
    finite = True
    for i in range(3):
        finite = finite and math.isfinite(zp[i]) and math.isfinite(zv[i])
    if mode == SENSE_FIX and finite:
        status, _d, x, P, t_x, t_meas, rejects = _kf_measure(x, P, t_x, t_meas, t, zp, True,
                                                            zv, kc, rejects)
    else:  # no fix, or PositionFilter.update's answer to a non-finite one: predict
        x, P, t_x = _kf_predict_to(x, P, t_x, t, kc)
    for i in range(9):
        b[F_X + i] = x[i]
        b[F_P + i] = P[i]
    b[F_T], b[F_TMEAS], b[F_REJECTS] = t_x, t_meas, rejects
    return status


@kernel
def act_kernel(b, ref, t, level, air, n, dt, cs, vc, qc):
    """One control period from ``t``: the controller on the buffer's estimate (``level``:
    hold the estimated position, level at hover, as on stale telemetry), then ``n`` physics
    steps of ``dt`` under its rotor command (``air``: (n, 3) air velocity, or (0, 3) calm).
    ``cs``, ``vc``, ``qc``: the controller's, the allocation's and the physics' constants.
    Returns False, touching nothing, if ``t`` or the reference is not finite, or ``t`` is
    before the controller's last step."""
    if not math.isfinite(t) or t < b[C_T]:  # (False while C_T is NaN: no step yet)
        return False
    for i in range(5):
        for j in range(3):
            if not math.isfinite(ref[i, j]):
                return False
    qw, qx, qy, qz = b[X + 6], b[X + 7], b[X + 8], b[X + 9]
    qn = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    pe = (b[F_X], b[F_X + 1], b[F_X + 2])
    ve = (0.0, 0.0, 0.0) if level else (b[F_X + 3], b[F_X + 4], b[F_X + 5])
    est = (pe[0], pe[1], pe[2], ve[0], ve[1], ve[2], qw / qn, qx / qn, qy / qn, qz / qn,
           b[X + 10], b[X + 11], b[X + 12])
    zero = (0.0, 0.0, 0.0)
    if level:
        pr, vr, ar, jr, sr = pe, zero, zero, zero, zero
    else:
        pr = (ref[0, 0], ref[0, 1], ref[0, 2])
        vr = (ref[1, 0], ref[1, 1], ref[1, 2])
        ar = (ref[2, 0], ref[2, 1], ref[2, 2])
        jr = (ref[3, 0], ref[3, 1], ref[3, 2])
        sr = (ref[4, 0], ref[4, 1], ref[4, 2])
    # FlatnessController._step on the buffer's memory.
    dt_c = 0.0 if math.isnan(b[C_T]) else t - b[C_T]
    (integ, n_model, n_cmd, a_fb, q_sp, _w_ff, thrust_n, tilt_deg, saturated, tilt_limited,
     _feasible) = _control_law(
        dt_c, pr, vr, ar, jr, sr, est, (b[C_INT], b[C_INT + 1], b[C_INT + 2]),
        b[C_LIMITED] > 0.5, b[C_HAS_PREV] > 0.5, (b[C_AFB], b[C_AFB + 1], b[C_AFB + 2]),
        b[C_HAS_MODEL] > 0.5,
        (b[C_MODEL], b[C_MODEL + 1], b[C_MODEL + 2], b[C_MODEL + 3]),
        (b[C_CMD], b[C_CMD + 1], b[C_CMD + 2], b[C_CMD + 3]), 0.0, 0.0, 0.0, cs, vc)
    b[C_T] = t
    b[C_LIMITED] = 1.0 if (saturated or tilt_limited) else 0.0
    b[C_HAS_PREV] = b[C_HAS_MODEL] = 1.0
    for i in range(3):
        b[C_INT + i] = integ[i]
        b[C_AFB + i] = a_fb[i]
    for i in range(4):
        b[C_MODEL + i] = n_model[i]
        b[C_CMD + i] = n_cmd[i]
        b[O_ROTOR + i] = n_cmd[i]
        b[O_QSP + i] = q_sp[i]
    b[O_THRUST], b[O_TILT] = thrust_n, tilt_deg
    # Quadrotor._run under the RotorCommand n_cmd: both the state's rotor speeds and the
    # command within the physics' [n_min, n_max] (qc[15], qc[18]).
    if b[CRASHED] > 0.5 or n == 0:
        return True
    lo, hi = qc[15], qc[18]
    x = (b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7], b[8], b[9], b[10], b[11], b[12],
         min(max(b[13], lo), hi), min(max(b[14], lo), hi), min(max(b[15], lo), hi),
         min(max(b[16], lo), hi))
    u = (min(max(n_cmd[0], lo), hi), min(max(n_cmd[1], lo), hi),
         min(max(n_cmd[2], lo), hi), min(max(n_cmd[3], lo), hi))
    x, crashed, on_ground = _hold(x, u, air, n, dt, b[ON_GROUND] > 0.5, qc)
    for i in range(17):
        b[X + i] = x[i]
    b[CRASHED] = 1.0 if crashed else 0.0
    b[ON_GROUND] = 1.0 if on_ground else 0.0
    return True



@kernel
def span_kernel(b0, b1, z, t, ref, air, n_air, n, dt, kc, sigma, cs, vc, qc, bound, p_out,
                e_out, save):
    """Both vehicles (buffers ``b0``, ``b1``) through :func:`sense_kernel` (a fix) and
    :func:`act_kernel` at the times ``t`` (m,), as the lockstep's steps would in turn; per
    step and vehicle ``z`` (m, 2, 6) standard normals, ``ref`` (m, 2, 5, 3) the reference,
    ``air`` (m, 2, n, 3) the air velocity, of which the first ``n_air[a]`` rows are used
    (0: calm). Per vehicle (leading axis 2): the filter's, controller's, allocation's and
    physics' constants and ``bound`` [m], the tracking error (the estimate against the
    reference) the span holds to. ``p_out`` and ``e_out`` (m, 2, 3) receive the true and
    the estimated positions sensed.

    Returns the steps taken: fewer than m when a step's tracking error passes its bound, a
    fix is refused or a reference is not finite; that step is then undone (both buffers as
    before it, via ``save`` (2, BUFFER_SIZE)) for the caller to take the long way."""
    for j in range(t.shape[0]):
        for i in range(BUFFER_SIZE):
            save[0, i] = b0[i]
            save[1, i] = b1[i]
        ok = True
        for a in range(2):
            b = b0 if a == 0 else b1
            if sense_kernel(b, z[j, a], t[j], SENSE_FIX, kc[a], sigma[a, 0],
                            sigma[a, 1]) == SENSE_REFUSED:
                ok = False
                break
            e0 = b[F_X] - ref[j, a, 0, 0]
            e1 = b[F_X + 1] - ref[j, a, 0, 1]
            e2 = b[F_X + 2] - ref[j, a, 0, 2]
            if not math.sqrt(e0 * e0 + e1 * e1 + e2 * e2) <= bound[a]:
                ok = False
                break
            for i in range(3):
                p_out[j, a, i] = b[i]
                e_out[j, a, i] = b[F_X + i]
        for a in range(2):
            if not ok:
                break
            b = b0 if a == 0 else b1
            ok = act_kernel(b, ref[j, a], t[j], False, air[j, a, :n_air[a]], n, dt, cs[a],
                            vc[a], qc[a])
        if not ok:
            for i in range(BUFFER_SIZE):
                b0[i] = save[0, i]
                b1[i] = save[1, i]
            return j
    return t.shape[0]
