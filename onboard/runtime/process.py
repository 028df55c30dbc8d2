"""The onboard process: one per agent, the same code on the bench and in flight.

``giveway onboard --config FILE`` connects to the autopilot, waits for its heartbeat,
arms, streams setpoints, requests OFFBOARD, takes off to the mission's start point and
then runs, at a fixed rate, telemetry -> filter -> control unit -> controller ->
SET_ATTITUDE_TARGET, talking to the peer agent over the radio and writing the run
folder (the same MCAP topics as the lockstep simulator).

Split in three modules (import each name from the module that defines it):

* :class:`OnboardCore` (:mod:`onboard.runtime.loop`) is the loop body as a deterministic
  object over injected inputs: ``step(t, telemetry, inbox, stop_requested) -> CoreOutput``.
  It never reads a clock or a socket; tests drive it with synthetic telemetry on a
  simulated clock.
* The guidance adapters (:mod:`onboard.runtime.guidance`): solo follower, control unit, and the
  worker thread the shell runs the control unit in.
* :class:`Runtime` (this module) is the shell: sockets, deadline scheduling, period-jitter
  and overrun measurement (``/loop``), signals, the flight log; plus the wiring from an
  agent config (:func:`build_core`, :func:`load_parts`) and the CLI (:func:`add_cli`).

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
import secrets
import select
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from onboard.autopilot.link import AutopilotLink
from onboard.autopilot.rover import ROVER_PRESTREAM_S
from onboard.autopilot.supervisor import Phase, SupervisorConfig
from onboard.config.agent import AgentConfig, ConfigError, load_agent_config
from onboard.config.faults import amount_at, clock_offset_s, parse_faults
from onboard.config.vehicles import declared_tracking_bounds_m
from onboard.planning.airspace import airspace_record
from onboard.runtime.guidance import (
    Guidance,
    SlowGuidance,
    SoloGuidance,
    ThreadedGuidance,
    UnitGuidance,
)
from onboard.runtime.loop import (
    CoreOutput,
    CoreParams,
    FlightTracker,
    LogRecord,
    OnboardCore,
)
from onboard.runtime.rover import RoverTracker

__all__ = [
    "PREFLIGHT_DEFAULT_S",
    "RunClock",
    "LoopStats",
    "Runtime",
    "add_cli",
    "run",
    "Parts",
    "load_parts",
    "build_core",
    "unit_guidance",
    "load_channel_params",
]

PREFLIGHT_DEFAULT_S = 15.0
STALL_MIN_S = 0.1
"""A loop step later than this and than 5 periods after the previous one is logged as a
``companion_stall`` event (a frozen companion shows as one long ``/loop`` dt)."""
DEGRADED_COPIES = 3
"""Copies of the ``Degraded`` message sent on giving up control (it is not ACKed: the
process is on its way out; three copies ride out a short fade)."""


# --------------------------------------------------------------------------- the shell


class RunClock:
    """Common time base: ``t = 0`` at the UNIX time ``epoch_unix_s``, read from the
    monotonic clock (offset once here, so NTP steps during the run do not move ``t``).
    ``offset_s`` [s] is added to what it reads, a number or a function of the run time:
    a clock that is off (``giveway onboard --clock-offset``, what the clock estimate must
    measure), or the ``clock_offset`` fault of a bench run (``giveway onboard --fault``), a
    clock that is wrong by that much from some time on. A change of that offset is a step
    of the agent's clock, which the agent's OS would know of; :meth:`take_steps` hands the
    steps since the last call to the loop, which gives them to the unit (``ClockStep``).
    """

    def __init__(self, epoch_unix_s: float,
                 offset_s: float | Callable[[float], float] | None = None) -> None:
        self._mono_at_epoch = time.monotonic() - (time.time() - epoch_unix_s)
        self._offset_s = (None if offset_s is None or offset_s == 0.0 else
                          offset_s if callable(offset_s) else (lambda _t, c=float(offset_s): c))
        self._offset_now: float | None = None
        self._steps: list[Any] = []
        self._lock = threading.Lock()  # the radio's thread reads the clock too

    def __call__(self) -> float:
        t = time.monotonic() - self._mono_at_epoch
        if self._offset_s is None:
            return t
        off = self._offset_s(t)
        if off != self._offset_now:
            with self._lock:
                if self._offset_now is not None and off != self._offset_now:
                    from onboard.units.interfaces import ClockStep

                    self._steps.append(ClockStep(t + off, off - self._offset_now))
                self._offset_now = off
        return t + off

    def take_steps(self) -> list[Any]:
        """The steps of this clock (``ClockStep``) since the last call."""
        with self._lock:
            steps, self._steps = self._steps, []
        return steps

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
    mtu_bytes : int, optional
        The scenario radio's MTU: larger datagrams go as fragments (docs/channel.md).

    Opens nothing in ``__init__``; :meth:`run` owns every socket and file and closes them
    on the way out (normal end, failsafe, signal or exception).
    """

    def __init__(self, config: AgentConfig, run_dir: Path,
                 metadata: dict[str, str] | None = None, clock_offset_s: float = 0.0,
                 faults: Sequence[Any] = (), live: Any = None,
                 mtu_bytes: int | None = None) -> None:
        self.config = config
        self.live = live  # onboard.runtime.live.LiveView: progress line, live datagrams
        self.mtu_bytes = mtu_bytes
        self.clock_offset_s = float(clock_offset_s)
        self.run_dir = Path(run_dir)
        self.metadata = dict(metadata or {})
        self.faults = tuple(faults)  # bench fault injection (onboard.config.faults)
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
        from onboard.logs.flightlog import RunLogger

        cfg = self.config
        epoch = cfg.run_epoch_unix_s or (time.time() + PREFLIGHT_DEFAULT_S)
        offsets = [f for f in self.faults if f.kind == "clock_offset"]
        const = self.clock_offset_s
        clock = RunClock(epoch, (lambda t: const + clock_offset_s(offsets, cfg.agent, t))
                         if offsets else const)
        signing_key = _read_signing_key(cfg.autopilot.signing_key_file)
        insecure = signing_key is None and cfg.autopilot.url.split(":", 1)[0] != "serial"
        if insecure:
            print(f"giveway onboard: WARNING: autopilot link {cfg.autopilot.url} is not "
                  f"signed (autopilot.insecure = true): anyone who reaches the port can "
                  f"fake telemetry", file=sys.stderr)
        link = AutopilotLink(cfg.autopilot.url, cfg.sysid, signing_key=signing_key,
                             insecure=cfg.autopilot.insecure)
        logger = RunLogger(self.run_dir, cfg.agent, metadata={
            "autopilot_signed": "false" if signing_key is None else "true",
            "role": cfg.role, "sysid": str(cfg.sysid), "scenario": cfg.scenario,
            "run_epoch_unix_s": repr(epoch), "loop_rate_hz": repr(cfg.loop_rate_hz),
            "shell": "bench" if cfg.autopilot.url.startswith("udp") else "flight",
            **({"faults": json.dumps([f.record() for f in self.faults])} if self.faults
               else {}),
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
            print(f"giveway onboard: {cfg.agent}: waiting for heartbeat on "
                  f"{cfg.autopilot.url}", file=sys.stderr, flush=True)
            if cfg.radio is not None:
                radio = _open_radio(cfg, clock, logger, self.mtu_bytes)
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
            if self.live is not None:
                self.live.close()
            logger.close()

    def _loop(self, core: OnboardCore, clock: RunClock, link: AutopilotLink, radio: Any,
              logger: Any, wake: socket.socket) -> int:
        from onboard.link.messages import MessageKind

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
        mission_started = False
        rejected_before: dict[str, int] = {}
        peer_degraded_logged = False
        while True:
            deadline = t_first + k * period
            # Sleep until the deadline; the wake-up socket makes a signal end the wait.
            while (remaining := deadline - clock()) > 0.0:
                ready, _, _ = select.select(fds, [], [], remaining)
                if ready:
                    _drain(wake)
            t = clock()
            mission_started = mission_started or t >= 0.0
            tick_start = time.perf_counter()
            telemetry = link.poll(t)
            inbox = clock.take_steps() + (radio.poll(t) if radio is not None else [])
            if radio is not None:
                # The radio's report of each of our attempts feeds this agent's estimator D
                # (both agents keep one), as the lockstep's sampled link does.
                inbox = radio.core.take_attempts() + inbox
            out = core.step(t, telemetry, inbox, self._stop_signals > 0)
            for cmd in out.commands:
                link.send_command(cmd)
            if out.setpoint is not None:
                link.send_setpoint(int((time.monotonic() - boot_mono) * 1e3), out.setpoint)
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
            if self.live is not None:
                _live_tick(self.live, t, out, radio)
            compute = time.perf_counter() - tick_start
            overrun = clock() > deadline + period
            dt = t - t_last_tick if t_last_tick is not None else period
            t_last_tick = t
            if t >= 0.0 and dt > max(STALL_MIN_S, 5.0 * period):
                logger.event(t, "companion_stall", stall_s=dt, period_s=period)
            if radio is not None and not peer_degraded_logged and radio.core.peer_degraded:
                peer_degraded_logged = True
                logger.event(max(t, 0.0), "peer_degraded")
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
                    # Rejections of the last second by reason: a flood, a lock-out or a
                    # key mismatch each have their own signature.
                    by_reason = {k: v - rejected_before.get(k, 0)
                                 for k, v in rs.decode_errors.items()
                                 if v != rejected_before.get(k, 0)}
                    rejected_before = dict(rs.decode_errors)
                    summary.update(radio_received=rs.received, radio_sent=rs.datagrams_sent,
                                   radio_rejected=sum(rs.decode_errors.values()),
                                   radio_rejected_by_reason=by_reason,
                                   autopilot_unpinned_in=link.counters.unpinned_in)
                if t >= 0.0:
                    logger.log("/loop_stats", t, summary)
                stats = LoopStats(period, cpu_s0=time.process_time(), wall_s0=time.monotonic())
                t_next_stats += 1.0
            if out.done or self._stop_signals > 1:
                if core.guidance_error is not None:
                    print(f"giveway onboard: control unit failed: {core.guidance_error}",
                          file=sys.stderr)
                    code = 5
                else:
                    refused = core.refusal is not None
                    code = _exit_code(out.phase, self._stop_signals,
                                      mission_started and not refused)
                    _report_stop(cfg.agent, core, t, code, mission_started, logger)
                if radio is not None and out.phase is not Phase.DONE:
                    _send_degraded(radio, cfg.sysid, clock(), code)
                    logger.event(max(clock(), 0.0), "degraded_sent", code=code)
                return code
            # Deadline scheduling: the next deadline is the next multiple of the period
            # after now, so an overrun skips ticks instead of bursting to catch up.
            k = max(k + 1, math.ceil((clock() - t_first) / period))


def _live_tick(live: Any, t: float, out: CoreOutput, radio: Any) -> None:
    """Hand the step's records to the live view (after the log has them) and let it print,
    send or publish what is due."""
    for rec in out.records:
        live.record(rec.topic, rec.t, rec.fields)
    rs = radio.core.stats() if radio is not None else None
    live.tick(t, out.phase.value, rs.datagrams_sent if rs else 0, rs.received if rs else 0)


def _exit_code(phase: Phase, signals: int, mission_started: bool = True) -> int:
    if signals:
        return 0
    if phase is Phase.DONE:
        # Landed before the mission began: OFFBOARD was refused, nothing was flown.
        return 0 if mission_started else 2
    return {Phase.CONTROL_TAKEN: 3, Phase.LINK_LOST: 4}.get(phase, 2)


#: Supervisor events that end a pre-flight early; their detail is the reason to report.
_PREFLIGHT_ENDS = ("autopilot.failed", "autopilot.control_taken", "autopilot.link_lost",
                   "autopilot.landing", "autopilot.done")


def _report_stop(agent: str, core: OnboardCore, t: float, code: int, mission_started: bool,
                 logger: Any) -> None:
    """One line on stderr saying why the agent stopped; a pre-flight failure also goes into
    the log as a ``preflight_failed`` event (details: phase, reason, the autopilot's last
    STATUSTEXT, the milestones so far), since its log would otherwise be empty.

    The run folder holds ``t >= 0`` (MCAP times are unsigned), so that event is stamped
    ``t = 0`` and carries the pre-flight time of the failure in ``t_s``."""
    if core.refusal is not None:
        print(f"giveway onboard: {agent}: mission refused before take-off: {core.refusal}; "
              f"exit code {code}", file=sys.stderr, flush=True)
        if core.refusal_t_s < 0.0:  # (from t = 0 on, the core's /events hold it)
            logger.event(0.0, "mission_refused", reason=core.refusal, t_s=core.refusal_t_s,
                         exit_code=code)
        return
    if mission_started and code == 0:
        return
    phase, reason = core.sup.phase.value, core.sup.reason
    said = ""
    if not mission_started:
        ends = [(te, kind, d) for te, kind, d in core.preflight_events if kind in _PREFLIGHT_ENDS]
        if ends:
            _, kind, details = ends[0]
            phase, reason = kind.removeprefix("autopilot."), str(details.get("detail", reason))
        texts = [d.get("text", "") for _, kind, d in core.preflight_events
                 if kind == "autopilot.statustext"]
        said = texts[-1] if texts else ""
    where = "pre-flight" if not mission_started else f"t = {t:.1f} s"
    line = f"giveway onboard: {agent}: stopped in {where}: {phase}: {reason or 'no reason given'}"
    if said:
        line += f" (autopilot: {said!r})"
    print(line + f"; exit code {code}", file=sys.stderr, flush=True)
    if not mission_started:
        milestones: dict[str, float] = {}
        for te, kind, _ in core.preflight_events:
            if kind != "autopilot.statustext":
                milestones.setdefault(kind, round(te, 3))
        logger.event(0.0, "preflight_failed", phase=phase, reason=reason, t_s=round(t, 3),
                     statustext=said, milestones=milestones, exit_code=code)
        for rec in core.preflight_mode_records:  # how far it got: mode and arming
            _write(logger, rec)
def _send_degraded(radio: Any, sysid: int, t: float, code: int) -> None:
    """Tell the peer this agent gives up control: it flies on as in a blackout."""
    from onboard.link.messages import Degraded

    for k in range(DEGRADED_COPIES):
        radio.send(Degraded(sysid, k, t, code), reliable=False)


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
    from onboard.config.keys import load_psk

    return load_psk(path)


def _open_radio(cfg: AgentConfig, clock: RunClock, logger: Any,
                mtu_bytes: int | None = None) -> Any:
    from onboard.config.keys import load_psk
    from onboard.link.crypto import LinkKeys
    from onboard.link.messages import Codec
    from onboard.runtime.radio import UdpRadio, new_session_id

    keys = LinkKeys.from_psk(load_psk(cfg.radio.key_file), cfg.sysid, cfg.radio.peer_sysid,
                             cfg.mission_id)
    # A random session per boot: fresh keys and nonces whatever the clock says; the
    # challenges must be unpredictable too, so both come from the OS CSPRNG.
    codec = Codec(keys, session_id=new_session_id(),
                  rng=np.random.default_rng(secrets.randbits(128)),
                  max_clock_offset_s=cfg.radio.max_clock_offset_s)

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
                    on_packet=on_packet, mtu_bytes=mtu_bytes)


# ----------------------------------------------------------------------- the wiring


def add_cli(sub: Any) -> None:
    """``giveway onboard --config FILE``: the onboard process of one agent."""
    p = sub.add_parser("onboard", help="run the onboard process of one agent (bench or flight)",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("--config", required=True, type=Path, help="agent config file (TOML)")
    p.add_argument("--run-dir", type=Path, default=None,
                   help="run folder (default: <log_dir>/<run_name or date-time>)")
    p.add_argument("--epoch", type=float, default=None,
                   help="override run_epoch_unix_s: UNIX time of t = 0 (the mission start)")
    p.add_argument("--clock-offset", type=float, default=0.0, metavar="S",
                   help="make this agent's clock read S seconds ahead (fault injection; "
                        f"|S| <= {CLOCK_OFFSET_MAX_S:g})")
    p.add_argument("--check", action="store_true",
                   help="validate the config, key files, scenario and vehicle, then exit")
    p.add_argument("--force", action="store_true",
                   help="write <agent>.mcap even if the run folder already holds one")
    p.add_argument("--connect-timeout", type=float, default=None, metavar="S",
                   help="give up when no autopilot heartbeat came within S seconds "
                        f"(default {SupervisorConfig().connect_timeout_s:g}; "
                        f"{CONNECT_TIMEOUT_RANGE_S[0]:g}..{CONNECT_TIMEOUT_RANGE_S[1]:g})")
    p.add_argument("--fault", action="append", default=[], metavar="SPEC",
                   help="bench fault injection, not for flight (docs/faults.md): the "
                        "clock_offset and compute_delay specs of this agent")
    p.add_argument("--quiet", action="store_true",
                   help="no progress line (t, phase and mode, peer distance, radio counts, "
                        "events: once a second on stderr)")
    p.add_argument("--live-to", default=None, metavar="HOST:PORT",
                   help="send live datagrams (10 Hz, JSON; docs/bench.md) to HOST:PORT: the "
                        "bench's collector")
    p.add_argument("--foxglove", type=int, default=None, metavar="PORT",
                   help="serve a live Foxglove stream on ws://127.0.0.1:PORT (docs/bench.md; "
                        "needs giveway[live])")
    p.set_defaults(func=run)


#: The fault kinds an onboard process injects itself (the bench routes the others).
ONBOARD_FAULTS = ("clock_offset", "compute_delay")


CONNECT_TIMEOUT_RANGE_S = (0.5, 600.0)
CLOCK_OFFSET_MAX_S = 3600.0


def run(args: argparse.Namespace) -> int:
    timeout = args.connect_timeout
    lo, hi = CONNECT_TIMEOUT_RANGE_S
    if timeout is not None and not (math.isfinite(timeout) and lo <= timeout <= hi):
        print(f"giveway onboard: --connect-timeout must be in [{lo:g}, {hi:g}] s, got "
              f"{timeout:g}", file=sys.stderr)
        return 2
    if not (math.isfinite(args.clock_offset) and abs(args.clock_offset) <= CLOCK_OFFSET_MAX_S):
        print(f"giveway onboard: --clock-offset must be within +-{CLOCK_OFFSET_MAX_S:g} s, "
              f"got {args.clock_offset:g}", file=sys.stderr)
        return 2
    try:
        cfg = load_agent_config(args.config)
    except ConfigError as exc:
        print(f"giveway onboard: {exc}", file=sys.stderr)
        return 2
    try:
        faults = parse_faults(args.fault)
        for f in faults:
            if f.kind not in ONBOARD_FAULTS or f.agent != cfg.agent:
                raise ValueError(f"--fault {f.spec!r}: an onboard process injects only "
                                 f"{' and '.join(ONBOARD_FAULTS)} of its own agent "
                                 f"({cfg.agent})")
    except ValueError as exc:
        print(f"giveway onboard: {exc}", file=sys.stderr)
        return 2
    if args.epoch is not None:
        cfg = replace(cfg, run_epoch_unix_s=float(args.epoch))
    try:
        parts = load_parts(cfg)
    except (ValueError, OSError) as exc:
        print(f"giveway onboard: {args.config}: {exc}", file=sys.stderr)
        return 2
    warning = origin_warning(cfg, parts)
    if warning is not None:
        print(f"giveway onboard: {args.config}: warning: {warning}", file=sys.stderr)
    if args.check:
        try:
            build_core(cfg, parts, 0.0, faults=faults)  # pure: the units and controller too
        except (ValueError, NotImplementedError) as exc:
            print(f"giveway onboard: {args.config}: {exc}", file=sys.stderr)
            return 2
        print(f"{args.config}: ok: role {cfg.role}, sysid {cfg.sysid}, autopilot "
              f"{cfg.autopilot.url}, scenario {parts.scenario_name}, "
              f"{cfg.loop_rate_hz:g} Hz, mission {parts.duration_s:g} s")
        return 0
    run_dir = args.run_dir or (cfg.log_dir / (cfg.run_name or time.strftime(
        "%Y%m%d-%H%M%S", time.gmtime()) + f"-{parts.scenario_name}"))
    log_path = Path(run_dir) / f"{cfg.agent}.mcap"
    if log_path.exists() and not args.force:
        # A flight log is never overwritten by the next start (one 60-s log was lost so).
        print(f"giveway onboard: {log_path} exists (an earlier run); choose another "
              f"--run-dir or pass --force to overwrite it", file=sys.stderr)
        return 2
    sc = parts.scenario
    e_s, e_g = declared_tracking_bounds_m(sc)
    rt = Runtime(cfg, run_dir, metadata={
        "tracking_bound_m": repr(e_s if cfg.role == "stand_on" else e_g),
        "s_min_m": repr(float(sc.separation.s_min_m)),
        "s_max_m": repr(float(sc.separation.s_max_m)),
        "seed": str(int(sc.seed)), "duration_s": repr(parts.duration_s),
        "scenario": json.dumps(sc.name),
        **({"airspace": json.dumps(airspace_record(sc.airspace))} if sc.airspace else {})},
        clock_offset_s=args.clock_offset, faults=faults,
        mtu_bytes=load_channel_params(sc).mtu_bytes)
    try:
        rt.live = _live_view(args, cfg.agent, (float(sc.separation.s_min_m),
                                               float(sc.separation.s_max_m)))
    except ValueError as exc:
        print(f"giveway onboard: {exc}", file=sys.stderr)
        return 2
    # The loop thread must get the interpreter back quickly from the guidance worker:
    # 1 ms instead of CPython's 5 ms switch interval bounds the jitter this adds.
    sys.setswitchinterval(0.001)
    try:
        code = rt.run(lambda t0, _radio: build_core(cfg, parts, t0, threaded=True,
                                                    connect_timeout_s=timeout, faults=faults))
    except (ValueError, OSError) as exc:  # bad wiring or a port taken: say which, no trace
        print(f"giveway onboard: {args.config}: {exc}", file=sys.stderr)
        return 2
    print(f"giveway onboard: {cfg.agent}: finished with code {code}; log in {run_dir}",
          file=sys.stderr)
    return code


def _live_view(args: argparse.Namespace, agent: str, band_m: tuple[float, float]) -> Any:
    """The process's :class:`onboard.runtime.live.LiveView` from ``--quiet``, ``--live-to``
    and ``--foxglove``; ``ValueError`` (one line) for a bad address or port."""
    from onboard.runtime.live import LiveView

    live_to = None
    if args.live_to is not None:
        host, _, port = args.live_to.rpartition(":")
        if not host or not port.isdigit() or not 1 <= int(port) <= 65535:
            raise ValueError(f"--live-to: expected HOST:PORT with port 1..65535, got "
                             f"{args.live_to!r}")
        live_to = (host, int(port))
    publisher = None
    if args.foxglove is not None:
        from onboard.runtime.live_foxglove import open_publisher

        if not 0 <= args.foxglove <= 65535:
            raise ValueError(f"--foxglove: port must be in 0..65535, got {args.foxglove}")
        publisher = open_publisher(args.foxglove, band_m, agents=[agent])
        print(f"giveway onboard: {agent}: Foxglove live stream on ws://127.0.0.1:"
              f"{publisher.port}", file=sys.stderr, flush=True)
    return LiveView(agent, quiet=args.quiet, live_to=live_to, foxglove=publisher)


#: Horizontal distance [m] between ``origin_enu_m`` and the agent's scenario start point
#: above which the config is probably wrong: the vehicles are placed at their start points
#: (docs/deploy.md), so the two differ by the placement error only.
ORIGIN_WARN_M = 2.0


def origin_warning(cfg: AgentConfig, parts: Parts) -> str | None:
    """Why ``cfg.autopilot.origin_enu_m`` looks wrong for its scenario, or ``None``.

    PX4 puts the local origin at the vehicle's home, where it stands before take-off; the
    config says where that is in the scenario frame. Far from the agent's start point, the
    take-off would fly there first, or the two agents would not share one frame."""
    from onboard.config.scenarios import start_positions

    p_s, p_g = start_positions(parts.scenario)
    start = np.asarray(p_g if cfg.role == "give_way" else p_s, dtype=float)
    origin = np.asarray(cfg.autopilot.origin_enu_m, dtype=float)
    offset = float(np.hypot(*(origin[:2] - start[:2])))
    if offset <= ORIGIN_WARN_M:
        return None
    return (f"autopilot.origin_enu_m {origin.tolist()} is {offset:.1f} m (horizontally) "
            f"from the {cfg.role}'s start point ({start[0]:g}, {start[1]:g}) in scenario "
            f"{parts.scenario_name}: place the vehicle at its start point and write that "
            f"point here (more than {ORIGIN_WARN_M:g} m apart looks like a wrong origin)")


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

    The scenario loader is :func:`onboard.config.scenarios.load_scenario`, the one the ground
    side uses too: the onboard process reads the very scenario file the ground side wrote.
    """
    from onboard.config.scenarios import load_scenario
    from onboard.config.vehicles import load_vehicle

    scenario = load_scenario(cfg.scenario)
    vehicle = load_vehicle(cfg.vehicle)
    if cfg.radio is not None:
        from onboard.config.keys import load_psk

        load_psk(cfg.radio.key_file)
    _read_signing_key(cfg.autopilot.signing_key_file)
    spec = scenario.giveway if cfg.role == "give_way" else scenario.standon
    duration = cfg.duration_s if cfg.duration_s is not None else float(scenario.duration_s)
    return Parts(scenario=scenario, scenario_name=scenario.name, vehicle=vehicle,
                 duration_s=duration, role_spec=spec)


#: The packages whose code a control unit runs in flight: all imported before the mission.
FLIGHT_PACKAGES = ("onboard.units", "onboard.planning", "onboard.trajectories",
                   "onboard.control", "onboard.link")


def warm_up_flight_code() -> None:
    """Import every module of :data:`FLIGHT_PACKAGES` now, then freeze the start-up heap.

    The core imports some modules where it first needs them; in flight such a first import
    stalls the guidance step it happens in (the delay estimator's first model update
    imported scipy.optimize: 0.13-0.3 s, several times that on a loaded host, while the
    answer it was processing waited). ``gc.freeze`` moves what start-up allocated out of the
    collector's view, so collections in flight scan only what the flight allocates.
    """
    import gc
    import importlib
    import pkgutil

    for name in FLIGHT_PACKAGES:
        pkg = importlib.import_module(name)
        for mod in pkgutil.walk_packages(pkg.__path__, name + "."):
            importlib.import_module(mod.name)
    gc.collect()
    gc.freeze()


def warm_up_kernels(vehicle: Any, dt_s: float) -> None:
    """Call the filter's and the flatness controller's compiled kernels once, on throwaway
    objects, with the types the flight calls them with: on a fresh install numba compiles
    them (seconds each) here, before the mission, not in the first control steps; with
    its cache filled this loads the machine code. A ground robot's tracker has the filter
    only."""
    from onboard.control.controller import (
        ControllerState,
        FlatnessController,
        VehicleEstimate,
        gains_for,
    )
    from onboard.control.estimation import PositionFilter

    filt = PositionFilter(dt_s, 5.0, 0.02, 0.05)
    filt.reset(0.0, np.zeros(3))
    filt.update(dt_s, np.zeros(3), np.zeros(3))
    filt.predict(2.0 * dt_s)
    if getattr(vehicle, "planar", False):
        return
    ctrl = FlatnessController(vehicle, gains_for(vehicle, control_period_s=dt_s))
    ref = np.zeros((5, 3))
    est = VehicleEstimate(np.zeros(3), np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]),
                          np.zeros(3))
    state, _ = ctrl.step(0.0, ref, est, ControllerState())
    ctrl.step(dt_s, ref, est, state)


def build_core(cfg: AgentConfig, parts: Parts, t_start: float,
               threaded: bool = False, connect_timeout_s: float | None = None,
               faults: Sequence[Any] = ()) -> OnboardCore:
    """Wire guidance, tracker and supervisor for ``cfg.role``; ``threaded`` runs the
    control unit in a worker thread (:class:`ThreadedGuidance`, the process shell);
    ``connect_timeout_s`` replaces the supervisor's wait for a first heartbeat;
    ``compute_delay`` faults slow the unit's steps (:class:`SlowGuidance`)."""
    spec = parts.role_spec
    check = None
    if threaded:
        warm_up_flight_code()
        warm_up_kernels(parts.vehicle, cfg.period_s)
    if cfg.role == "solo":
        # The stand-on's desired trajectory w_S,d, built as the lockstep builds it, flown
        # without peer and radio (its scenario changes are the stand-on unit's business).
        guidance: Any = SoloGuidance(_lockstep_units(parts)["stand_on"].cfg.desired)
    else:
        guidance = unit_guidance(cfg, parts)
        check = preflight_check(cfg, parts, guidance.unit)
    slow = [f for f in faults if f.kind == "compute_delay"]
    if slow:
        guidance = SlowGuidance(guidance, lambda t: amount_at(slow, "compute_delay",
                                                              cfg.agent, t))
    if threaded and cfg.role != "solo":
        guidance = ThreadedGuidance(guidance, budget_s=0.5 * cfg.period_s)
    ground = bool(getattr(parts.vehicle, "planar", False))
    sup = SupervisorConfig(heartbeat_timeout_s=cfg.autopilot.heartbeat_timeout_s,
                           firmware=cfg.autopilot.firmware, ground=ground,
                           prestream_s=ROVER_PRESTREAM_S if ground else 1.0)
    if connect_timeout_s is not None:
        sup = replace(sup, connect_timeout_s=float(connect_timeout_s))
    params = CoreParams(supervisor=sup, origin_enu_m=cfg.autopilot.origin_enu_m,
                        duration_s=parts.duration_s)
    tracker: Any = (RoverTracker(parts.vehicle, cfg.period_s) if ground else
                    FlightTracker(parts.vehicle, cfg.period_s, spec.limits.tilt_max_deg))
    return OnboardCore(params, guidance, tracker, t_start, check)


def preflight_check(cfg: AgentConfig, parts: Parts, unit: Any) -> Any:
    """The pre-flight start confirmation of ``cfg.role`` (None for a formation)."""
    from onboard.runtime.preflight import GiveWayPreflight, StandOnPreflight
    from onboard.units.build import preflight_config

    pre = preflight_config(parts.scenario, cfg.sysid)
    if pre is None:
        return None
    if cfg.role == "give_way":
        return GiveWayPreflight(pre, unit)
    return StandOnPreflight(cfg.sysid, unit.cfg.desired)


def unit_guidance(cfg: AgentConfig, parts: Parts) -> Guidance:
    """Build the control unit of ``cfg.role`` exactly as the lockstep simulator does.

    The construction (planning limits, desired trajectories, event and delay settings)
    lives in :func:`onboard.units.build.build_units`, which the lockstep simulator calls too, so
    bench and flight fly the very objects the lockstep tests. The runtime uses its default
    agent ids (stand-on 1, give-way 2), so the radio ids (= sysids) must be those.
    """
    from onboard.units.build import GIVEWAY_ID, STANDON_ID

    want = {"stand_on": (STANDON_ID, GIVEWAY_ID), "give_way": (GIVEWAY_ID, STANDON_ID)}
    if (cfg.sysid, cfg.radio.peer_sysid) != want[cfg.role]:
        raise ValueError(f"role {cfg.role} needs sysid {want[cfg.role][0]} and "
                         f"radio.peer_sysid {want[cfg.role][1]} (the control units' agent "
                         f"ids), got {cfg.sysid} and {cfg.radio.peer_sysid}")
    return UnitGuidance(_lockstep_units(parts)[cfg.role])


def load_channel_params(scen: Any) -> Any:
    """The scenario's channel parameters (file plus overrides), as the lockstep reads them."""
    from onboard.config.channels import load_channel

    params = load_channel(scen.channel.file)
    return params.replace(**scen.channel.overrides) if scen.channel.overrides else params


def _lockstep_units(parts: Parts) -> dict:
    from onboard.units.build import build_units

    scen = parts.scenario
    return build_units(scen, "event", load_channel_params(scen),
                       declared_tracking_bounds_m(scen))
