"""A motion-capture system for the bench, pure: truth in, delayed noisy frames out.

Each capture (at ``rate_hz``) measures the vehicle's true pose with white position noise
(``pos_noise_m`` per axis) in the mocap frame (a :class:`onboard.mocap.frames.MocapFrame`,
Y-up by default, as OptiTrack's Motive), is lost with the dropout process, and is otherwise
delivered ``latency`` later, drawn per frame as ``latency_mean_s + jitter`` (normal,
``latency_jitter_s``, never below ``latency_min_s``; frames are delivered in capture
order, as one network stream is). Dropouts come in bursts (a two-state chain: a frame is
lost with probability ``dropout`` in the long run, in bursts of ``dropout_burst_mean``
frames on average), the "fewer frames received than streamed" of labs.

Defaults follow what labs report: Crazyswarm measured 26 ms from mocap to vehicle in all;
a mocap's own capture-to-network latency is a few ms to ~15 ms, which is what is
emulated here (the radio/serial hop to the autopilot is the link's).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from onboard.control.frames import quat_enu_flu_to_ned_frd
from onboard.mocap.frames import MocapFrame
from onboard.mocap.wire import MocapFrameMsg

__all__ = ["MocapEmulatorConfig", "EmulatorState", "capture", "due"]


@dataclass(frozen=True, slots=True)
class MocapEmulatorConfig:
    rate_hz: float = 100.0
    latency_mean_s: float = 0.012
    latency_jitter_s: float = 0.003
    latency_min_s: float = 0.002
    pos_noise_m: float = 0.002
    dropout: float = 0.02
    dropout_burst_mean: float = 3.0
    frame: MocapFrame = field(default_factory=lambda: MocapFrame("y_up"))

    def __post_init__(self) -> None:
        checks = (("rate_hz", 1.0 <= self.rate_hz <= 1000.0),
                  ("latency_mean_s", 0.0 <= self.latency_mean_s <= 1.0),
                  ("latency_jitter_s", 0.0 <= self.latency_jitter_s <= 1.0),
                  ("latency_min_s", 0.0 <= self.latency_min_s <= self.latency_mean_s
                   or self.latency_mean_s == 0.0),
                  ("pos_noise_m", 0.0 <= self.pos_noise_m <= 1.0),
                  ("dropout", 0.0 <= self.dropout < 1.0),
                  ("dropout_burst_mean", self.dropout_burst_mean >= 1.0))
        for name, ok in checks:
            if not ok:
                raise ValueError(f"mocap emulator: {name} = {getattr(self, name)!r} is out "
                                 f"of range")


@dataclass(frozen=True, slots=True)
class EmulatorState:
    """Next capture time, frame counter, dropout state and the frames in flight
    ``(t_due, msg)``, in delivery order."""

    t_next_s: float = 0.0
    frame: int = 0
    dropping: bool = False
    in_flight: tuple[tuple[float, MocapFrameMsg], ...] = ()
    captured: int = 0
    dropped: int = 0


def capture(s: EmulatorState, cfg: MocapEmulatorConfig, t: float, body_id: int,
            p_world_enu_m, q_enu_flu_wxyz, rng: np.random.Generator) -> EmulatorState:
    """Capture at vehicle time ``t`` if one is due. The frame's ``t_capture_unix_s`` holds
    the vehicle time of the capture; the shell stamps the UNIX time when it sends it."""
    if t < s.t_next_s:
        return s
    period = 1.0 / cfg.rate_hz
    nxt = s.t_next_s + period if t - s.t_next_s < period else t + period
    # Two-state burst chain with stationary loss `dropout` and mean burst length L.
    leave = 1.0 / cfg.dropout_burst_mean
    enter = cfg.dropout * leave / (1.0 - cfg.dropout) if cfg.dropout > 0 else 0.0
    u = rng.random()
    dropping = (u >= leave) if s.dropping else (u < enter)
    frame = s.frame + 1
    if dropping:
        return replace(s, t_next_s=nxt, frame=frame, dropping=True, captured=s.captured + 1,
                       dropped=s.dropped + 1)
    p_ned = np.array([p_world_enu_m[1], p_world_enu_m[0], -p_world_enu_m[2]], dtype=float)
    p_ned = p_ned + cfg.pos_noise_m * rng.standard_normal(3)
    p_m = cfg.frame.position_mocap_m(p_ned)
    q_m = cfg.frame.quat_mocap(quat_enu_flu_to_ned_frd(q_enu_flu_wxyz))
    lat = cfg.latency_mean_s + cfg.latency_jitter_s * rng.standard_normal()
    lat = max(lat, cfg.latency_min_s)
    t_due = t + lat
    if s.in_flight:
        t_due = max(t_due, s.in_flight[-1][0])  # one stream: no overtaking
    msg = MocapFrameMsg(body_id, frame, t, tuple(float(x) for x in p_m),
                        tuple(float(x) for x in q_m))
    return replace(s, t_next_s=nxt, frame=frame, dropping=False, captured=s.captured + 1,
                   in_flight=(*s.in_flight, (t_due, msg)))


def due(s: EmulatorState, t: float) -> tuple[EmulatorState, list[MocapFrameMsg]]:
    """The frames whose delivery time has come by ``t``, and the state without them."""
    n = 0
    while n < len(s.in_flight) and s.in_flight[n][0] <= t + 1e-12:
        n += 1
    if n == 0:
        return s, []
    return replace(s, in_flight=s.in_flight[n:]), [m for _, m in s.in_flight[:n]]

