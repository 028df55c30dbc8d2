"""The onboard process: one per agent, the same code on the bench and in flight.

``giveway onboard --config FILE`` connects to the autopilot, waits for its heartbeat,
arms, streams setpoints, requests OFFBOARD, takes off to the mission's start point and
then runs, at a fixed rate, telemetry -> filter -> control unit -> controller ->
SET_ATTITUDE_TARGET, talking to the peer agent over the radio and writing the run
folder (the same MCAP topics as the lockstep simulator).

Split in two:

* :class:`OnboardCore` is the loop body as a deterministic object over injected inputs:
  ``step(t, telemetry, inbox, stop_requested) -> CoreOutput``.  It never reads a clock
  or a socket; tests drive it with synthetic telemetry on a simulated clock.
* :class:`Runtime` is the shell: sockets, deadline scheduling, period-jitter and overrun
  measurement (``/loop``), signals, the flight log.

Time base
---------
``t`` [s] is common to both agents: ``t = 0`` is the mission start, the UNIX time
``run_epoch_unix_s`` of the config (the bench passes one epoch to both agents; in flight
the companions' clocks are NTP/chrony-synchronised).  It is read from the monotonic
clock, offset once at start-up, so a clock step during the flight does not jump ``t``.
Pre-flight (connect, arm, OFFBOARD, take-off) happens at ``t < 0``; the run folder holds
the mission, ``t >= 0``, and the pre-flight milestones as one ``preflight`` event at the
first logged step.
"""

from __future__ import annotations

import argparse
import json
import math
import select
import signal
import socket
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from onboard import autopilot as ap
from onboard.agent_config import AgentConfig, ConfigError, load_agent_config
from onboard.bezier import BezierCurve
from onboard.trajectory import Trajectory

# Pre-OFFBOARD proof-of-life setpoint: level, idle thrust (what MAVSDK's examples send).
IDLE_THRUST_NORM = 0.05
# Take-off: rest-to-rest degree-9 segment (zero a, j, s at both ends, Assumption 1.4).
# Its peak speed is 9 * C(8, 4) / 2**8 = 2.461 times the mean speed D / T, its peak
# acceleration 9.372 D / T**2 (max of the second derivative of the 0,0,0,0,0,1,1,1,1,1
# Bernstein polynomial, at u = 0.311, found by dense sampling with numpy).
_REST_TO_REST_PEAK_V = 9 * 70 / 256
_REST_TO_REST_PEAK_A = 9.372
TAKEOFF_V_MAX_MPS = 1.5
TAKEOFF_A_MAX_MPS2 = 1.5
PREFLIGHT_DEFAULT_S = 15.0


def rest_to_rest(p0: np.ndarray, p1: np.ndarray, t0: float, t1: float) -> Trajectory:
    """Degree-9 Bézier from rest at ``p0`` (time ``t0``) to rest at ``p1`` (``t1``) [m, s]."""
    pts = np.vstack([np.tile(p0, (5, 1)), np.tile(p1, (5, 1))])
    return Trajectory([BezierCurve(pts, t0, t1)])


def takeoff_duration_s(distance_m: float) -> float:
    """Shortest rest-to-rest duration [s] within the take-off speed and acceleration caps."""
    by_v = _REST_TO_REST_PEAK_V * distance_m / TAKEOFF_V_MAX_MPS
    by_a = math.sqrt(_REST_TO_REST_PEAK_A * distance_m / TAKEOFF_A_MAX_MPS2)
    return max(by_v, by_a, 1.0)


# ----------------------------------------------------------------------- the pure core


class Guidance(Protocol):
    """What produces the agent's reference trajectory once the mission runs (``t >= 0``).

    Implemented by :class:`SoloGuidance` (fly the desired trajectory alone) and
    :class:`UnitGuidance` (the thesis' control unit ``A_S`` or ``A_G``).
    """

    def start_point(self) -> np.ndarray:
        """Position [m, ENU] the agent must be at when the mission starts (t = 0)."""

    def step(self, t: float, local: Any, inbox: Sequence[Any]) -> GuidanceStep:
        """Advance to ``t`` [s] with the local state and the peer messages received."""


@dataclass(frozen=True, slots=True)
class GuidanceStep:
    """One guidance step: the trajectory to track (``W``, ENU, flat outputs up to snap),
    messages to send to the peer, and what to log (events, prediction, delay estimate)."""

    trajectory: Any
    outbox: tuple[Any, ...] = ()
    events: tuple[tuple[str, dict], ...] = ()
    prediction: Any = None
    delay: Any = None
    trajectory_changed: bool = False


@dataclass(frozen=True, slots=True)
class LogRecord:
    """A record for the run folder: ``topic`` of docs/run-folder.md, time ``t`` [s]."""

    topic: str
    t: float
    fields: dict


@dataclass(frozen=True, slots=True)
class CoreOutput:
    """What the shell must do after one :meth:`OnboardCore.step`.

    ``setpoint`` is None when nothing may be streamed (before the autopilot is found,
    after control was lost or taken away).  ``done`` ends the process.
    """

    commands: tuple[ap.CommandRequest, ...]
    setpoint: ap.AttitudeTarget | None
    outbox: tuple[Any, ...]
    records: tuple[LogRecord, ...]
    done: bool
    phase: ap.Phase


@dataclass(slots=True)
class _Milestones:
    """Pre-flight times [s, common base, negative before the mission] for the log."""

    items: dict = field(default_factory=dict)
    logged: bool = False


