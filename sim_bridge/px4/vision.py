"""External-vision fusion of the sim_bridge vehicle, as EKF2 does it (pure).

With EKF2_EV_CTRL bits 0/1 set (horizontal / vertical position) the vehicle's own position
estimate, which its controllers fly and LOCAL_POSITION_NED reports, comes from ODOMETRY or
VISION_POSITION_ESTIMATE instead of the truth. The rules are EKF2's
(``src/modules/ekf2/EKF/aid_sources/external_vision``, params_external_vision.yaml):

* **Delay**: a pose arriving at ``t`` is fused at ``t - EKF2_EV_DELAY`` on the delayed
  horizon: its innovation is taken against the estimate of that time (kept in
  ``history``) and the correction is applied to the current estimate, as EKF2's output
  predictor does. The sim has no timesync with the companion, so ``time_usec`` orders the
  samples but does not place them in time (PX4 without a synced offset uses the arrival
  time the same way).
* **Noise**: the observation variance is the message's (pose covariance diagonal) bounded
  below by EKF2_EVP_NOISE^2 (EKF2_EV_NOISE_MD = 0), or EKF2_EVP_NOISE^2 alone (= 1).
* **Stale**: a sample whose ``time_usec`` is not newer than the last fused one (a mocap
  repeating its last frame, "no updated pose"), or whose fusion time falls off the
  history, is rejected.
* **Jump**: an innovation over EKF2_EVP_GATE standard deviations of ``sqrt(P + R)`` on any
  fused axis is rejected (a mislabelled marker set, a mocap re-origin).
* **Loss**: without a fused sample for EKF2_NOAID_TOUT the position is invalid; the
  commander's position-loss failsafe acts on that (``modes``), and the next sample resets
  the estimate to itself, as EKF2 restarts EV fusion with a reset.

Between samples the estimate dead-reckons on the vehicle's acceleration plus a fixed
accelerometer bias (what the IMU would give), so a lost mocap drifts as it would in flight.
State is a frozen value; every function returns a new one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

__all__ = ["VisionConfig", "VisionSample", "VisionEstimate", "vision_config", "initial",
           "predict", "fuse", "IMU_BIAS_MPS2", "HISTORY_S"]

#: Accelerometer bias of the simulated IMU (ENU, m/s^2): dead reckoning drifts with it.
IMU_BIAS_MPS2 = (0.04, -0.03, 0.02)
#: How far back the delayed horizon reaches (EKF2's buffers hold about this much).
HISTORY_S = 0.5
#: Growth of the estimate's position variance while dead reckoning (m^2/s).
_Q_POS_M2_PER_S = 0.05
# Alpha-beta gains of one fusion: at 50 Hz the error settles with ~11 rad/s, damping ~0.7.
_ALPHA = 0.3
_BETA = 0.05
_FUSE_DT_RANGE_S = (0.005, 0.1)


@dataclass(frozen=True, slots=True)
class VisionConfig:
    """The EKF2 parameters of external-vision fusion, in SI units."""

    fuse_horizontal: bool
    fuse_vertical: bool
    delay_s: float            # EKF2_EV_DELAY / 1000
    pos_noise_m: float        # EKF2_EVP_NOISE
    gate_sd: float            # EKF2_EVP_GATE
    noise_from_params: bool   # EKF2_EV_NOISE_MD = 1
    aid_timeout_s: float      # EKF2_NOAID_TOUT / 1e6

    @property
    def enabled(self) -> bool:
        return self.fuse_horizontal or self.fuse_vertical


def vision_config(store) -> VisionConfig:
    """The fusion config of a parameter store (``sim_bridge.px4.params.ParamStore``)."""
    ctrl = int(store["EKF2_EV_CTRL"])
    return VisionConfig(bool(ctrl & 1), bool(ctrl & 2), float(store["EKF2_EV_DELAY"]) / 1e3,
                        float(store["EKF2_EVP_NOISE"]), float(store["EKF2_EVP_GATE"]),
                        int(store["EKF2_EV_NOISE_MD"]) == 1,
                        float(store["EKF2_NOAID_TOUT"]) / 1e6)


@dataclass(frozen=True, slots=True)
class VisionSample:
    """One decoded pose: local ENU position (m), per-axis variance (m^2, nan = unknown),
    the sender's ``time_usec`` and ``reset_counter``."""

    p_enu_m: tuple[float, float, float]
    var_enu_m2: tuple[float, float, float]
    time_usec: int
    reset_counter: int = 0


@dataclass(frozen=True, slots=True)
class VisionEstimate:
    """The estimate and what the fusion remembers.

    ``history`` holds ``(t, p_enu_m)`` of the last :data:`HISTORY_S`; ``valid`` is False
    before the first sample and after EKF2_NOAID_TOUT without one.
    """

    p_enu_m: tuple[float, float, float]
    v_enu_mps: tuple[float, float, float]
    var_m2: float
    t_last_fused_s: float = -math.inf
    last_time_usec: int = -1
    last_reset: int = 0
    history: tuple[tuple[float, tuple[float, float, float]], ...] = ()
    valid: bool = False
    fused: int = 0
    rejected_stale: int = 0
    rejected_gate: int = 0
    last_reject: str = ""


def initial(p_enu_m, v_enu_mps) -> VisionEstimate:
    """Before any pose: the estimate starts where the vehicle is, but is not valid."""
    return VisionEstimate(tuple(float(x) for x in p_enu_m),
                          tuple(float(x) for x in v_enu_mps), 1.0)


