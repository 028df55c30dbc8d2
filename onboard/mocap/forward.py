"""What the forwarder decides, pure: which pose goes out, as what, and its latency.

* :func:`odometry_of` turns a received pose into the ODOMETRY the autopilot fuses (NED
  position, FRD->NED attitude, a diagonal position covariance, velocity unknown);
* :class:`RateGate` sends the newest pose at a configured rate (PX4 wants 30-50 Hz,
  ArduPilot at least 4 Hz): a mocap streaming faster is thinned, never queued, because a
  queued pose only grows older;
* :class:`LatencyWindow` keeps the recent capture-to-send latencies; its median is what
  EKF2_EV_DELAY should be (PX4: "tune EKF2_EV_DELAY from logs"), see
  :func:`ev_delay_ms`.

Times are seconds on the companion's clock; nothing here reads it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from onboard.mocap.frames import MocapFrame

__all__ = ["Pose", "Odometry", "odometry_of", "RateGate", "LatencyWindow", "ev_delay_ms",
           "EV_DELAY_RANGE_MS"]

#: PX4's EKF2_EV_DELAY range (params_external_vision.yaml).
EV_DELAY_RANGE_MS = (0.0, 300.0)


@dataclass(frozen=True, slots=True)
class Pose:
    """A rigid body's pose as a source delivered it.

    ``t_capture_s`` is when the mocap captured it and ``t_rx_s`` when the forwarder read
    it, both on the companion's clock (s).
    """

    t_capture_s: float
    t_rx_s: float
    p_mocap_m: tuple[float, float, float]
    q_mocap_wxyz: tuple[float, float, float, float]
    frame: int = 0


@dataclass(frozen=True, slots=True)
class Odometry:
    """The ODOMETRY fields of one pose (MAV_FRAME_LOCAL_FRD, child MAV_FRAME_BODY_FRD)."""

    time_usec: int
    p_ned_m: tuple[float, float, float]
    q_ned_frd_wxyz: tuple[float, float, float, float]
    pose_covariance: tuple[float, ...]  # 21: upper triangle of the 6x6 pose covariance
    reset_counter: int = 0


def odometry_of(pose: Pose, frame: MocapFrame, pos_sigma_m: float, att_sigma_rad: float,
                reset_counter: int = 0) -> Odometry:
    """The ODOMETRY of ``pose``: position and attitude converted by ``frame``; the
    covariance says ``pos_sigma_m`` per axis and ``att_sigma_rad`` per angle (PX4 takes the
    larger of it and EKF2_EVP_NOISE / EKF2_EVA_NOISE); ``time_usec`` is the capture time."""
    if not (pos_sigma_m > 0 and att_sigma_rad > 0):
        raise ValueError("pos_sigma_m and att_sigma_rad must be > 0")
    p = frame.position_ned_m(pose.p_mocap_m)
    q = frame.quat_ned_frd(pose.q_mocap_wxyz)
    cov = [0.0] * 21
    # Diagonal entries of the row-major upper triangle: 0, 6, 11, 15, 18, 20.
    for k, i in enumerate((0, 6, 11, 15, 18, 20)):
        cov[i] = (pos_sigma_m if k < 3 else att_sigma_rad) ** 2
    return Odometry(int(round(pose.t_capture_s * 1e6)), tuple(float(x) for x in p),
                    tuple(float(x) for x in q), tuple(cov), reset_counter)


@dataclass(frozen=True, slots=True)
class RateGate:
    """Send at most ``rate_hz``: :meth:`due` says whether a pose read at ``t`` goes out."""

    rate_hz: float
    t_next_s: float = -math.inf

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate_hz) and 1.0 <= self.rate_hz <= 500.0):
            raise ValueError(f"rate_hz must be in [1, 500], got {self.rate_hz!r}")

    def due(self, t: float) -> tuple[RateGate, bool]:
        if t < self.t_next_s:
            return self, False
        period = 1.0 / self.rate_hz
        # Keep the phase (no drift to a lower rate) unless the source paused for a period.
        nxt = self.t_next_s + period if t - self.t_next_s < period else t + period
        return RateGate(self.rate_hz, nxt), True


@dataclass(frozen=True, slots=True)
class LatencyWindow:
    """The last ``size`` capture-to-send latencies (s)."""

    size: int = 500
    values_s: tuple[float, ...] = field(default=())

    def add(self, latency_s: float) -> LatencyWindow:
        if not math.isfinite(latency_s):
            return self
        return LatencyWindow(self.size, (*self.values_s, float(latency_s))[-self.size:])

    def quantile(self, q: float) -> float:
        return float(np.quantile(self.values_s, q)) if self.values_s else math.nan


def ev_delay_ms(window: LatencyWindow, link_s: float = 0.0) -> float:
    """EKF2_EV_DELAY (ms) for the measured latencies: their median plus the companion-to-
    autopilot link ``link_s``, clipped to PX4's range.

    Why the median: EKF2 fuses each pose at ``t_arrival - EKF2_EV_DELAY`` on its delayed
    horizon, so the delay that centres the innovation is the typical age; the spread
    (``quantile(0.99) - median``) is what is left over, a position error of at most
    ``v_max * spread`` that the tracking margin has to hold (docs/deploy.md).
    """
    med = window.quantile(0.5)
    if not math.isfinite(med):
        raise ValueError("no latency measured yet")
    lo, hi = EV_DELAY_RANGE_MS
    return min(max(1e3 * (med + link_s), lo), hi)