@dataclass(frozen=True, slots=True)
class LocalState:
    """The agent's own estimated state, world frame: position [m, ENU], velocity [m/s],
    acceleration [m/s^2], attitude ``q_wxyz`` (FLU -> ENU) at time ``t`` [s]."""

    t: float
    p_enu_m: np.ndarray
    v_enu_mps: np.ndarray
    a_enu_mps2: np.ndarray
    q_wxyz: np.ndarray


@dataclass(frozen=True, slots=True)
class TrackOutput:
    """Controller output the shell turns into SET_ATTITUDE_TARGET (ENU/FLU).

    ``saturated`` / ``feasible`` come from the controller: the reference asked for more
    tilt or thrust than the vehicle has and the command was clamped.
    """

    q_sp_wxyz: np.ndarray
    thrust_norm: float
    body_rates_ff_radps: np.ndarray
    saturated: bool
    feasible: bool
    fields: dict


class Tracker(Protocol):
    """Estimation and control of one vehicle: telemetry in, attitude/thrust out."""

    def observe(self, position: ap.LocalPosition | None,
                attitude: ap.Attitude | None) -> None:
        """Feed the latest telemetry (world frame ENU, already offset by the origin)."""

    def estimate(self, t: float) -> LocalState | None:
        """State estimate at ``t`` [s]; None until a position has arrived."""

    def control(self, t: float, ref: np.ndarray, state: LocalState) -> TrackOutput:
        """Track ``ref`` (5, 3) = position, velocity, acceleration, jerk, snap [ENU]."""


@dataclass(frozen=True, slots=True)
class CoreParams:
    """Fixed parameters of :class:`OnboardCore`.

    ``origin_enu_m`` (3,) offsets the autopilot's local frame into the world;
    ``duration_s`` ends the mission (land) at ``t >= duration_s``.
    """

    supervisor: ap.SupervisorConfig
    origin_enu_m: np.ndarray
    duration_s: float