def predict(est: VisionEstimate, accel_enu_mps2, t: float, dt: float,
            cfg: VisionConfig) -> VisionEstimate:
    """Dead-reckon ``dt`` on the IMU (``accel_enu_mps2`` plus :data:`IMU_BIAS_MPS2`) to
    time ``t`` and re-check validity."""
    v = tuple(est.v_enu_mps[i] + (float(accel_enu_mps2[i]) + IMU_BIAS_MPS2[i]) * dt
              for i in range(3))
    p = tuple(est.p_enu_m[i] + v[i] * dt for i in range(3))
    hist = est.history
    if hist and hist[0][0] < t - HISTORY_S:
        hist = tuple(h for h in hist if h[0] >= t - HISTORY_S)
    valid = est.valid and t - est.t_last_fused_s <= cfg.aid_timeout_s
    return replace(est, p_enu_m=p, v_enu_mps=v, var_m2=est.var_m2 + _Q_POS_M2_PER_S * dt,
                   history=(*hist, (t, p)), valid=valid)


def _at(est: VisionEstimate, t: float) -> tuple[float, float, float] | None:
    """The estimate at time ``t`` from the history (linear between entries)."""
    hist = est.history
    if not hist or t < hist[0][0] - 1e-9:
        return None
    if t >= hist[-1][0]:
        return est.p_enu_m
    lo, hi = 0, len(hist) - 1
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if hist[mid][0] <= t:
            lo = mid
        else:
            hi = mid
    (t0, p0), (t1, p1) = hist[lo], hist[hi]
    w = 0.0 if t1 <= t0 else (t - t0) / (t1 - t0)
    return tuple(p0[i] + w * (p1[i] - p0[i]) for i in range(3))


def fuse(est: VisionEstimate, sample: VisionSample, t: float,
         cfg: VisionConfig) -> tuple[VisionEstimate, str]:
    """Fuse ``sample`` arriving at ``t``; returns the estimate and ``"fused"``, ``"reset"``,
    ``"stale"``, ``"jump"`` or ``"disabled"``."""
    if not cfg.enabled:
        return est, "disabled"
    new_reset = sample.reset_counter != est.last_reset
    if sample.time_usec <= est.last_time_usec and not new_reset:
        return replace(est, rejected_stale=est.rejected_stale + 1, last_reject="stale"), "stale"
    axes = [i for i in range(3) if (cfg.fuse_vertical if i == 2 else cfg.fuse_horizontal)]
    if not est.valid:
        # EKF2 starts (or restarts) EV fusion by resetting to the measurement.
        p = tuple(sample.p_enu_m[i] if i in axes else est.p_enu_m[i] for i in range(3))
        # The first start is at rest on the ground (EKF2 aligns there): the bias integrated
        # before it is not a velocity. A restart in flight keeps the dead-reckoned one.
        v = est.v_enu_mps if est.fused else (0.0, 0.0, 0.0)
        return replace(est, p_enu_m=p, v_enu_mps=v, var_m2=_obs_var(sample, 0, cfg),
                       t_last_fused_s=t,
                       last_time_usec=sample.time_usec, last_reset=sample.reset_counter,
                       history=((t, p),), valid=True, fused=est.fused + 1), "reset"
    past = _at(est, t - cfg.delay_s)
    if past is None:
        return replace(est, rejected_stale=est.rejected_stale + 1, last_reject="stale"), "stale"
    innov = [sample.p_enu_m[i] - past[i] for i in range(3)]
    for i in axes:
        if abs(innov[i]) > cfg.gate_sd * math.sqrt(est.var_m2 + _obs_var(sample, i, cfg)):
            return replace(est, rejected_gate=est.rejected_gate + 1, last_time_usec=sample
                           .time_usec, last_reject="jump"), "jump"
    lo, hi = _FUSE_DT_RANGE_S
    # The samples' own spacing, not their arrivals': poses that arrive in a burst (a loaded
    # link, a vehicle catching up) would otherwise each kick the velocity as if fast.
    dt = min(max((sample.time_usec - est.last_time_usec) / 1e6, lo), hi)
    t_fuse = t - cfg.delay_s
    dp = [_ALPHA * innov[i] if i in axes else 0.0 for i in range(3)]
    dv = [_BETA / dt * innov[i] if i in axes else 0.0 for i in range(3)]
    # The correction is made at the fusion time and carried forward to every later estimate
    # (a velocity change at t_fuse has moved the position by dv * (t_h - t_fuse) since), as
    # EKF2's output predictor does; shifting by dp alone would leave the loop delayed by
    # EKF2_EV_DELAY, and a loop this fast goes unstable with 100 ms of it.
    def moved(th: float, ph: tuple[float, float, float]) -> tuple[float, float, float]:
        lag = max(th - t_fuse, 0.0)
        return tuple(ph[i] + dp[i] + dv[i] * lag for i in range(3))

    p = moved(t, est.p_enu_m)
    v = tuple(est.v_enu_mps[i] + dv[i] for i in range(3))
    hist = tuple((th, moved(th, ph)) for th, ph in est.history)
    var = (1.0 - _ALPHA) * est.var_m2 + _ALPHA * _ALPHA * _obs_var(sample, axes[0], cfg)
    return replace(est, p_enu_m=p, v_enu_mps=v, var_m2=var, t_last_fused_s=t,
                   last_time_usec=sample.time_usec, last_reset=sample.reset_counter,
                   history=hist, fused=est.fused + 1), "fused"


def _obs_var(sample: VisionSample, axis: int, cfg: VisionConfig) -> float:
    floor = cfg.pos_noise_m ** 2
    reported = sample.var_enu_m2[axis]
    if cfg.noise_from_params or not math.isfinite(reported):
        return floor
    return max(reported, floor)
