"""The onboard loop body, pure and time-explicit: :class:`OnboardCore`.

``OnboardCore.step(t, telemetry, inbox, stop_requested) -> CoreOutput`` is one tick of
telemetry -> filter -> guidance -> controller -> SET_ATTITUDE_TARGET fields, with the
autopilot supervisor (:mod:`onboard.autopilot.supervisor`) deciding when setpoints stream and when
to land.  It never reads a clock or a socket; tests drive it with synthetic telemetry on a
simulated clock, the process shell (:class:`onboard.runtime.process.Runtime`) with the real ones.
``t`` [s] is the common time base of both agents (``t = 0`` at the mission start, see
:mod:`onboard.runtime.process`); pre-flight (arm, OFFBOARD, take-off) happens at ``t < 0``.

:class:`FlightTracker` is the :class:`Tracker` of the real vehicle: position filter plus
flatness controller.  The process shell (:mod:`onboard.runtime.process`) imports these from
here.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from onboard.autopilot.rover import VelocityTarget, velocity_target
from onboard.autopilot.supervisor import (
    TERMINAL_PHASES,
    Phase,
    SupervisorConfig,
    SupervisorOutput,
    initial_supervisor_state,
    supervise,
)
from onboard.autopilot.translate import (
    Attitude,
    AttitudeTarget,
    CommandRequest,
    LocalPosition,
    StatusText,
    Telemetry,
    attitude_target,
)
from onboard.runtime.guidance import Guidance, LocalState, filtered_state
from onboard.runtime.rover import VelocityTrackOutput
from onboard.trajectories.bezier import BezierCurve
from onboard.trajectories.trajectory import Trajectory

__all__ = [
    "IDLE_THRUST_NORM",
    "TAKEOFF_V_MAX_MPS",
    "TAKEOFF_A_MAX_MPS2",
    "rest_to_rest",
    "takeoff_duration_s",
    "LogRecord",
    "CoreOutput",
    "TrackOutput",
    "Tracker",
    "CoreParams",
    "OnboardCore",
    "FlightTracker",
]

# Pre-OFFBOARD proof-of-life setpoint: level, idle thrust (what MAVSDK's examples send).
IDLE_THRUST_NORM = 0.05
# Take-off: rest-to-rest degree-9 segment (zero a, j, s at both ends, Assumption 1.4).
# Its peak speed is 9 * C(8, 4) / 2**8 = 2.461 times the mean speed D / T, its peak
# acceleration 9.372 D / T**2 (max of the second derivative of the 0,0,0,0,0,1,1,1,1,1
# Bernstein polynomial, at u = 0.311, found by dense sampling with numpy).
_REST_TO_REST_PEAK_V = 9 * 70 / 256
_REST_TO_REST_PEAK_A = 9.372
TAKEOFF_V_MAX_MPS = 1.5
#: A give-way whose start check has not passed is armed no earlier than this before the
#: mission start [s]: arming, OFFBOARD and the take-off (~6 s for the relay) overlap the
#: check, and a refusal at t = 0 comes before PX4's 10-s auto-disarm (COM_DISARM_PRFLT).
ARM_LEAD_S = 8.0
TAKEOFF_A_MAX_MPS2 = 1.5


def rest_to_rest(p0: np.ndarray, p1: np.ndarray, t0: float, t1: float) -> Trajectory:
    """Degree-9 Bézier from rest at ``p0`` (time ``t0``) to rest at ``p1`` (``t1``) [m, s]."""
    pts = np.vstack([np.tile(p0, (5, 1)), np.tile(p1, (5, 1))])
    return Trajectory([BezierCurve(pts, t0, t1)])


def takeoff_duration_s(distance_m: float, v_max_mps: float = TAKEOFF_V_MAX_MPS,
                       a_max_mps2: float = TAKEOFF_A_MAX_MPS2) -> float:
    """Shortest rest-to-rest duration [s] within the take-off speed and acceleration caps
    (a ground robot's drive to its start point passes its own, smaller caps)."""
    by_v = _REST_TO_REST_PEAK_V * distance_m / v_max_mps
    by_a = math.sqrt(_REST_TO_REST_PEAK_A * distance_m / a_max_mps2)
    return max(by_v, by_a, 1.0)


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

    commands: tuple[CommandRequest, ...]
    setpoint: AttitudeTarget | VelocityTarget | None
    outbox: tuple[Any, ...]
    records: tuple[LogRecord, ...]
    done: bool
    phase: Phase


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
    """Estimation and control of one vehicle: telemetry in, attitude/thrust out.

    ``hover_thrust_norm`` (0..1) is the normalised thrust that holds the vehicle's weight:
    the level setpoint flown while telemetry is stale.
    """

    hover_thrust_norm: float

    def observe(self, position: LocalPosition | None,
                attitude: Attitude | None) -> None:
        """Feed the latest telemetry (world frame ENU, already offset by the origin)."""

    def estimate(self, t: float) -> LocalState | None:
        """State estimate at ``t`` [s]; None until a position has arrived."""

    def control(self, t: float, ref: np.ndarray, state: LocalState) -> TrackOutput:
        """Track ``ref`` (5, 3) = position, velocity, acceleration, jerk, snap [ENU]."""


@dataclass(frozen=True, slots=True)
class CoreParams:
    """Fixed parameters of :class:`OnboardCore`.

    ``origin_enu_m`` (3,) offsets the autopilot's local frame into the world;
    ``duration_s`` ends the mission (land) at ``t >= duration_s``; a position older than
    ``stale_after_s`` [s] (receive time, a few 30-Hz periods) is *stale*: the controller
    neither extrapolates it nor tracks with it (see :meth:`OnboardCore.step`).
    """

    supervisor: SupervisorConfig
    origin_enu_m: np.ndarray
    duration_s: float
    stale_after_s: float = 0.1

    def __post_init__(self) -> None:
        if not (math.isfinite(self.stale_after_s) and self.stale_after_s > 0.0):
            raise ValueError(f"CoreParams.stale_after_s must be finite and > 0, got "
                             f"{self.stale_after_s}")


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
    check : GiveWayPreflight or StandOnPreflight, optional
        The pre-flight start confirmation (:mod:`onboard.runtime.preflight`), stepped from
        the first tick on. A give-way's check keeps the vehicle on the ground until it
        passes, and refuses the mission (``mission_refused``, :attr:`refusal`) when the
        stand-on contradicts the briefing or the check has not passed by ``t = 0``.
    """

    def __init__(self, params: CoreParams, guidance: Guidance, tracker: Tracker,
                 t_start: float, check: Any = None) -> None:
        self.params = params
        self.guidance = guidance
        self.tracker = tracker
        self.check = check
        self._check_inbox: list[Any] = []
        #: Why the mission was refused before it started (None: it was not).
        self.refusal: str | None = None
        self.refusal_t_s = math.nan
        self._sup_held = False
        self.sup = initial_supervisor_state(t_start)
        self._position: LocalPosition | None = None
        self._attitude: Attitude | None = None
        self._takeoff: Trajectory | None = None
        self._hold: Trajectory | None = None
        self._t_mission: float | None = None
        self._inbox: list[Any] = []
        self._peer_heard = False  # any datagram of the peer's received yet
        self._last_traj: Any = None
        self._was_saturated = False
        self._preflight: dict[str, float] = {}
        self._preflight_logged = False
        self._mode: tuple[str, str | None, bool | None] | None = None
        #: ``/mode`` records of changes before the mission (t < 0): the run folder starts at
        #: t = 0, so they are written there with their own time in ``t_s``.
        self.preflight_mode_records: list[LogRecord] = []
        #: Every pre-flight event ``(t, kind, details)`` in order: the shell reports from it
        #: why a run that never reached ``t = 0`` stopped (its log has no ``/events`` yet).
        self.preflight_events: list[tuple[float, str, dict[str, Any]]] = []
        self._events: list[LogRecord] = []
        self._last_delay: Any = None
        self.guidance_error: str | None = None  # set when the control unit raised
        #: The clock estimate when the gate opened (logged as ``/clock`` at ``t = 0``).
        self.clock_at_start: dict | None = None
        self._stale_since: float | None = None  # receive time of the last fix while stale
        # Retry spacing of the radio, 2 tau_max as in the lockstep simulator (method.md
        # section 8), capped by onboard.units.interfaces.TAU_CAP_S; None until the unit
        # estimates.
        self.radio_spacing_s: float | None = None

    # -- helpers -------------------------------------------------------------------------

    def _event(self, t: float, kind: str, **details: Any) -> None:
        if t < 0.0:
            # Before the mission: keep the first time of each milestone for the preflight
            # record (the run folder starts at t = 0).
            self._preflight.setdefault(kind, round(t, 3))
            self.preflight_events.append((t, kind, details))
        else:
            self._events.append(LogRecord("/events", t, {"type": kind, "details": details}))

    def _mode_change(self, t: float) -> None:
        """A ``/mode`` record when the supervisor phase, the autopilot's mode or its arming
        changed: the mode-and-arming timeline of a flight (docs/run-folder.md)."""
        hb = self.sup.heartbeat
        mode = (self.sup.phase.value, None if hb is None else hb.mode,
                None if hb is None else hb.armed)
        if mode == self._mode:
            return
        self._mode = mode
        rec = LogRecord("/mode", max(t, 0.0), {"t_s": t, "phase": mode[0], "mode": mode[1],
                                               "armed": mode[2]})
        if t < 0.0:
            self.preflight_mode_records.append(rec)
        else:
            self._events.append(rec)

    def _to_world(self, item: Telemetry) -> Telemetry:
        if isinstance(item, LocalPosition):
            return LocalPosition(item.t, item.time_boot_s, item.p_enu_m
                                    + self.params.origin_enu_m, item.v_enu_mps)
        return item

    def _idle_setpoint(self) -> AttitudeTarget | VelocityTarget:
        if self._ground:
            return velocity_target(np.zeros(3))  # a rover's proof of life: stand still
        q = np.array([1.0, 0.0, 0.0, 0.0])
        if self._attitude is not None:
            from onboard.control import frames
            q = frames.quat_from_yaw(frames.yaw_from_quat(self._attitude.q_wxyz))
        return attitude_target(q, IDLE_THRUST_NORM, np.zeros(3))

    # -- the step ------------------------------------------------------------------------

    def step(self, t: float, telemetry: Sequence[Telemetry], inbox: Sequence[Any],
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
            if isinstance(item, LocalPosition):
                self._position = item
            elif isinstance(item, Attitude):
                self._attitude = item
            elif isinstance(item, StatusText):
                self._event(t, "autopilot.statustext", text=item.text, severity=item.severity)
        stop = (stop_requested or t >= self.params.duration_s or self.guidance_error is not None
                or self.refusal is not None)
        if self._grounded() and self.refusal is None and t < -ARM_LEAD_S:
            # Not armed long before the check can pass: PX4 disarms a vehicle left idle on
            # the ground after 10 s (COM_DISARM_PRFLT), which would end the flight as
            # control_taken instead of a clear refusal at t = 0 at the latest.
            sup_out = SupervisorOutput()
            self._sup_held = True
        else:
            if self._sup_held:
                self.sup, self._sup_held = initial_supervisor_state(t), False
            self.sup, sup_out = supervise(self.sup, t, telemetry, stop, self.params.supervisor)
        for ev in sup_out.events:
            self._event(t, ev.kind, detail=ev.detail)
        self._mode_change(t)
        self.tracker.observe(self._position, self._attitude)
        stale = self._staleness(t)
        # Stale: the state at the last fix, not extrapolated (a 0.45-s stall extrapolated to
        # v = +2.4 m/s, the controller cut thrust and the vehicle hit the ground, issue 12).
        state = self.tracker.estimate(self._position.t if stale else t)
        if stale and state is not None:
            state = LocalState(t, state.p_enu_m, state.v_enu_mps, state.a_enu_mps2,
                               state.q_wxyz)

        records: list[LogRecord] = []
        check_out = self._check_step(t, state)
        outbox: tuple[Any, ...] = ()
        setpoint: AttitudeTarget | VelocityTarget | None = None
        if self.sup.streaming:
            if state is None or not (self.sup.in_control or self.sup.phase is Phase.LANDING) or (
                    self._grounded()):
                setpoint = self._idle_setpoint()
            else:
                ref, outbox, records = self._reference(t, state)
                track = self._level_hover() if stale else self.tracker.control(t, ref, state)
                setpoint, commanded = _wire_setpoint(track)
                flagged = track.saturated or not track.feasible or setpoint.clamped
                if flagged and not self._was_saturated:
                    self._event(t, "setpoint_clamped", saturated=track.saturated,
                                feasible=track.feasible, clamped=setpoint.clamped)
                self._was_saturated = flagged
                if t >= 0.0:
                    records.append(LogRecord("/setpoint", t, {
                        **commanded, "p_ref": ref[0],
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
            if self.clock_at_start is not None:
                records.append(LogRecord("/clock", t, self.clock_at_start))
            self._events.insert(0, LogRecord("/events", t, {"type": "preflight",
                                                            "details": dict(self._preflight)}))
            self._events[1:1] = self.preflight_mode_records
            self.preflight_mode_records = []
        done = self.sup.phase in TERMINAL_PHASES
        outbox = check_out + outbox
        return CoreOutput(commands=sup_out.commands, setpoint=setpoint, outbox=outbox,
                          records=tuple(self._events + records), done=done,
                          phase=self.sup.phase)

    def _grounded(self) -> bool:
        """The give-way waits on the ground (idle setpoints) until its check passes."""
        return (self.check is not None and self.check.gates and not self.check.started
                and self.sup.phase is not Phase.LANDING)

    def _check_step(self, t: float, state: LocalState | None) -> tuple[Any, ...]:
        """Step the pre-flight check; open its gate, or refuse the mission."""
        if self.check is None:
            return ()
        inbox, self._check_inbox = self._check_inbox, []
        out, events = self.check.step(t, state, inbox)
        for kind, details in events:
            self._event(t, kind, **details)
        if self.check.gates and not self.check.started and self.refusal is None:
            # More exchanges while the vehicle can wait (a smaller clock bound), until it
            # must arm and take off to start on time.
            ready, why, clock = self.check.verdict(t, final=t >= -ARM_LEAD_S)
            if ready:
                self.check.start(t)
                self._event(t, "start_gate_open", clock_offset_s=clock.offset_s,
                            clock_bound_s=clock.bound_s)
                self.clock_at_start = clock.to_log()
            elif self.check.contradicted or t >= 0.0:
                self.refusal, self.refusal_t_s = why, t
                self._event(t, "mission_refused", reason=why)
        return tuple(out)

    def _staleness(self, t: float) -> bool:
        """Whether the last position is older than ``stale_after_s``; events on the change."""
        pos = self._position
        if pos is None:
            return False
        age = t - pos.t
        stale = age > self.params.stale_after_s
        if stale and self._stale_since is None:
            self._stale_since = pos.t
            self._event(t, "telemetry_stale", age_s=age, bound_s=self.params.stale_after_s)
        elif not stale and self._stale_since is not None:
            self._event(t, "telemetry_fresh", stale_for_s=pos.t - self._stale_since)
            self._stale_since = None
        return stale

    @property
    def _ground(self) -> bool:
        """The tracker drives a ground robot (velocity setpoints, no attitude)."""
        return bool(getattr(self.tracker, "ground", False))

    def _level_hover(self) -> TrackOutput | VelocityTrackOutput:
        """Level attitude (current yaw) at hover thrust: holds the height without a state;
        a rover stands still."""
        from onboard.control import frames

        if self._ground:
            return VelocityTrackOutput(np.zeros(3), saturated=False, feasible=True, fields={})

        yaw = frames.yaw_from_quat(self._attitude.q_wxyz) if self._attitude is not None else 0.0
        return TrackOutput(q_sp_wxyz=frames.quat_from_yaw(yaw),
                           thrust_norm=float(self.tracker.hover_thrust_norm),
                           body_rates_ff_radps=np.zeros(3), saturated=False, feasible=True,
                           fields={"tilt_deg": 0.0})

    def _reference(self, t: float, state: LocalState
                   ) -> tuple[np.ndarray, tuple[Any, ...], list[LogRecord]]:
        """Reference (5, 3) for the controller: take-off, then the mission, then hold."""
        records: list[LogRecord] = []
        if self.sup.phase is Phase.LANDING or self.guidance_error is not None:
            if self._hold is None:
                self._hold = Trajectory.hover(state.p_enu_m, t, t + 1.0)
            return self._hold.flat_outputs(t), (), records
        if self._takeoff is None:
            start = np.asarray(self.guidance.start_point(), dtype=float)
            distance = float(np.linalg.norm(start - state.p_enu_m))
            # Arrive at the mission start t = 0; when OFFBOARD came too late for that,
            # arrive as soon as the take-off caps allow and start the mission then.
            caps = getattr(self.tracker, "start_caps", None)
            t_arrive = max(0.0, t + takeoff_duration_s(distance, *(caps or ())))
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
            # One try's bound (capped): with no finite tau_max the radio resends at
            # 2 tau_try, not at the 1-s cap (docs/channel.md section 3).
            tau = step.delay.get("tau_try_s", step.delay["tau_max_s"])
            self.radio_spacing_s = max(2.0 * min(float(tau), 1.0), 0.02)
        for kind, details in step.events:
            self._event(t, kind, **details)
        if step.prediction is not None:
            records.append(LogRecord("/prediction", t, {"prediction": step.prediction}))
        if step.clock is not None:
            records.append(LogRecord("/clock", t, step.clock))
        if step.delay is not None and step.delay != self._last_delay:
            self._last_delay = step.delay
            records.append(LogRecord("/delay", t, {"delay": step.delay}))
        ref = (self._takeoff if t < self._t_mission else step.trajectory).flat_outputs(t)
        return ref, tuple(step.outbox), records

    def receive(self, messages: Sequence[Any]) -> None:
        """Queue received peer messages (``onboard.runtime.radio.Received``, with ``.msg`` and
        ``.t_rx_s``) for the guidance; kept until the mission starts."""
        self._peer_heard = self._peer_heard or any(hasattr(m, "msg") for m in messages)
        if self.check is not None:
            from onboard.units.preflight import is_preflight

            # Pre-flight exchanges are the check's, at any time: the unit never sees them.
            def pre(m: Any) -> bool:  # attempt reports (no .msg) are the unit's
                return hasattr(m, "msg") and is_preflight(m.msg)

            self._check_inbox.extend(m for m in messages if pre(m))
            del self._check_inbox[:-64]
            messages = [m for m in messages if not pre(m)]
        if not self._peer_heard:
            # Lost before the peer was ever heard: its process may not have been running
            # (the bench starts both at once; the first pre-flight request went unanswered),
            # which says nothing of the channel. Fed to D, that one loss of six made it
            # count on 20 tries and request 4-5 s ahead (bench, issue 12).
            messages = [m for m in messages if not getattr(m, "lost", False)]
        self._inbox.extend(messages)
        del self._inbox[:-256]  # bounded: a flood before the mission must not grow memory


def _wire_setpoint(track: TrackOutput | VelocityTrackOutput
                   ) -> tuple[AttitudeTarget | VelocityTarget, dict]:
    """The autopilot setpoint of a controller output and the ``/setpoint`` fields it adds:
    attitude and thrust for a multicopter, a velocity for a rover."""
    if isinstance(track, VelocityTrackOutput):
        sp = velocity_target(track.v_sp_enu_mps)
        return sp, {"v_sp_mps": track.v_sp_enu_mps}
    sp = attitude_target(track.q_sp_wxyz, track.thrust_norm, track.body_rates_ff_radps)
    return sp, {"q_sp": track.q_sp_wxyz, "thrust_norm": sp.thrust_norm,
                "rates_radps": track.body_rates_ff_radps}


#: Largest fix age [s] taken as delivery delay; a larger jump of the autopilot's clock
#: against ours is a reboot or a clock step, and restarts the age estimate.
FIX_AGE_MAX_S = 0.5
#: Drift [s/s] allowed between the autopilot's clock and ours (crystals: 20-50 ppm).
FIX_CLOCK_DRIFT = 1e-4


class FlightTracker:
    """:class:`Tracker` from autopilot telemetry, the position filter and the flatness
    controller.

    Every new LOCAL_POSITION_NED (position and velocity, 30 Hz on PX4's onboard link) is
    fused by ``onboard.control.estimation.PositionFilter``; between fixes the filter predicts to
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
        from onboard.control.controller import ControllerState, FlatnessController, gains_for
        from onboard.control.estimation import PositionFilter

        self.controller = FlatnessController(vehicle, gains_for(vehicle, control_period_s=dt_s),
                                             tilt_max_deg=tilt_max_deg)
        self.ctrl_state = ControllerState()
        self.hover_thrust_norm = float(vehicle.hover_thrust_norm)
        self.filter = PositionFilter(dt_s, accel_noise, pos_sigma_m, vel_sigma_mps)
        self._pos: LocalPosition | None = None
        self._att: Attitude | None = None
        self.rejected = 0
        self._lag_min: float | None = None  # smallest receive - time_boot seen [s]
        self._lag_t: float | None = None

    def observe(self, position: LocalPosition | None, attitude: Attitude | None) -> None:
        if position is not None and position is not self._pos:
            if self.filter.t is None or position.t >= self.filter.t:
                age = self.fix_age_s(position)
                # The fix is fused at its receive time, so it is moved there along its own
                # velocity: a fix 60 ms old at 3 m/s would otherwise put the vehicle 0.18 m
                # behind where it is (what a loaded host's late vehicle and loop cost on the
                # bench, docs/vehicle.md); 1/2 a age^2 is the error left (1 cm at 6 m/s^2).
                p = position.p_enu_m + position.v_enu_mps * age
                _, report = self.filter.update(position.t, p, position.v_enu_mps)
                self.rejected += not report.accepted
            self._pos = position
        self._att = attitude

    def fix_age_s(self, position: LocalPosition) -> float:
        """Age [s] of a fix at its receive time, from the autopilot's own timestamps.

        ``receive time - time_boot`` is the clock offset plus the delivery delay; its
        smallest value seen is the offset plus the fastest delivery, so a fix is that much
        older than the fastest. The smallest value may grow by ``FIX_CLOCK_DRIFT`` per
        second (crystal drift between the two clocks); a jump of more than
        ``FIX_AGE_MAX_S`` (an autopilot reboot) restarts the estimate.
        """
        lag = position.t - position.time_boot_s
        if self._lag_min is not None and self._lag_t is not None:
            self._lag_min += FIX_CLOCK_DRIFT * max(position.t - self._lag_t, 0.0)
        if self._lag_min is None or lag < self._lag_min or lag - self._lag_min > FIX_AGE_MAX_S:
            self._lag_min = lag
        self._lag_t = position.t
        return lag - self._lag_min

    def estimate(self, t: float) -> LocalState | None:
        return None if self._pos is None else filtered_state(self.filter, self._att, t)

    def control(self, t: float, ref: np.ndarray, state: LocalState) -> TrackOutput:
        from onboard.control.controller import VehicleEstimate

        w = self._att.rates_flu_radps if self._att is not None else np.zeros(3)
        est = VehicleEstimate(state.p_enu_m, state.v_enu_mps, state.q_wxyz, w)
        self.ctrl_state, out = self.controller.step(t, ref, est, self.ctrl_state)
        return TrackOutput(q_sp_wxyz=out.q_sp_wxyz, thrust_norm=out.thrust_norm,
                           body_rates_ff_radps=out.body_rates_ff_radps,
                           saturated=bool(out.saturated or out.tilt_limited),
                           feasible=bool(out.feasible),
                           fields={"thrust_n": out.thrust_n, "tilt_deg": out.tilt_deg})