class OnboardCore:
    """The onboard loop body, deterministic over its inputs.

    Parameters
    ----------
    params : CoreParams
    guidance : Guidance
        Solo follower or control unit; stepped from the mission start on.
    tracker : Tracker
        Filter + flatness controller.
    t_start : float
        Time [s] of the first step (negative: before the mission start).
    """

    def __init__(self, params: CoreParams, guidance: Guidance, tracker: Tracker,
                 t_start: float) -> None:
        self.params = params
        self.guidance = guidance
        self.tracker = tracker
        self.sup = ap.initial_supervisor_state(t_start)
        self._position: ap.LocalPosition | None = None
        self._attitude: ap.Attitude | None = None
        self._takeoff: Trajectory | None = None
        self._hold: Trajectory | None = None
        self._t_mission: float | None = None
        self._inbox: list[Any] = []
        self._last_traj: Any = None
        self._was_saturated = False
        self._preflight: dict[str, float] = {}
        self._preflight_logged = False
        self._events: list[LogRecord] = []
        self._last_delay: Any = None
        self.guidance_error: str | None = None  # set when the control unit raised
        # Retry spacing of the radio, 2 tau_max as in the lockstep simulator (method.md
        # section 8), capped by control_unit.TAU_CAP_S; None until the unit estimates.
        self.radio_spacing_s: float | None = None

    # -- helpers -------------------------------------------------------------------------

    def _event(self, t: float, kind: str, **details: Any) -> None:
        if t < 0.0:
            # Before the mission: keep the first time of each milestone for the preflight
            # record (the run folder starts at t = 0).
            self._preflight.setdefault(kind, round(t, 3))
        else:
            self._events.append(LogRecord("/events", t, {"type": kind, "details": details}))

    def _to_world(self, item: ap.Telemetry) -> ap.Telemetry:
        if isinstance(item, ap.LocalPosition):
            return ap.LocalPosition(item.t, item.time_boot_s, item.p_enu_m
                                    + self.params.origin_enu_m, item.v_enu_mps)
        return item

    def _idle_setpoint(self) -> ap.AttitudeTarget:
        q = np.array([1.0, 0.0, 0.0, 0.0])
        if self._attitude is not None:
            from onboard import frames
            q = frames.quat_from_yaw(frames.yaw_from_quat(self._attitude.q_wxyz))
        return ap.attitude_target(q, IDLE_THRUST_NORM, np.zeros(3))

    # -- the step ------------------------------------------------------------------------

    def step(self, t: float, telemetry: Sequence[ap.Telemetry], inbox: Sequence[Any],
             stop_requested: bool) -> CoreOutput:
        """Advance the agent to ``t`` [s].

        Parameters
        ----------
        t : float
            Now on the common time base [s] (non-decreasing).
        telemetry : sequence of Telemetry
            Autopilot messages received since the last step (local frame).
        inbox : sequence
            Decoded peer messages received since the last step.
        stop_requested : bool
            SIGINT/SIGTERM: land and finish.
        """
        self._events = []
        self.receive(inbox)
        telemetry = [self._to_world(item) for item in telemetry]
        for item in telemetry:
            if isinstance(item, ap.LocalPosition):
                self._position = item
            elif isinstance(item, ap.Attitude):
                self._attitude = item
            elif isinstance(item, ap.StatusText):
                self._event(t, "autopilot.statustext", text=item.text, severity=item.severity)
        stop = stop_requested or t >= self.params.duration_s or self.guidance_error is not None
        self.sup, sup_out = ap.supervise(self.sup, t, telemetry, stop, self.params.supervisor)
        for ev in sup_out.events:
            self._event(t, ev.kind, detail=ev.detail)
        self.tracker.observe(self._position, self._attitude)
        state = self.tracker.estimate(t)

        records: list[LogRecord] = []
        outbox: tuple[Any, ...] = ()
        setpoint: ap.AttitudeTarget | None = None
        if self.sup.streaming:
            if state is None or not (self.sup.in_control or self.sup.phase is ap.Phase.LANDING):
                setpoint = self._idle_setpoint()
            else:
                ref, outbox, records = self._reference(t, state)
                track = self.tracker.control(t, ref, state)
                setpoint = ap.attitude_target(track.q_sp_wxyz, track.thrust_norm,
                                              track.body_rates_ff_radps)
                flagged = track.saturated or not track.feasible or setpoint.clamped
                if flagged and not self._was_saturated:
                    self._event(t, "setpoint_clamped", saturated=track.saturated,
                                feasible=track.feasible, clamped=setpoint.clamped)
                self._was_saturated = flagged
                if t >= 0.0:
                    records.append(LogRecord("/setpoint", t, {
                        "q_sp": track.q_sp_wxyz, "thrust_norm": setpoint.thrust_norm,
                        "rates_radps": track.body_rates_ff_radps, "p_ref": ref[0],
                        "v_ref": ref[1], "a_ref": ref[2], "saturated": track.saturated,
                        "feasible": track.feasible, "clamped": setpoint.clamped,
                        **track.fields}))
        if t >= 0.0 and state is not None:
            p_meas = self._position.p_enu_m if self._position is not None else state.p_enu_m
            v_meas = self._position.v_enu_mps if self._position is not None else state.v_enu_mps
            records.insert(0, LogRecord("/state", t, {
                "p": p_meas, "v": v_meas, "p_est": state.p_enu_m, "v_est": state.v_enu_mps,
                "a_est": state.a_enu_mps2, "q": state.q_wxyz,
                "phase": self.sup.phase.value}))
        if t >= 0.0 and not self._preflight_logged:
            self._preflight_logged = True
            self._events.insert(0, LogRecord("/events", t, {"type": "preflight",
                                                            "details": dict(self._preflight)}))
        done = self.sup.phase in ap.TERMINAL_PHASES
        return CoreOutput(commands=sup_out.commands, setpoint=setpoint, outbox=outbox,
                          records=tuple(self._events + records), done=done,
                          phase=self.sup.phase)

    def _reference(self, t: float, state: LocalState
                   ) -> tuple[np.ndarray, tuple[Any, ...], list[LogRecord]]:
        """Reference (5, 3) for the controller: take-off, then the mission, then hold."""
        records: list[LogRecord] = []
        if self.sup.phase is ap.Phase.LANDING or self.guidance_error is not None:
            if self._hold is None:
                self._hold = Trajectory.hover(state.p_enu_m, t, t + 1.0)
            return self._hold.flat_outputs(t), (), records
        if self._takeoff is None:
            start = np.asarray(self.guidance.start_point(), dtype=float)
            distance = float(np.linalg.norm(start - state.p_enu_m))
            # Arrive at the mission start t = 0; when OFFBOARD came too late for that,
            # arrive as soon as the take-off caps allow and start the mission then.
            t_arrive = max(0.0, t + takeoff_duration_s(distance))
            if t_arrive > 0.0:
                self._event(t, "late_start", arrive_s=t_arrive, distance_m=distance)
            self._takeoff = rest_to_rest(state.p_enu_m, start, t, t_arrive)
            self._t_mission = t_arrive
            self._event(t, "takeoff", to=start, arrive_s=t_arrive)
        if t < 0.0:
            return self._takeoff.flat_outputs(t), (), records
        # From t = 0 the control unit runs on the mission's clock even if the take-off is
        # late: its requests and replies keep their schedule; the vehicle joins the unit's
        # trajectory once it has arrived.
        inbox, self._inbox = self._inbox, []
        try:
            step = self.guidance.step(t, state, inbox)
        except Exception as exc:  # any failure of the unit ends its control, never the loop
            # The control unit's guarantees are gone with it: brake to a hover where the
            # vehicle is and land (the next step's supervisor call requests AUTO.LAND).
            self.guidance_error = f"{type(exc).__name__}: {exc}"
            self._event(t, "guidance_failed", error=self.guidance_error[:500])
            self._hold = Trajectory.hover(state.p_enu_m, t, t + 1.0)
            return self._hold.flat_outputs(t), (), records
        if self._last_traj is None or step.trajectory_changed:
            self._last_traj = step.trajectory
            records.append(LogRecord("/trajectory", t, {"trajectory": step.trajectory}))
        if step.delay is not None:
            self.radio_spacing_s = max(2.0 * min(float(step.delay["tau_max_s"]), 1.0), 0.02)
        for kind, details in step.events:
            self._event(t, kind, **details)
        if step.prediction is not None:
            records.append(LogRecord("/prediction", t, {"prediction": step.prediction}))
        if step.delay is not None and step.delay != self._last_delay:
            self._last_delay = step.delay
            records.append(LogRecord("/delay", t, {"delay": step.delay}))
        ref = (self._takeoff if t < self._t_mission else step.trajectory).flat_outputs(t)
        return ref, tuple(step.outbox), records

    def receive(self, messages: Sequence[Any]) -> None:
        """Queue received peer messages (``onboard.radio.Received``, with ``.msg`` and
        ``.t_rx_s``) for the guidance; kept until the mission starts."""
        self._inbox.extend(messages)
        del self._inbox[:-256]  # bounded: a flood before the mission must not grow memory



# --------------------------------------------------------------------------- the shell


class RunClock:
    """Common time base: ``t = 0`` at the UNIX time ``epoch_unix_s``, read from the
    monotonic clock (offset once here, so NTP steps during the run do not move ``t``)."""

    def __init__(self, epoch_unix_s: float) -> None:
        self._mono_at_epoch = time.monotonic() - (time.time() - epoch_unix_s)

    def __call__(self) -> float:
        return time.monotonic() - self._mono_at_epoch

    def monotonic_of(self, t: float) -> float:
        return t + self._mono_at_epoch


@dataclass(slots=True)
class LoopStats:
    """Period jitter and overruns of the fixed-rate loop, over the last window."""

    period_s: float
    jitter_s: list[float] = field(default_factory=list)
    compute_s: list[float] = field(default_factory=list)
    overruns: int = 0
    ticks: int = 0
    cpu_s0: float = 0.0
    wall_s0: float = 0.0

    def summary(self, cpu_s: float, wall_s: float) -> dict[str, float]:
        jit = np.abs(np.asarray(self.jitter_s)) if self.jitter_s else np.zeros(1)
        comp = np.asarray(self.compute_s) if self.compute_s else np.zeros(1)
        span = max(wall_s - self.wall_s0, 1e-9)
        return {"ticks": self.ticks, "overruns": self.overruns,
                "jitter_p50_s": float(np.percentile(jit, 50)),
                "jitter_p99_s": float(np.percentile(jit, 99)),
                "jitter_max_s": float(jit.max()),
                "compute_p50_s": float(np.percentile(comp, 50)),
                "compute_p99_s": float(np.percentile(comp, 99)),
                "cpu_share": (cpu_s - self.cpu_s0) / span}


class Runtime:
    """The onboard process around :class:`OnboardCore`.

    Parameters
    ----------
    config : AgentConfig
    run_dir : Path
        Where ``<agent>.mcap`` goes (the bench passes the shared run folder).

    Opens nothing in ``__init__``; :meth:`run` owns every socket and file and closes them
    on the way out (normal end, failsafe, signal or exception).
    """

    def __init__(self, config: AgentConfig, run_dir: Path,
                 metadata: dict[str, str] | None = None) -> None:
        self.config = config
        self.run_dir = Path(run_dir)
        self.metadata = dict(metadata or {})
        self._stop_signals = 0
        self._wake_r: socket.socket | None = None

    def request_stop(self, *_: Any) -> None:
        """Signal handler: first signal lands, a second one abandons the landing wait."""
        self._stop_signals += 1

    def run(self, core_factory: Any) -> int:
        """Run the loop until done; return the process exit code.

        ``core_factory(t_start, radio_present) -> OnboardCore`` builds the core (the CLI
        passes :func:`build_core`; tests may pass their own wiring of the same parts).
        """
        from onboard.flightlog import RunLogger

        cfg = self.config
        epoch = cfg.run_epoch_unix_s or (time.time() + PREFLIGHT_DEFAULT_S)
        clock = RunClock(epoch)
        link = ap.AutopilotLink(cfg.autopilot.url, cfg.sysid,
                                signing_key=_read_signing_key(cfg.autopilot.signing_key_file))
        logger = RunLogger(self.run_dir, cfg.agent, metadata={
            "role": cfg.role, "sysid": str(cfg.sysid), "scenario": cfg.scenario,
            "run_epoch_unix_s": repr(epoch), "loop_rate_hz": repr(cfg.loop_rate_hz),
            "shell": "bench" if cfg.autopilot.url.startswith("udp") else "flight",
            **self.metadata})
        radio = None
        wake_r, wake_w = socket.socketpair()
        wake_r.setblocking(False)
        wake_w.setblocking(False)
        old_handlers = {s: signal.signal(s, self.request_stop)
                        for s in (signal.SIGINT, signal.SIGTERM)}
        old_wakeup = signal.set_wakeup_fd(wake_w.fileno(), warn_on_full_buffer=False)
        try:
            # Build first (the planner and units take seconds on a small computer), then
            # open the sockets, so nothing queues up unread meanwhile.
            core = core_factory(clock(), cfg.radio is not None)
            link.open(time.time())
            if cfg.radio is not None:
                radio = _open_radio(cfg, clock, logger)
            return self._loop(core, clock, link, radio, logger, wake_r)
        finally:
            signal.set_wakeup_fd(old_wakeup)
            for s, h in old_handlers.items():
                signal.signal(s, h)
            wake_r.close()
            wake_w.close()
            link.close()
            if radio is not None:
                radio.close()
            logger.close()

    def _loop(self, core: OnboardCore, clock: RunClock, link: ap.AutopilotLink, radio: Any,
              logger: Any, wake: socket.socket) -> int:
        from onboard.messages import MessageKind

        cfg = self.config
        period = cfg.period_s
        t_first = clock()
        k = 0
        stats = LoopStats(period, cpu_s0=time.process_time(), wall_s0=time.monotonic())
        t_last_tick: float | None = None
        t_next_heartbeat = t_first
        t_next_stats = math.floor(t_first) + 1.0
        boot_mono = time.monotonic()
        fds = [wake]
        while True:
            deadline = t_first + k * period
            # Sleep until the deadline; the wake-up socket makes a signal end the wait.
            while (remaining := deadline - clock()) > 0.0:
                ready, _, _ = select.select(fds, [], [], remaining)
                if ready:
                    _drain(wake)
            t = clock()
            tick_start = time.perf_counter()
            telemetry = link.poll(t)
            inbox = radio.poll(t) if radio is not None else []
            out = core.step(t, telemetry, inbox, self._stop_signals > 0)
            for cmd in out.commands:
                link.send_command(cmd)
            if out.setpoint is not None:
                link.send_attitude_target(int((time.monotonic() - boot_mono) * 1e3),
                                          out.setpoint)
            if t >= t_next_heartbeat:
                link.send_heartbeat()
                t_next_heartbeat = t + 1.0
            if radio is not None:
                if core.radio_spacing_s is not None:
                    radio.core.set_spacing(core.radio_spacing_s)
                for msg in out.outbox:
                    # S_S is retried by the radio until ACKed; requests are retried by the
                    # event generator itself (new seq, 2 tau_max), as in the lockstep.
                    radio.send(msg, reliable=msg.kind is MessageKind.STAND_ON_DATA)
            for rec in out.records:
                _write(logger, rec)
            compute = time.perf_counter() - tick_start
            overrun = clock() > deadline + period
            dt = t - t_last_tick if t_last_tick is not None else period
            t_last_tick = t
            stats.ticks += 1
            stats.jitter_s.append(t - deadline)
            stats.compute_s.append(compute)
            stats.overruns += overrun
            if t >= 0.0:
                logger.log("/loop", t, {"dt_s": dt, "compute_s": compute, "overrun": overrun,
                                        "jitter_s": t - deadline})
            if t >= t_next_stats:
                summary = stats.summary(time.process_time(), time.monotonic())
                summary.update(chunks_in=link.counters.chunks_in,
                               frames_in=link.counters.frames_in,
                               malformed_in=link.counters.malformed_in,
                               phase=out.phase.value)
                if radio is not None:
                    rs = radio.stats()
                    summary.update(radio_received=rs.received, radio_sent=rs.datagrams_sent,
                                   radio_rejected=sum(rs.decode_errors.values()))
                if t >= 0.0:
                    logger.log("/loop_stats", t, summary)
                stats = LoopStats(period, cpu_s0=time.process_time(), wall_s0=time.monotonic())
                t_next_stats += 1.0
            if out.done or self._stop_signals > 1:
                if core.guidance_error is not None:
                    print(f"giveway onboard: control unit failed: {core.guidance_error}",
                          file=sys.stderr)
                    return 5
                return _exit_code(out.phase, self._stop_signals)
            # Deadline scheduling: the next deadline is the next multiple of the period
            # after now, so an overrun skips ticks instead of bursting to catch up.
            k = max(k + 1, math.ceil((clock() - t_first) / period))


def _exit_code(phase: ap.Phase, signals: int) -> int:
    if phase is ap.Phase.DONE or signals:
        return 0
    return {ap.Phase.CONTROL_TAKEN: 3, ap.Phase.LINK_LOST: 4}.get(phase, 2)


def _drain(sock: socket.socket) -> None:
    try:
        while sock.recv(512):
            pass
    except (BlockingIOError, InterruptedError):
        pass


def _write(logger: Any, rec: LogRecord) -> None:
    f = rec.fields
    if rec.topic == "/state":
        logger.state(rec.t, f["p"], f["v"], f["p_est"], f["v_est"],
                     **{k: v for k, v in f.items() if k not in ("p", "v", "p_est", "v_est")})
    elif rec.topic == "/events":
        logger.event(rec.t, f["type"], **f["details"])
    elif rec.topic == "/trajectory":
        logger.trajectory(rec.t, f["trajectory"])
    elif rec.topic == "/prediction":
        pred = f["prediction"]
        logger.prediction(rec.t, pred.to_log(), t_data=pred.t_s)
    elif rec.topic == "/delay":
        logger.log("/delay", rec.t, _delay_record(f["delay"]))
    else:
        logger.log(rec.topic, rec.t, f)


def _delay_record(delay: Any) -> dict:
    if isinstance(delay, dict):
        return delay
    return {"tau_max_s": float(getattr(delay, "tau_max_s", float("nan")))}


def _read_signing_key(path: Path | None) -> bytes | None:
    if path is None:
        return None
    from onboard.messages import load_psk

    return load_psk(path)


def _open_radio(cfg: AgentConfig, clock: RunClock, logger: Any) -> Any:
    from onboard.messages import Codec, LinkKeys, counter_start_from_unix_ns, load_psk
    from onboard.radio import UdpRadio

    keys = LinkKeys.from_psk(load_psk(cfg.radio.key_file), cfg.sysid, cfg.radio.peer_sysid)
    codec = Codec(keys, counter_start=counter_start_from_unix_ns(time.time_ns()))

    def on_packet(record: dict) -> None:
        # Datagrams that fail authentication are counted (radio_rejected in /loop_stats),
        # not logged one by one: a flood must not fill the log.
        if record.get("t", -1.0) >= 0.0 and record.get("kind") != "rejected":
            rec = dict(record)
            logger.radio(rec.pop("t"), rec.pop("direction"), rec.pop("kind"), rec.pop("seq"),
                         rec.pop("nbytes"), rec.pop("delivered", None), **rec)

    # The jitter of the retry spacing only de-correlates retries; its seed need not be
    # secret, but two agents must not share it.
    rng = np.random.default_rng([cfg.sysid, time.time_ns()])
    return UdpRadio(cfg.radio.local, cfg.radio.peer, codec, clock=clock, rng=rng,
                    on_packet=on_packet)


# ----------------------------------------------------------------------- the wiring


def _shift_trajectory(traj: Trajectory, dt_s: float) -> Trajectory:
    return Trajectory([BezierCurve(s.points, s.t0 + dt_s, s.t1 + dt_s) for s in traj.segments])


class ThreadedGuidance:
    """Runs a :class:`Guidance` in a worker thread, so that a slow step (a planning or
    prediction event can take tens of milliseconds in Python) never stalls the 100-250 Hz
    tracking loop.

    Each loop tick submits ``(t, local, inbox)`` when the worker is idle and waits for it
    at most ``budget_s``: a fast step (the usual case, ~1 ms) is used in the same tick; a
    slow one is picked up at a later tick while the controller keeps tracking the last
    trajectory.  Every finished step's outbox and events are handed out exactly once.
    The unit runs on the times it was given, so a late result is a computation delay,
    which the thesis' delay bound includes.  Peer messages arriving while the worker is
    busy are queued for its next step.  The first step is always waited for.  The
    lockstep and the tests use guidance synchronously (deterministic); only the process
    shell wraps it.

    Parameters
    ----------
    inner : Guidance
    budget_s : float
        Longest wait [s] for a step within the tick that submitted it.
    """

    def __init__(self, inner: Guidance, budget_s: float) -> None:
        self.inner = inner
        self.budget_s = float(budget_s)
        self._cv = threading.Condition()
        self._request: tuple[float, Any, list] | None = None
        self._done: list[GuidanceStep] = []
        self._error: BaseException | None = None
        self._queued: list[Any] = []
        self._last: GuidanceStep | None = None
        self._thread: threading.Thread | None = None
        self.late_steps = 0  # steps not finished within their tick's budget

    def start_point(self) -> np.ndarray:
        return self.inner.start_point()

    def _work(self) -> None:
        while True:
            with self._cv:
                while self._request is None:
                    self._cv.wait()
                t, local, inbox = self._request
            try:
                result = self.inner.step(t, local, inbox)
            except BaseException as exc:  # re-raised in the loop thread, never swallowed
                with self._cv:
                    self._error, self._request = exc, None
                    self._cv.notify_all()
                return
            with self._cv:
                self._done.append(result)
                self._request = None
                self._cv.notify_all()

    def step(self, t: float, local: Any, inbox: Sequence[Any]) -> GuidanceStep:
        if self._thread is None:
            self._thread = threading.Thread(target=self._work, name="guidance", daemon=True)
            self._thread.start()
        with self._cv:
            self._queued.extend(inbox)
            submitted = self._request is None and self._error is None
            if submitted:
                self._request, self._queued = (t, local, self._queued), []
                self._cv.notify_all()
                budget = None if self._last is None else self.budget_s
                finished = self._cv.wait_for(
                    lambda: self._request is None or self._error is not None, budget)
                self.late_steps += not finished
            if self._error is not None:
                raise self._error
            done, self._done = self._done, []
        if not done:
            return GuidanceStep(trajectory=self._last.trajectory)
        self._last = done[-1]
        if len(done) == 1:
            return done[0]
        return GuidanceStep(
            trajectory=done[-1].trajectory,
            outbox=tuple(m for d in done for m in d.outbox),
            events=tuple(e for d in done for e in d.events),
            prediction=done[-1].prediction, delay=done[-1].delay,
            trajectory_changed=any(d.trajectory_changed for d in done))


class SoloGuidance:
    """Fly one desired trajectory alone (no peer, no radio): ``role = "solo"``."""

    def __init__(self, trajectory: Any) -> None:
        self.trajectory = trajectory

    def start_point(self) -> np.ndarray:
        return np.asarray(self.trajectory.flat_outputs(self.trajectory.t0)[0], dtype=float)

    def step(self, t: float, local: Any, inbox: Sequence[Any]) -> GuidanceStep:
        return GuidanceStep(trajectory=self.trajectory)


def add_cli(sub: Any) -> None:
    """``giveway onboard --config FILE``: the onboard process of one agent."""
    p = sub.add_parser("onboard", help="run the onboard process of one agent (bench or flight)",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("--config", required=True, type=Path, help="agent config file (TOML)")
    p.add_argument("--run-dir", type=Path, default=None,
                   help="run folder (default: <log_dir>/<run_name or date-time>)")
    p.add_argument("--epoch", type=float, default=None,
                   help="override run_epoch_unix_s: UNIX time of t = 0 (the mission start)")
    p.add_argument("--check", action="store_true",
                   help="validate the config, key files, scenario and vehicle, then exit")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        cfg = load_agent_config(args.config)
    except ConfigError as exc:
        print(f"giveway onboard: {exc}", file=sys.stderr)
        return 2
    if args.epoch is not None:
        from dataclasses import replace

        cfg = replace(cfg, run_epoch_unix_s=float(args.epoch))
    try:
        parts = load_parts(cfg)
    except (ValueError, OSError) as exc:
        print(f"giveway onboard: {args.config}: {exc}", file=sys.stderr)
        return 2
    if args.check:
        try:
            build_core(cfg, parts, 0.0)  # pure: builds the units and the controller too
        except (ValueError, NotImplementedError) as exc:
            print(f"giveway onboard: {args.config}: {exc}", file=sys.stderr)
            return 2
        print(f"{args.config}: ok: role {cfg.role}, sysid {cfg.sysid}, autopilot "
              f"{cfg.autopilot.url}, scenario {parts.scenario_name}, "
              f"{cfg.loop_rate_hz:g} Hz, mission {parts.duration_s:g} s")
        return 0
    run_dir = args.run_dir or (cfg.log_dir / (cfg.run_name or time.strftime(
        "%Y%m%d-%H%M%S", time.gmtime()) + f"-{parts.scenario_name}"))
    sc = parts.scenario
    rt = Runtime(cfg, run_dir, metadata={
        "s_min_m": repr(float(sc.separation.s_min_m)),
        "s_max_m": repr(float(sc.separation.s_max_m)),
        "seed": str(int(sc.seed)), "duration_s": repr(parts.duration_s),
        "scenario": json.dumps(sc.name)})
    # The loop thread must get the interpreter back quickly from the guidance worker:
    # 1 ms instead of CPython's 5 ms switch interval bounds the jitter this adds.
    sys.setswitchinterval(0.001)
    try:
        code = rt.run(lambda t0, _radio: build_core(cfg, parts, t0, threaded=True))
    except (ValueError, OSError) as exc:  # bad wiring or a port taken: say which, no trace
        print(f"giveway onboard: {args.config}: {exc}", file=sys.stderr)
        return 2
    print(f"giveway onboard: {cfg.agent}: finished with code {code}; log in {run_dir}",
          file=sys.stderr)
    return code


@dataclass(frozen=True, slots=True)
class Parts:
    """Everything the core is built from, loaded and validated before any socket opens."""

    scenario: Any
    scenario_name: str
    vehicle: Any
    duration_s: float
    role_spec: Any


def load_parts(cfg: AgentConfig) -> Parts:
    """Load scenario, vehicle and keys named by ``cfg``; raise ValueError/OSError naming them.

    The scenario loader lives in ``offboard.scenarios`` (the ground side writes scenarios);
    the onboard process needs the same file, so it imports that one module lazily.
    """
    from offboard.scenarios import load_scenario
    from onboard.vehicle_params import load_vehicle

    scenario = load_scenario(cfg.scenario)
    vehicle = load_vehicle(cfg.vehicle)
    if cfg.radio is not None:
        from onboard.messages import load_psk

        load_psk(cfg.radio.key_file)
    _read_signing_key(cfg.autopilot.signing_key_file)
    spec = scenario.giveway if cfg.role == "give_way" else scenario.standon
    duration = cfg.duration_s if cfg.duration_s is not None else float(scenario.duration_s)
    return Parts(scenario=scenario, scenario_name=scenario.name, vehicle=vehicle,
                 duration_s=duration, role_spec=spec)


class FlightTracker:
    """:class:`Tracker` from autopilot telemetry, the position filter and the flatness
    controller.

    Every new LOCAL_POSITION_NED (position and velocity, 30 Hz on PX4's onboard link) is
    fused by ``onboard.estimation.PositionFilter``; between fixes the filter predicts to
    the control step's time, so the controller sees the state of now, and the control unit
    gets the estimate with its acceleration.  Attitude and body rates come straight from
    ATTITUDE_QUATERNION (the autopilot's EKF already filtered them).

    Parameters
    ----------
    vehicle : VehicleParams
    dt_s : float
        Control period [s] (the filter's nominal step).
    tilt_max_deg : float
        Tilt limit ``phi_max`` (thesis (1.8)) of the commanded thrust vector [deg]: the
        agent's planning limit from the scenario.
    pos_sigma_m, vel_sigma_mps : float
        Noise of the autopilot's position [m] and velocity [m/s] estimates per axis.
    accel_noise : float
        Jerk noise intensity of the filter [m/s^2 per sqrt(s)]: a quadrotor changes its
        acceleration by several m/s^2 within a second.
    """

    def __init__(self, vehicle: Any, dt_s: float, tilt_max_deg: float = 35.0,
                 pos_sigma_m: float = 0.02, vel_sigma_mps: float = 0.05,
                 accel_noise: float = 5.0) -> None:
        from onboard.controller import ControllerGains, ControllerState, FlatnessController
        from onboard.estimation import PositionFilter

        self.controller = FlatnessController(vehicle, ControllerGains(control_period_s=dt_s),
                                             tilt_max_deg=tilt_max_deg)
        self.ctrl_state = ControllerState()
        self.filter = PositionFilter(dt_s, accel_noise, pos_sigma_m, vel_sigma_mps)
        self._pos: ap.LocalPosition | None = None
        self._att: ap.Attitude | None = None
        self.rejected = 0

    def observe(self, position: ap.LocalPosition | None, attitude: ap.Attitude | None) -> None:
        if position is not None and position is not self._pos:
            if self.filter.t is None or position.t >= self.filter.t:
                _, report = self.filter.update(position.t, position.p_enu_m, position.v_enu_mps)
                self.rejected += not report.accepted
            self._pos = position
        self._att = attitude

    def estimate(self, t: float) -> LocalState | None:
        if self._pos is None:
            return None
        est = self.filter.predict(max(t, self.filter.t))
        q = self._att.q_wxyz if self._att is not None else np.array([1.0, 0.0, 0.0, 0.0])
        return LocalState(t=t, p_enu_m=est.p_m, v_enu_mps=est.v_mps, a_enu_mps2=est.a_mps2,
                          q_wxyz=q)

    def control(self, t: float, ref: np.ndarray, state: LocalState) -> TrackOutput:
        from onboard.controller import VehicleEstimate

        w = self._att.rates_flu_radps if self._att is not None else np.zeros(3)
        est = VehicleEstimate(state.p_enu_m, state.v_enu_mps, state.q_wxyz, w)
        self.ctrl_state, out = self.controller.step(t, ref, est, self.ctrl_state)
        return TrackOutput(q_sp_wxyz=out.q_sp_wxyz, thrust_norm=out.thrust_norm,
                           body_rates_ff_radps=out.body_rates_ff_radps,
                           saturated=bool(out.saturated or out.tilt_limited),
                           feasible=bool(out.feasible),
                           fields={"thrust_n": out.thrust_n, "tilt_deg": out.tilt_deg})


def build_core(cfg: AgentConfig, parts: Parts, t_start: float,
               threaded: bool = False) -> OnboardCore:
    """Wire guidance, tracker and supervisor for ``cfg.role``; ``threaded`` runs the
    control unit in a worker thread (:class:`ThreadedGuidance`, the process shell)."""
    spec = parts.role_spec
    if cfg.role == "solo":
        # The stand-on's desired trajectory w_S,d, built as the lockstep builds it, flown
        # without peer and radio (its scenario changes are the stand-on unit's business).
        guidance: Any = SoloGuidance(_lockstep_units(parts)["stand_on"].cfg.desired)
    else:
        guidance = unit_guidance(cfg, parts)
    if threaded and cfg.role != "solo":
        guidance = ThreadedGuidance(guidance, budget_s=0.5 * cfg.period_s)
    sup = ap.SupervisorConfig(heartbeat_timeout_s=cfg.autopilot.heartbeat_timeout_s)
    params = CoreParams(supervisor=sup, origin_enu_m=cfg.autopilot.origin_enu_m,
                        duration_s=parts.duration_s)
    tracker = FlightTracker(parts.vehicle, cfg.period_s, spec.limits.tilt_max_deg)
    return OnboardCore(params, guidance, tracker, t_start)


class UnitGuidance:
    """The thesis' control unit ``A_S`` or ``A_G`` (``onboard.control_unit``) as guidance.

    The unit is the very object the lockstep simulator steps; this adapter only changes
    the shapes: our :class:`LocalState` to the unit's, received datagrams without the
    radio's ACKs (the radio consumes them), the unit's events to log records.
    """

    def __init__(self, unit: Any) -> None:
        self.unit = unit

    def start_point(self) -> np.ndarray:
        return np.asarray(self.unit.cfg.desired.eval(0.0), dtype=float)

    def step(self, t: float, local: LocalState, inbox: Sequence[Any]) -> GuidanceStep:
        from onboard.control_unit import LocalState as UnitLocal
        from onboard.messages import MessageKind

        items = [r for r in inbox if r.msg.kind is not MessageKind.ACK]
        out = self.unit.step(t, UnitLocal(local.p_enu_m, local.v_enu_mps), items)
        events = tuple((str(ev.type), _plain(ev.details)) for ev in out.events)
        tau = getattr(out.delay_estimate, "tau_max_s", None)
        return GuidanceStep(
            trajectory=out.trajectory, outbox=tuple(out.outbox), events=events,
            prediction=out.prediction, delay=None if tau is None else {"tau_max_s": tau},
            trajectory_changed=bool(out.trajectory_changed))


def _plain(details: Any) -> dict:
    """Event details as JSON-able values (numpy arrays to lists) for the log."""
    if not isinstance(details, dict):
        return {"value": str(details)}
    return {str(k): (v.tolist() if isinstance(v, np.ndarray) else v)
            for k, v in details.items()}


def unit_guidance(cfg: AgentConfig, parts: Parts) -> Guidance:
    """Build the control unit of ``cfg.role`` exactly as the lockstep simulator does.

    The construction (planning limits, desired trajectories, event and delay settings)
    lives in ``sim_bridge.lockstep.build_units``; it is imported from there so that the
    bench and flight fly the very objects the lockstep tests.  Its agent ids are fixed
    (stand-on 1, give-way 2), so the radio ids (= sysids) must be those.
    """
    from sim_bridge.lockstep import GIVEWAY_ID, STANDON_ID

    want = {"stand_on": (STANDON_ID, GIVEWAY_ID), "give_way": (GIVEWAY_ID, STANDON_ID)}
    if (cfg.sysid, cfg.radio.peer_sysid) != want[cfg.role]:
        raise ValueError(f"role {cfg.role} needs sysid {want[cfg.role][0]} and "
                         f"radio.peer_sysid {want[cfg.role][1]} (the control units' agent "
                         f"ids), got {cfg.sysid} and {cfg.radio.peer_sysid}")
    return UnitGuidance(_lockstep_units(parts)[cfg.role])


def load_channel_params(scen: Any) -> Any:
    """The scenario's channel parameters (file plus overrides), as the lockstep reads them."""
    from onboard.channel_model import load_channel

    params = load_channel(scen.channel.file)
    return params.replace(**scen.channel.overrides) if scen.channel.overrides else params


def _lockstep_units(parts: Parts) -> dict:
    from onboard.controller import TRACKING_ERROR_BOUND_M
    from sim_bridge.lockstep import build_units

    scen = parts.scenario
    track_m = (scen.tracking_error_m if scen.tracking_error_m is not None
               else TRACKING_ERROR_BOUND_M)
    return build_units(scen, "event", load_channel_params(scen), track_m)


