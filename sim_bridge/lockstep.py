"""Lockstep simulator: both agents, the channel and the radio stack in one process.

``run(scenario, seed)`` steps, at the scenario's control rate, for each agent: the radio
(``onboard.runtime.radio.RadioCore`` with real ``onboard.link.messages.Codec`` bytes: encoded,
authenticated and counted), the control unit (built by ``onboard.units.build``: the stand-on
``onboard.units.standon``, the give-way ``onboard.units.giveway``, its baselines or the formation
unit), the estimator and controller, and the vehicle: the full quadrotor physics of
``sim_bridge.physics.quadrotor`` at the physics rate (default), or a kinematic stand-in
(``vehicle_model="kinematic"``: the reference plus a seeded, smooth tracking error within the
controller's stated bound, plus the closed loop's response to the scenario's wind) fast enough
for safety campaigns of hundreds of runs. The scenario's ``[wind]`` (steady ``mean_mps``,
turbulence ``gust_std_mps``) acts on both models (``sim_bridge.physics.wind.wind_model``), one
air mass for both agents. Datagrams cross the seeded Gilbert-Elliott link of
``sim_bridge.radio.channel_sim`` (distance- and speed-dependent, with the scenario's loss, burst,
delay and outage overrides). Everything random comes from one ``numpy.random.SeedSequence`` of
the seed, so a run is reproducible bit for bit.

With ``out_dir`` the run folder of docs/run-folder.md is written (one MCAP per agent and
``summary.json``); the summary returned is computed from in-memory data, independently of
the logs (``giveway analyze`` recomputes it from them).

Between events, without a run folder, faults or a formation, the quadrotors fly spans of
quiet steps in one compiled call (``sim_bridge.quiet_spans``: no datagram due or in flight,
both units quiet by their own ``quiet_until``), bit for bit as step by step.

Faults (``onboard.config.faults``, docs/faults.md) are injected where they happen: a frozen
telemetry in :class:`Telemetry`, a stalled or slow control unit and a shifted clock in the
loop of :func:`run`, a push as a force on the vehicle, a blackout at the radios.

CLI: ``giveway sim SCENARIO --out DIR [--seed N] [--baseline periodic|ideal]
[--vehicle-model quadrotor|kinematic] [--fault SPEC]... [--disable-monitor NAME]...``.
"""

from __future__ import annotations

import argparse
import dataclasses
import heapq
import json
import math
import time
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from offboard.analysis.late_share import (
    by_distance,
    exchange_starts,
    late_exchanges,
    request_details,
)
from onboard.config.faults import (
    MONITORS,
    Fault,
    amount_at,
    any_active,
    clock_offset_s,
    of_agent,
    parse_faults,
)
from onboard.config.scenarios import Scenario, load_scenario, start_positions
from onboard.link.crypto import LinkKeys
from onboard.link.messages import MessageKind
from onboard.runtime.radio import RadioCore, RetryPolicy

# Unit construction lives onboard (the bench and flight build the same units); its names
# stay importable from here.
from onboard.units.build import (
    GIVEWAY_ID,
    STANDON_ID,
    build_units,
)
from onboard.units.interfaces import ClockStep, LocalState, link_attempts, per_try_tau_s
from sim_bridge.faults import PushWind, push_direction
from sim_bridge.physics import closed_loop as _cl

AGENTS = ("stand_on", "give_way")
BASELINES = ("event", "periodic", "ideal")
VEHICLE_MODELS = ("quadrotor", "kinematic")
#: Pre-shared key of simulated runs (a fixed test key: lockstep runs are not secret).
SIM_PSK = bytes(range(32))
#: Share of the controller's tracking-error bound used by the kinematic model's error.
KINEMATIC_ERROR_SHARE = 0.8
#: Floor of the radio's S_S retry spacing [s]: the event generator retries requests itself
#: (after the answer bound), so radio retries only need to beat the next request.
RADIO_SPACING_MIN_S = 0.1


# ----------------------------------------------------------------------------- vehicles


@dataclass
class _Truth:
    """One agent at one control step: true and estimated state, the reference tracked."""

    p: np.ndarray
    v: np.ndarray
    p_est: np.ndarray
    v_est: np.ndarray
    p_ref: np.ndarray
    v_ref: np.ndarray
    extra: dict = field(default_factory=dict)


class Telemetry:
    """The position fixes that reach one agent, under its ``telemetry_freeze`` faults.

    While a freeze is active no fix arrives. With the ``stale_telemetry`` monitor on, a
    last fix older than ``stale_after_s`` is stale (``onboard.runtime.loop.CoreParams``'s
    rule): its state is held, not extrapolated, and the vehicle flies level at hover
    thrust; before that bound, or with the monitor off, the state is predicted on.
    """

    def __init__(self, faults: Sequence[Fault], agent: str, stale_after_s: float,
                 monitor: bool) -> None:
        self._faults = of_agent(faults, agent, ("telemetry_freeze",))
        self._agent = agent
        self._bound = float(stale_after_s)
        self._monitor = monitor
        self._fix: tuple[float, np.ndarray, np.ndarray] | None = None

    def fresh(self, t: float, p_m: np.ndarray | None = None,
              v_mps: np.ndarray | None = None) -> bool:
        """Whether a fix arrives at ``t`` (then it is the last fix; its measured state, if
        given, is what :meth:`estimate` holds or extrapolates)."""
        if self._fix is not None and any_active(self._faults, "telemetry_freeze",
                                                self._agent, t):
            return False
        self._fix = (t, p_m, v_mps)
        return True

    def stale(self, t: float) -> bool:
        return (self._monitor and self._fix is not None
                and t - self._fix[0] > self._bound + 1e-9)

    def age_s(self, t: float) -> float:
        return 0.0 if self._fix is None else t - self._fix[0]

    def estimate(self, t: float, p_m: np.ndarray, v_mps: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
        """The kinematic model's estimate: the measurement, or the last fix held (stale)
        or extrapolated at its velocity."""
        if self.fresh(t, p_m, v_mps):
            return p_m, v_mps
        t_fix, p_fix, v_fix = self._fix
        return (p_fix, v_fix) if self.stale(t) else (p_fix + (t - t_fix) * v_fix, v_fix)


class KinematicVehicle:
    """The reference plus a smooth seeded error ``e(t)`` with ``||e|| <= bound_m``.

    ``e(t) = bound/sqrt(3) * sum_i a_i sin(w_i t + phi_i)`` per axis with ``sum_i a_i = 1``,
    so each axis stays within ``bound/sqrt(3)`` and the norm within ``bound``. Frequencies
    0.2-2 Hz mimic the closed loop's error spectrum; measured state = truth + sensor noise.

    With ``wind`` (a ``sim_bridge.physics.wind`` model), the error also holds the closed
    loop's response to it (:class:`_WindResponse`), so wind is applied, never ignored.
    """

    def __init__(self, bound_m: float, pos_std_m: float, vel_std_mps: float,
                 rng: np.random.Generator, n_terms: int = 3,
                 wind: _WindResponse | None = None, planar: bool = False) -> None:
        amp = rng.dirichlet(np.ones(n_terms), size=3) * bound_m / math.sqrt(3.0)
        if planar:  # a ground robot: its error is in the plane, the norm still within bound
            amp = amp * math.sqrt(1.5)
            amp[2] = 0.0
        w = rng.uniform(2 * math.pi * 0.2, 2 * math.pi * 2.0, size=(3, n_terms))
        phi = rng.uniform(0, 2 * math.pi, size=(3, n_terms))
        # (amplitude, rate, phase) per axis as Python floats: scalar math is ~10x faster
        # than numpy on arrays this small, and this runs twice per control step.
        self._terms = [list(zip(amp[i].tolist(), w[i].tolist(), phi[i].tolist(), strict=True))
                       for i in range(3)]
        self._std = (pos_std_m, vel_std_mps)
        self._rng = rng
        self._wind = wind
        self._planar = planar

    def error(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Tracking error ``e(t)`` [m] and its rate [m/s] (ENU)."""
        e, de = [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
        for i, terms in enumerate(self._terms):
            for a, w, ph in terms:
                x = w * t + ph
                e[i] += a * math.sin(x)
                de[i] += a * w * math.cos(x)
        if self._wind is not None:
            e_w, de_w = self._wind.error()
            return np.array(e) + e_w, np.array(de) + de_w
        return np.array(e), np.array(de)

    def sense(self, t: float, traj: Any, t_ref: float | None = None,
              fix: Telemetry | None = None) -> _Truth:
        """The state at ``t``; the reference is read at ``t_ref`` (the agent's clock, default
        ``t``). ``fix`` withholds the measurement during a telemetry freeze."""
        e, de = self.error(t)
        flat = traj.flat_outputs(t if t_ref is None else t_ref)
        p_ref, v_ref = flat[0], flat[1]
        p, v = p_ref + e, v_ref + de
        n = self._rng.standard_normal(6)
        if self._planar:
            n[2] = n[5] = 0.0
        p_est, v_est = p + self._std[0] * n[:3], v + self._std[1] * n[3:]
        if fix is not None:
            p_est, v_est = fix.estimate(t, p_est, v_est)
        return _Truth(p, v, p_est, v_est, p_ref, v_ref)

    def act(self, t: float, traj: Any, dt: float, t_ref: float | None = None,
            setpoint: bool = True) -> dict:
        if self._wind is not None:
            self._wind.advance(t, dt)
        return {}


class _WindResponse:
    """Position error of the closed loop under a wind: the kinematic model's wind.

    Per axis, the controller's PID on the desired acceleration
    (``onboard.control.controller.ControllerGains``) closes ``e'' = a_w - kd e' - kp e -
    ki int(e)`` around the disturbance ``a_w = k w(t) / m`` (the wind model's drag ``k``
    [N/(m/s)] on the air velocity ``w`` [m/s], mass ``m`` [kg]); the still-air drag on the
    vehicle's own speed is part of the seeded error. The linear system is stepped exactly
    with the disturbance held over each control step (zero-order hold), from rest. A steady
    wind thus gives a transient the integrator removes; gusts a lasting error.
    """

    def __init__(self, wind: Any, mass_kg: float, dt_s: float) -> None:
        from scipy.linalg import expm

        from onboard.control.controller import ControllerGains

        g = ControllerGains()
        self._wind = wind
        self._scale = float(wind.drag_n_per_mps) / float(mass_kg)
        self._x = np.zeros((3, 3))  # per axis: int(e), e, e'
        ad, bd = [], []
        for kp, kd, ki in ((g.kp_xy, g.kd_xy, g.ki_xy),) * 2 + ((g.kp_z, g.kd_z, g.ki_z),):
            aug = np.zeros((4, 4))
            aug[:3, :3] = [[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [-ki, -kp, -kd]]
            aug[2, 3] = 1.0
            m = expm(aug * dt_s)
            ad.append(m[:3, :3])
            bd.append(m[:3, 3])
        self._ad, self._bd = np.array(ad), np.array(bd)
        self._dt = dt_s

    def error(self) -> tuple[np.ndarray, np.ndarray]:
        """Wind part of the error [m] and its rate [m/s] (ENU) at the current step."""
        return self._x[:, 1].copy(), self._x[:, 2].copy()

    def advance(self, t: float, dt_s: float) -> None:
        if not math.isclose(dt_s, self._dt):
            raise ValueError(f"wind response built for steps of {self._dt} s, got {dt_s} s")
        a_w = self._scale * np.asarray(self._wind.air_velocity_mps(t, np.zeros(3)), float)
        self._x = np.einsum("aij,aj->ai", self._ad, self._x) + self._bd * a_w[:, None]


class NoiseStream:
    """A vehicle's sensor noise: six standard normals per sense from its own numpy stream,
    drawn in blocks. numpy's ``Generator`` fills an array one number after the other, so a
    block holds the very numbers that one draw of six per step gave, in order; a quiet span
    (``sim_bridge.quiet_spans``) reads the next steps' rows before it knows how many it
    takes (:meth:`peek`, then :meth:`take`)."""

    BLOCK_STEPS = 512

    def __init__(self, rng: np.random.Generator) -> None:
        self._rng = rng
        self._rows = np.empty((0, 6))
        self._i = 0

    def peek(self, m: int) -> np.ndarray:
        """The next ``m`` steps' rows (m, 6), not consumed."""
        if self._i + m > len(self._rows):
            rest = self._rows[self._i:]
            more = self._rng.standard_normal((max(self.BLOCK_STEPS, m - len(rest)), 6))
            self._rows, self._i = np.concatenate([rest, more]), 0
        return self._rows[self._i:self._i + m]

    def take(self, m: int) -> np.ndarray:
        """The next ``m`` steps' rows (m, 6), consumed."""
        rows = self.peek(m)
        self._i += m
        return rows


@dataclass(frozen=True)
class SpanConsts:
    """A quadrotor's buffer and kernel constants, and its physics ``(steps per control
    period, step [s])``, for ``sim_bridge.quiet_spans``."""

    buffer: np.ndarray
    kc: np.ndarray
    sigma: tuple[float, float]
    cs: np.ndarray
    vc: np.ndarray
    qc: np.ndarray
    physics: tuple[int, float]


class QuadrotorVehicle:
    """Full physics: ``sim_bridge.physics.quadrotor`` at the physics rate, filter and controller.

    The three run as the compiled step of ``sim_bridge.physics.closed_loop`` on one buffer;
    the objects are built for their constants (and their checks of them)."""

    def __init__(self, vehicle: str, traj: Any, scen: Scenario, tilt_max_deg: float,
                 rng: np.random.Generator, wind_seed: int,
                 push: tuple[Sequence[Fault], np.ndarray] | None = None) -> None:
        from onboard.config.vehicles import load_vehicle
        from onboard.control.controller import FlatnessController
        from onboard.control.estimation import PositionFilter
        from sim_bridge.physics.closed_loop import new_buffer
        from sim_bridge.physics.quadrotor import Quadrotor, QuadState, SensorNoise

        params = load_vehicle(vehicle)
        wind = scenario_wind(scen, params.drag_n_per_mps, wind_seed)
        if push is not None:
            wind = PushWind(wind, push[0], push[1], params.mass_kg,
                            float(np.mean(params.drag_n_per_mps)))
        self._quad = Quadrotor(params, wind=wind, dt_s=1.0 / scen.physics_hz)
        ctrl = FlatnessController(params, tilt_max_deg=tilt_max_deg)
        pos_std = max(scen.sensors.position_std_m, 1e-4)
        vel_std = max(scen.sensors.velocity_std_mps, 1e-4)
        noise = SensorNoise(pos_std, vel_std)
        filt = PositionFilter(1.0 / scen.control_hz, accel_noise=5.0, pos_sigma_m=pos_std,
                              vel_sigma_mps=vel_std)
        p0 = np.asarray(traj.eval(traj.t0), dtype=float)
        state = QuadState.hover_at(p0, params)
        # On mission time, where sense() runs from t = 0: not at traj.t0, which is on the
        # agent's clock (the give-way's plan moves by the pre-flight's offset estimate; a
        # lossy start measured 10 us and the first step was "before the estimate").
        filt.reset(0.0, p0, np.zeros(3))
        self._buf = new_buffer(np.concatenate([state.p_m, state.v_mps, state.q_wxyz,
                                               state.w_radps, state.rotor_radps]),
                               *filt.kernel_state())
        self._kc = np.array(filt.kernel_consts(True))
        self._sigma = (noise.pos_sigma_m, noise.vel_sigma_mps)
        self._cs, self._vc = (np.array(c) for c in ctrl.kernel_consts)
        self._qc = np.array(self._quad.kernel_consts)
        self._thrust_max_n = float(params.thrust_max_n)
        self._dt_control = 1.0 / scen.control_hz
        self._n_physics = round(self._dt_control * scen.physics_hz)
        self.noise = NoiseStream(rng)
        self._level = False  # stale telemetry: fly level at hover thrust

    def span_consts(self) -> SpanConsts:
        """What ``sim_bridge.quiet_spans`` flies this vehicle with (its buffer, in place)."""
        return SpanConsts(self._buf, self._kc, self._sigma, self._cs, self._vc, self._qc,
                          (self._n_physics, self._quad.dt_s))

    def air_span(self, t: np.ndarray, out: np.ndarray) -> int:
        """The air velocity of the physics steps of the control periods from the times ``t``
        (m,) into ``out`` (m, n, 3), as :meth:`act` asks for each; the rows used per period
        (0: calm, ``out`` untouched)."""
        n = self._n_physics
        if self._quad.wind is None:  # calm: air_steps gives no rows
            return 0
        many = getattr(self._quad.wind, "air_velocities_mps", None)
        if many is None:  # one call per period, as act makes them
            for j, tj in enumerate(t.tolist()):
                out[j] = self._quad.air_steps(tj, (0.0, 0.0, 0.0), n)
        else:  # the wind's own vector form, whose numbers are the per-period ones
            out[:] = many((t[:, None] + np.arange(n) * self._quad.dt_s).ravel()).reshape(
                len(t), n, 3)
        return n

    def sense(self, t: float, traj: Any, t_ref: float | None = None,
              fix: Telemetry | None = None) -> _Truth:
        """As :meth:`KinematicVehicle.sense`; without a fix the filter only predicts, or,
        past the stale bound with the monitor on, holds the state of the last fix."""
        t_ref = t if t_ref is None else t_ref
        z = self.noise.take(1)[0]  # SensorNoise.measure's draw, fix or not
        if fix is None or fix.fresh(t):
            mode, self._level = _cl.SENSE_FIX, False
        elif fix.stale(t):
            mode, self._level = _cl.SENSE_HOLD, True  # the estimate stays that of the last fix
        else:
            mode, self._level = _cl.SENSE_PREDICT, False
        b = self._buf
        if _cl.sense_kernel(b, z, t, mode, self._kc, *self._sigma) == _cl.SENSE_REFUSED:
            raise ValueError(f"t={t} must be finite and not before the estimate at "
                             f"{b[_cl.F_T]} s")
        # The flat outputs at t_ref: act() asks for the same (memoised by the trajectory).
        flat = traj.flat_outputs(t_ref)
        # One copy of the buffer's head (physics state, then the filter's p and v), handed
        # out as read-only views (a write into one would raise, not change the others).
        c = b[:_cl.F_X + 6].copy()
        c.setflags(write=False)
        x, f = _cl.X, _cl.F_X
        return _Truth(c[x:x + 3], c[x + 3:x + 6], c[f:f + 3], c[f + 3:f + 6], flat[0], flat[1],
                      {"q": c[x + 6:x + 10].tolist()})

    def act(self, t: float, traj: Any, dt: float, t_ref: float | None = None,
            setpoint: bool = True) -> dict:
        """One control period from ``t``; the setpoint flown (for the log) if asked."""
        if abs(dt - self._dt_control) > 1e-12:
            raise ValueError(f"the vehicle steps {self._dt_control} s, got {dt} s")
        b = self._buf
        # What onboard.runtime.loop flies on stale telemetry: level at hover thrust (a
        # hover reference at the held position, with no velocity to correct).
        ref = _NO_REF if self._level else traj.flat_outputs(t if t_ref is None else t_ref)
        air = self._quad.air_steps(t, tuple(b[0:3].tolist()), self._n_physics)
        if not _cl.act_kernel(b, ref, t, self._level, air, self._n_physics, self._quad.dt_s,
                          self._cs, self._vc, self._qc):
            raise ValueError(f"t={t} and the reference must be finite, t not before the "
                             f"controller's last step")
        if not setpoint:
            return {}
        thrust_n, r, q = float(b[_cl.O_THRUST]), _cl.O_ROTOR, _cl.O_QSP
        return {"rotor_radps": b[r:r + 4].tolist(), "thrust_n": thrust_n,
                "thrust_norm": min(1.0, thrust_n / self._thrust_max_n),
                "q_sp": b[q:q + 4].tolist(), "tilt_deg": float(b[_cl.O_TILT])}


_NO_REF = np.zeros((5, 3))  # the level flight's reference is built in the kernel


# ------------------------------------------------------------------------------ channel


class _Channel:
    """Both directions over one reciprocal link, with outages and an in-flight queue."""

    def __init__(self, scen: Scenario, rng: np.random.Generator) -> None:
        from onboard.config.channels import load_channel
        from sim_bridge.radio.channel_sim import GilbertElliottLink, LossOverride

        params = load_channel(scen.channel.file)
        if scen.channel.overrides:
            params = params.replace(**scen.channel.overrides)
        self.params = params
        ov = None
        if scen.channel.loss > 0.0:
            ov = LossOverride(scen.channel.loss, scen.channel.burst_len_mean)
        self._link = GilbertElliottLink(params, rng, override=ov,
                                        extra_delay_s=scen.channel.extra_delay_s)
        self._outages = scen.channel.outages
        self._rng = rng
        self._queue: list[tuple[float, int, str, bytes]] = []
        self._n = 0

    def send(self, t: float, dst: str, data: bytes, d_m: float, v_rel_mps: float) -> Any:
        """Send ``data`` to ``dst``; the radio's report: ``(attempts, delivered)``."""
        sender = AGENTS.index(dst) ^ 1
        dl = self._link.transmit(t, max(d_m, 0.1), v_rel_mps, len(data), sender)
        ok = dl.delivered
        for o in self._outages:
            if o.t0_s <= t < o.t1_s and self._rng.random() < o.loss:
                ok = False
        if ok:
            self._n += 1
            heapq.heappush(self._queue, (t + dl.delay_s, self._n, dst, data))
        return dl.attempts, ok

    def next_arrival_s(self) -> float:
        """When the next datagram in flight arrives [s] (``inf``: none is)."""
        return self._queue[0][0] if self._queue else math.inf

    def arrivals(self, t: float) -> list[tuple[float, str, bytes]]:
        out = []
        while self._queue and self._queue[0][0] <= t + 1e-12:
            ta, _, dst, data = heapq.heappop(self._queue)
            out.append((ta, dst, data))
        return out


# ------------------------------------------------------------------------------- runner


def run(scenario: Scenario | str, seed: int | None = None, out_dir: str | Path | None = None,
        *, vehicle_model: str = "quadrotor", baseline: str = "event",
        faults: Sequence[Fault] = (), clock_offsets_s: Mapping[str, float] | None = None,
        disable_monitors: Sequence[str] = ()) -> dict:
    """Simulate one scenario; returns the summary (and writes the run folder if asked).

    Parameters
    ----------
    scenario : Scenario or str
        A scenario or its name/path.
    seed : int, optional
        Seed of every random process; default the scenario's.
    out_dir : path, optional
        Run folder to write (``summary.json``, ``stand_on.mcap``, ``give_way.mcap``).
    vehicle_model : {"quadrotor", "kinematic"}
    baseline : {"event", "periodic", "ideal"}
        The give-way's communication policy.
    faults : sequence of onboard.config.faults.Fault
        Injected faults (``--fault``, every kind of ``onboard.config.faults``).
    disable_monitors : sequence of str
        Run-time monitors to switch off (``onboard.config.faults.MONITORS``; tests and
        campaigns only: they show that the monitor is what keeps a faulted run safe).
    clock_offsets_s : mapping of agent to float, optional
        Each agent's clock reads true time plus this [s]: its control unit, radio and
        controller run on it (its desired trajectory too). Logs stay on true time.

    Returns
    -------
    dict
        The ``summary.json`` fields (docs/run-folder.md) plus ``baseline``,
        ``vehicle_model``, ``messages_total``, ``steps``.
    """
    scen = load_scenario(scenario) if isinstance(scenario, str | Path) else scenario
    if vehicle_model not in VEHICLE_MODELS:
        raise ValueError(f"vehicle_model must be one of {VEHICLE_MODELS}, got {vehicle_model!r}")
    if baseline not in BASELINES:
        raise ValueError(f"baseline must be one of {BASELINES}, got {baseline!r}")
    off = set(disable_monitors)
    if off - set(MONITORS):
        raise ValueError(f"disable_monitors: {sorted(off - set(MONITORS))} not among "
                         f"{', '.join(MONITORS)}")
    seed = scen.seed if seed is None else int(seed)
    wall0 = time.perf_counter()
    ss = np.random.SeedSequence(seed)
    children = ss.spawn(6)
    rng_chan, rng_radio_s, rng_radio_g, rng_veh_s, rng_veh_g = (
        np.random.default_rng(s) for s in children[:5])
    # One air mass for both agents (the turbulence is uniform in space); a sixth child, so
    # the first five streams, hence every calm run, are those of before wind existed.
    wind_seed = int(children[5].generate_state(1)[0])

    from onboard.config.vehicles import declared_tracking_bounds_m

    track = dict(zip(AGENTS, declared_tracking_bounds_m(scen), strict=True))
    chan = _Channel(scen, rng_chan)
    units = build_units(scen, baseline, chan.params, (track["stand_on"], track["give_way"]),
                        emit_prediction=out_dir is not None)
    offsets = _clock_offsets(clock_offsets_s)
    pre = _preflight(scen, units, ss, offsets, 1.0 / scen.control_hz,
                     gate="start_gate" not in off)
    if "tracking_bound" in off and hasattr(units["give_way"].cfg, "track_monitor"):
        units["give_way"].cfg = dataclasses.replace(units["give_way"].cfg, track_monitor=False)
    trajs = {a: units[a].cfg.desired for a in AGENTS}
    starts = {a: np.asarray(trajs[a].eval(trajs[a].t0), dtype=float) for a in AGENTS}

    vehicles: dict[str, Any] = {}
    for name, spec, rng in (("stand_on", scen.standon, rng_veh_s),
                            ("give_way", scen.giveway, rng_veh_g)):
        pushes = of_agent(faults, name, ("tracking_disturbance",))
        other = "give_way" if name == "stand_on" else "stand_on"
        push = (pushes, push_direction(starts[name], starts[other])) if pushes else None
        if spec.limits.planar:
            vehicles[name] = _ground_vehicle(vehicle_model, spec, trajs[name], scen, rng,
                                             KINEMATIC_ERROR_SHARE * track[name], push)
        elif vehicle_model == "kinematic":
            vehicles[name] = KinematicVehicle(KINEMATIC_ERROR_SHARE * track[name],
                                              scen.sensors.position_std_m,
                                              scen.sensors.velocity_std_mps, rng,
                                              wind=_kinematic_wind(scen, spec.vehicle,
                                                                   wind_seed, push))
        else:
            vehicles[name] = QuadrotorVehicle(spec.vehicle, trajs[name], scen,
                                              spec.limits.tilt_max_deg, rng, wind_seed, push)
    from onboard.runtime.guidance import StepTimes
    from onboard.runtime.loop import CoreParams

    stale_after_s = CoreParams.__dataclass_fields__["stale_after_s"].default
    fixes = {a: Telemetry(faults, a, stale_after_s, "stale_telemetry" not in off)
             for a in AGENTS}
    step_times = {a: StepTimes() for a in AGENTS}
    pending: dict[str, tuple[float, float, Any] | None] = {a: None for a in AGENTS}
    was_stale = {a: False for a in AGENTS}

    ids = {"stand_on": STANDON_ID, "give_way": GIVEWAY_ID}
    peer = {"stand_on": "give_way", "give_way": "stand_on"}
    msg_count: dict[str, Counter] = {"tx": Counter(), "rx": Counter()}
    loggers: dict[str, Any] = {}
    if out_dir is not None:
        from onboard.logs.flightlog import RunLogger

        Path(out_dir).mkdir(parents=True, exist_ok=True)
        # duration_s: the span flown, so a log cut short says so even without summary.json.
        # answer_latency_s, epsilon: what the analysis compares measured round trips with
        # (2 tau_max + latency, late share against epsilon).
        meta = {"scenario": scen.name, "seed": str(seed), "baseline": baseline,
                "vehicle_model": vehicle_model, "duration_s": repr(float(scen.duration_s)),
                "epsilon": repr(float(chan.params.epsilon))}
        if scen.airspace is not None:
            from onboard.planning.airspace import airspace_record

            meta["airspace"] = json.dumps(airspace_record(scen.airspace))
        latency = _answer_latency_s(units["give_way"].cfg)
        if latency is not None:
            meta["answer_latency_s"] = repr(latency)
        if faults or off:
            meta["faults"] = json.dumps([f.record() for f in faults])
            meta["monitors_disabled"] = json.dumps(sorted(off))
        # Each log says which tracking bound its agent was declared to keep (accept reads it).
        loggers = {a: RunLogger(out_dir, a, metadata=meta | {
            "tracking_bound_m": repr(track[a])}) for a in AGENTS}

    def on_packet(agent: str):
        def cb(rec: dict) -> None:
            if rec.get("kind") != "rejected":
                msg_count[rec["direction"]][rec["kind"]] += 1
            if agent in loggers:
                extra = {k: v for k, v in rec.items()
                         if k not in ("t", "direction", "kind", "seq", "nbytes", "delivered")}
                loggers[agent].radio(rec["t"], rec["direction"], rec["kind"], rec["seq"],
                                     rec["nbytes"], rec.get("delivered"), **extra)
        return cb

    from onboard.link.messages import Codec

    spacing = RADIO_SPACING_MIN_S
    # One process holds both agents, so each knows the other's session (its id, which
    # is fixed: no draw from the seeded streams) and no handshake runs.
    radios = {
        a: RadioCore(Codec(LinkKeys.from_psk(SIM_PSK, ids[a], ids[peer[a]]),
                           session_id=ids[a]),
                     RetryPolicy(spacing_s=spacing, max_attempts=4),
                     rng=r, on_packet=on_packet(a), mtu_bytes=chan.params.mtu_bytes)
        for a, r in (("stand_on", rng_radio_s), ("give_way", rng_radio_g))}
    for a in AGENTS:
        radios[a].codec.trust_peer_session(ids[peer[a]])

    dt = 1.0 / scen.control_hz
    spacing_every = max(int(scen.control_hz), 1)  # refresh the retry spacing once a second
    n_steps = int(round(scen.duration_s * scen.control_hz))
    inbox: dict[str, list] = {a: [] for a in AGENTS}
    reports: dict[str, list] = {a: [] for a in AGENTS}
    clock_at = {a: math.nan for a in AGENTS}  # each agent clock's offset from mission time
    gw_requests: list[tuple[float, bool, float]] = []
    gw_answers: list[tuple[float, Any]] = []
    s_min, s_max = scen.separation.s_min_m, scen.separation.s_max_m
    # True positions and the references tracked, per agent and step: the separations, the
    # tracking errors, the lowest altitude and the airspace counts are computed from them.
    flown = np.empty((len(AGENTS), n_steps + 1, 3))
    p_ref = np.empty((len(AGENTS), n_steps + 1, 3))
    events = Counter()
    unverified = 0
    truth: dict[str, _Truth] = {}
    form = scen.formation
    phase_diffs, z_diffs, level = [], [], []

    def transmit(t: float, src: str, datagrams: list[bytes], kind: str) -> None:
        if not datagrams:
            return  # most steps send nothing: no geometry to compute
        d = float(np.linalg.norm(truth["stand_on"].p - truth["give_way"].p))
        vr = float(np.linalg.norm(truth["stand_on"].v - truth["give_way"].v))
        if any_active(faults, "radio_blackout", src, t) or any_active(
                faults, "radio_blackout", peer[src], t):
            return
        for data in datagrams:
            attempts, ok = chan.send(t, peer[src], data, d, vr)
            if src in loggers:
                # The radio's own report per datagram: MAC attempts and the outcome.
                loggers[src].log("/link", t, {"kind": kind, "bytes": len(data),
                                              "attempts": attempts, "delivered": ok,
                                              "d_m": d})
            # The radio's tx status of each attempt feeds its agent's estimator D (an
            # outage's loss looks like the last attempt lost, as on a real radio).
            reports[src].extend(link_attempts(t, attempts, ok, chan.params.retry_spacing_s))

    def log_event(a: str, t: float, kind: str, details: dict) -> None:
        events[kind] += 1
        if a in loggers:
            loggers[a].event(t, kind, **_jsonable(details))

    def apply(a: str, k: int, t: float, tl: float, out: Any) -> None:
        """Hand one step's output of ``a``'s unit (computed at its clock's ``tl``) on."""
        nonlocal unverified
        if a in loggers and any(ev.type == "delay_update" for ev in out.events):
            loggers[a].log("/delay", t, delay_record(out.delay_estimate))
        if out.delay_estimate is not None and (
                k % spacing_every == 0 or any(ev.type == "reception" for ev in out.events)):
            # Each radio retries ``2 tau_max`` of its own agent's estimator apart (method.md
            # section 8: the stand-on has one too), or slower when its observed round
            # trips say the link is slower than the model knows.
            tau = per_try_tau_s(out.delay_estimate)
            rtts = radios[a].stats().rtt_samples_s[-16:]
            slow = 1.25 * max(rtts) if rtts else 0.0
            radios[a].set_spacing(min(max(2.0 * tau, slow, RADIO_SPACING_MIN_S), 1.0))
        for msg in out.outbox:
            # Requests are retried by the event generator itself (new seq, 2 tau_max);
            # S_S is retried by the radio until the give-way ACKs it.
            reliable = msg.kind is MessageKind.STAND_ON_DATA
            transmit(t, a, radios[a].send(tl, msg, reliable=reliable), msg.kind.name.lower())
        for ev in out.events:
            if a == "give_way":
                _note_exchange(ev, t, gw_requests, gw_answers)
            # Times the give-way flew on without a verified contingency (issue 12).
            unverified += (str(ev.type) == "no_verified_contingency" or (
                str(ev.type) == "reactive_change" and not ev.details.get("verified", True)))
            log_event(a, t, str(ev.type), ev.details)
        if out.trajectory_changed or k == 0:
            trajs[a] = out.trajectory
            if a in loggers:
                loggers[a].trajectory(t, out.trajectory)
        if a in loggers and out.clock is not None:
            loggers[a].log("/clock", t, out.clock.to_log())
        if a in loggers and out.prediction is not None:
            loggers[a].prediction(t, out.prediction.to_log(), t_data=out.prediction.t_s)

    if pre is not None:
        # Before t = 0: stamped 0 in the log (MCAP times are unsigned), ``t_s`` says when.
        for t_ev, ev in pre.events:
            events[str(ev.type)] += 1
            if "give_way" in loggers:
                loggers["give_way"].event(0.0, str(ev.type), t_s=t_ev, **_jsonable(ev.details))
        if not pre.ready:
            n_steps = -1  # refused: nothing is flown (the summary says why)
    # Each agent's faults by kind, once: most runs have none, and the loop asks every step.
    faulted = {(kind, a): of_agent(faults, a, (kind,)) for kind in
               ("clock_offset", "companion_freeze", "compute_delay", "radio_blackout")
               for a in AGENTS}
    spans = None
    if (not loggers and not faults and form is None and (pre is None or pre.ready)
            and all(isinstance(v, QuadrotorVehicle) for v in vehicles.values())
            and all(hasattr(u, "quiet_until") for u in units.values())):
        from sim_bridge.quiet_spans import QuietSpans

        spans = QuietSpans(AGENTS, vehicles, units, radios, chan, offsets, dt, n_steps,
                           spacing_every)
    k = -1
    while k < n_steps:
        k += 1
        if (spans is not None and k > 0 and not any(reports.values())
                and not any(inbox.values())):
            done = spans.fly(k, trajs, fixes, flown, p_ref)
            if done:
                k += done - 1
                continue
        t = k * dt
        # Each agent's own clock (a clock_offset fault shifts it): its unit, radio and
        # reference run on it; the physics, the channel and the logs on mission time.
        ahead = {a: offsets[a] + clock_offset_s(faulted["clock_offset", a], a, t)
                 for a in AGENTS}
        tl = {a: t + ahead[a] for a in AGENTS}
        for a in AGENTS:
            if ahead[a] != clock_at[a]:  # the fault stepped it: the agent's shell knows
                if k:
                    reports[a].append(ClockStep(tl[a], ahead[a] - clock_at[a]))
                clock_at[a] = ahead[a]
        for a in AGENTS:
            truth[a] = vehicles[a].sense(t, trajs[a], tl[a], fixes[a])
            stale = fixes[a].stale(t)
            if stale != was_stale[a]:
                was_stale[a] = stale
                log_event(a, t, "telemetry_stale" if stale else "telemetry_fresh",
                          {"age_s": fixes[a].age_s(t), "bound_s": stale_after_s})
        for ta, dst, data in chan.arrivals(t):
            if any_active(faulted["radio_blackout", dst], "radio_blackout", dst, t):
                continue  # a dead radio also loses what was in flight to it
            got, acks = radios[dst].receive(
                ta + offsets[dst] + clock_offset_s(faulted["clock_offset", dst], dst, ta), data)
            inbox[dst].extend(got)
            transmit(t, dst, acks, "ack")
        for a in AGENTS:
            transmit(t, a, radios[a].due(tl[a]), "retry")
        for a in AGENTS:
            if any_active(faulted["companion_freeze", a], "companion_freeze", a, t):
                continue  # stalled: the inbox waits, the vehicle flies its trajectory on
            if pending[a] is not None:
                # A slow step (compute_delay): its output is handed on when it is done,
                # and the unit takes no new step before.
                t_done, tl_done, out = pending[a]
                if t < t_done - 1e-9:
                    continue
                pending[a] = None
                apply(a, k, t, tl_done, out)
                continue
            o = peer[a]
            slowed = faulted["compute_delay", a]
            delay_s = amount_at(slowed, "compute_delay", a, t) if slowed else 0.0
            # The measured step time (here: the injected one; the lockstep's own compute
            # takes no simulated time) whose p99 the request timing includes (never a
            # fault: every step took 0 s, and so does their p99).
            measured = (0.0 if "compute_delay" in off or not slowed
                        else step_times[a].p99_s())
            local = LocalState(truth[a].p_est, truth[a].v_est, peer_p_m=truth[o].p,
                               peer_v_mps=truth[o].v, peer_trajectory=trajs[o],
                               compute_delay_s=measured)
            items = reports[a] + [r for r in inbox[a] if r.msg.kind is not MessageKind.ACK]
            inbox[a], reports[a] = [], []
            out = units[a].step(tl[a], local, items)
            if slowed:
                step_times[a].add(delay_s)
            if delay_s > 0.0:
                pending[a] = (t + delay_s, tl[a] + delay_s, out)
            else:
                apply(a, k, t, tl[a], out)
        for i, a in enumerate(AGENTS):
            flown[i, k] = truth[a].p
            p_ref[i, k] = truth[a].p_ref
        for a in AGENTS:
            tr = truth[a]
            sp = (vehicles[a].act(t, trajs[a], dt, tl[a], setpoint=a in loggers)
                  if k < n_steps else {})
            if a in loggers:
                loggers[a].state(t, tr.p, tr.v, tr.p_est, tr.v_est, **tr.extra)
                loggers[a].setpoint(t, p_ref=tr.p_ref.tolist(), v_ref=tr.v_ref.tolist(), **sp)
        if form is not None:
            c = np.array([form.center_m[0], form.center_m[1]])
            ph = [math.degrees(math.atan2(truth[a].p[1] - c[1], truth[a].p[0] - c[0]))
                  for a in AGENTS]
            phase_diffs.append((ph[1] - ph[0]) % 360.0)
            z_diffs.append(abs(truth["stand_on"].p[2] - truth["give_way"].p[2]))
            # (1.7) applies while neither agent changes height: both references level.
            level.append(all(abs(float(truth[a].v_ref[2])) < 1e-6 for a in AGENTS))

    if n_steps < 0:  # refused: the separation at the start positions
        seps = np.array([float(np.linalg.norm(np.subtract(*start_positions(scen))))])
        track_err, z_min = 0.0, math.inf
    else:
        seps = _norms(flown[0] - flown[1])
        track_err = float(_norms(flown - p_ref).max())
        z_min = float(flown[:, :, 2].min())
    summary = {
        "scenario": scen.name, "seed": seed, "duration_s": scen.duration_s,
        "s_min_m": s_min, "s_max_m": s_max,
        "min_separation_m": float(seps.min()), "max_separation_m": float(seps.max()),
        "violations_min": int(np.sum(seps < s_min)), "violations_max": int(np.sum(seps > s_max)),
        "messages": {d: dict(sorted(c.items())) for d, c in msg_count.items()},
        "messages_total": int(sum(msg_count["tx"].values())),
        "events": dict(sorted(events.items())),
        "unverified_contingencies": unverified,
        "max_tracking_error_m": track_err,
        "baseline": baseline, "vehicle_model": vehicle_model, "steps": n_steps + 1,
        "epsilon": float(chan.params.epsilon),
        "answers_by_distance": by_distance(
            late_exchanges(exchange_starts(gw_requests), gw_answers, n_steps * dt),
            lambda tq: float(seps[min(int(round(tq / dt)), n_steps)])),
    }
    frags = {a: radios[a].stats().fragments_sent for a in AGENTS}
    if any(frags.values()):  # a radio whose MTU is below the S_S (SiK, ESP-NOW, Crazyradio)
        summary["fragments_sent"] = frags
        summary["fragment_errors"] = {a: radios[a].stats().fragment_errors for a in AGENTS}
    if pre is not None:
        summary["preflight"] = pre.summary()
        if not pre.ready:
            summary["mission_refused"] = pre.reason
    if any(offsets.values()):
        summary["clock_offsets_s"] = dict(offsets)
    if faults or off:
        # What was injected, and whether both vehicles stayed airborne through it (a
        # telemetry freeze brought one down on the bench, issue 12).
        summary["faults"] = [f.record() for f in faults]
        summary["monitors_disabled"] = sorted(off)
        summary["min_altitude_m"] = z_min
    if scen.airspace is not None:
        from onboard.planning.airspace import airspace_record, violation_counts

        n_obst, n_vol = violation_counts(scen.airspace, flown)
        summary.update(obstacle_violations=n_obst, volume_violations=n_vol,
                       airspace=airspace_record(scen.airspace))
    if form is not None:
        pd, zd, lv = np.asarray(phase_diffs), np.asarray(z_diffs), np.asarray(level)
        z_bar = form.z_h_m - form.z_l_m
        summary.update(
            gamma_deg=form.gamma_deg,
            center_m=[float(form.center_m[0]), float(form.center_m[1]), 0.0],
            min_phase_diff_deg=float(pd.min()), max_phase_diff_deg=float(pd.max()),
            violations_phase=int(np.sum(np.abs(pd - 180.0) > form.gamma_deg)),
            # Height difference off z_h - z_l by more than the two tracking bounds, while level.
            violations_height=int(np.sum(lv & (np.abs(zd - z_bar) > sum(track.values())))),
            level_steps=int(lv.sum()))
    summary["wall_s"] = time.perf_counter() - wall0
    if out_dir is not None:
        from onboard.logs.flightlog import write_summary

        for lg in loggers.values():
            lg.close()
        write_summary(out_dir, summary)
    return summary


def _norms(x: np.ndarray) -> np.ndarray:
    """Euclidean norms along the last axis (of 3), summed in one fixed order."""
    return np.sqrt(x[..., 0] * x[..., 0] + x[..., 1] * x[..., 1] + x[..., 2] * x[..., 2])


def _note_exchange(ev: Any, t: float, requests: list, answers: list) -> None:
    """Keep the give-way's requests ``(t, retry, lead_s, schedule_s, seq)`` and accepted
    answers ``(t, reply_to)`` for ``answers_by_distance`` (``offboard.analysis.late_share``)."""
    d = ev.details
    if ev.type == "request":
        requests.append(request_details(t, d))
    elif ev.type == "reception" and d.get("used_for_set", True):
        answers.append((t, d.get("reply_to")))


def delay_record(est: Any) -> dict:
    """The ``/delay`` record of a delay estimate (docs/run-folder.md): the bound and what it
    was computed from. ``inf`` (no finite bound meets epsilon) is logged as null."""
    fields = {"tau_max_s": est.tau_max_s, "tau_mean_s": getattr(est, "tau_mean_s", None),
              "distance_m": getattr(est, "d_ref_m", None),
              "band_hi_m": getattr(est, "band_m", (None, None))[1],
              "p_loss": getattr(est, "p_loss", None), "offset_db": getattr(est, "offset_db", None),
              "latency_excess_s": getattr(est, "latency_excess_s", None),
              "tau_try_s": getattr(est, "tau_try_s", None), "tries": getattr(est, "tries", 1),
              "reason": getattr(est, "reason", "")}
    return _jsonable(fields)


def _clock_offsets(offsets: Mapping[str, float] | None) -> dict[str, float]:
    out = dict.fromkeys(AGENTS, 0.0)
    for a, v in (offsets or {}).items():
        if a not in AGENTS or not math.isfinite(float(v)):
            raise ValueError(f"clock_offsets_s: need agents {AGENTS} with finite offsets [s], "
                             f"got {a!r}: {v!r}")
        out[a] = float(v)
    return out


def _preflight(scen: Scenario, units: dict, ss: np.random.SeedSequence,
               offsets: Mapping[str, float], dt: float, gate: bool = True) -> Any:
    """The pre-flight start confirmation and clock measurement (relay scenarios), on a
    link and radios of its own; at a go, the give-way's unit starts on its own clock,
    if it has a verified contingency there (``gate``; off: ``--disable-monitor
    start_gate``)."""
    from onboard.units.build import preflight_config
    from onboard.units.preflight import giveway_at_start, giveway_start
    from sim_bridge.preflight import preflight_radios, run_preflight

    cfg = preflight_config(scen, GIVEWAY_ID)
    if cfg is None:
        return None
    # Streams of their own (spawned after the run's six): the mission's are untouched.
    s_chan, s_radio, s_noise = ss.spawn(3)
    chan = _Channel(scen, np.random.default_rng(s_chan))
    radios = preflight_radios(SIM_PSK, {"stand_on": STANDON_ID, "give_way": GIVEWAY_ID},
                              s_radio)
    noise = np.random.default_rng(s_noise)
    w_s = units["stand_on"].cfg.desired
    p_s, p_g = start_positions(scen)
    # Where the stand-on spawned (its own plan's start), as its sensors measure it.
    p0 = np.asarray(w_s.eval(w_s.t0), dtype=float)
    pos_std, vel_std = scen.sensors.position_std_m, scen.sensors.velocity_std_mps

    def measured() -> tuple[np.ndarray, np.ndarray]:
        n = noise.standard_normal(6)
        return p0 + pos_std * n[:3], vel_std * n[3:]

    out = run_preflight(cfg, radios, chan, dt, offsets, STANDON_ID, w_s, measured,
                        float(np.linalg.norm(np.subtract(p_s, p_g))))
    gw = units["give_way"]
    if out.ready and gate:
        why, (gw_cfg, gw_state) = giveway_start(cfg, out.state, gw.cfg, gw.state,
                                                offsets["give_way"])
        if why is not None:
            return out.refused(why)
        gw.cfg, gw.state = gw_cfg, gw_state
    elif out.ready and gw.cfg.clock is not None:
        gw.cfg, gw.state = giveway_at_start(gw.cfg, cfg, out.state, offsets["give_way"])
    return out


def scenario_wind(scen: Scenario, drag_n_per_mps: Any, seed: int) -> Any:
    """The scenario's ``[wind]`` acting on a vehicle with the given rotor drag (None: calm).

    The wind's linear drag is the mean of the vehicle file's per-axis ``drag_n_per_mps``,
    as ``giveway sim-bridge`` uses it (``sim_bridge.physics.wind.wind_model``).
    """
    from sim_bridge.physics.wind import wind_model

    return wind_model(tuple(float(x) for x in scen.wind.mean_mps), scen.wind.gust_std_mps,
                      seed, float(np.mean(drag_n_per_mps)))


def _kinematic_wind(scen: Scenario, vehicle: str, seed: int,
                    push: tuple[Sequence[Fault], np.ndarray] | None = None
                    ) -> _WindResponse | None:
    """The kinematic model's wind response (with the agent's pushes, if any)."""
    from onboard.config.vehicles import load_vehicle

    calm = not np.any(scen.wind.mean_mps) and scen.wind.gust_std_mps == 0.0
    if calm and push is None:
        return None  # calm: no vehicle file to read, the run is as before wind existed
    params = load_vehicle(vehicle)
    wind = scenario_wind(scen, params.drag_n_per_mps, seed)
    if push is not None:
        wind = PushWind(wind, push[0], push[1], params.mass_kg,
                        float(np.mean(params.drag_n_per_mps)))
    return _WindResponse(wind, params.mass_kg, 1.0 / scen.control_hz)


def _ground_vehicle(vehicle_model: str, spec: Any, traj: Any, scen: Scenario,
                    rng: np.random.Generator, bound_m: float, push: Any) -> Any:
    """A ground robot: the kinematic stand-in with its error in the plane, or the
    diff-drive dynamics (``sim_bridge.ground_vehicle``). Wind does not move it."""
    if vehicle_model == "kinematic":
        if push is not None:
            raise ValueError("tracking_disturbance: not supported for ground robots")
        return KinematicVehicle(bound_m, scen.sensors.position_std_m,
                                scen.sensors.velocity_std_mps, rng, planar=True)
    from onboard.config.vehicles import load_vehicle
    from sim_bridge.ground_vehicle import GroundVehicle

    return GroundVehicle(load_vehicle(spec.vehicle), traj, scen, rng, push)


def _answer_latency_s(cfg: Any) -> float | None:
    """The give-way's processing latency of a request-answer exchange [s] (relay units keep
    it in their ``EventConfig``, the formation's in its own config; baselines may have none)."""
    events = getattr(cfg, "events", None)
    latency = getattr(events if events is not None else cfg, "latency_s", None)
    return None if latency is None else float(latency)


def _jsonable(d: Any) -> Any:
    if isinstance(d, dict):
        return {str(k): _jsonable(v) for k, v in d.items()}
    if isinstance(d, list | tuple):
        return [_jsonable(v) for v in d]
    if isinstance(d, np.ndarray):
        return d.tolist()
    if isinstance(d, np.generic):
        return d.item()
    if isinstance(d, float) and not math.isfinite(d):
        return None
    return d


# ---------------------------------------------------------------------------------- CLI


def add_cli(sub: Any) -> None:
    """``giveway sim SCENARIO --out DIR [--seed N] [--baseline periodic|ideal] [--force]``."""
    from offboard.run_checks import add_force_argument

    p = sub.add_parser("sim", help="lockstep simulation of one scenario",
                       description="Run both agents, the channel and the radio in lockstep; "
                       "write the run folder and judge it as `giveway accept` does (exit 0 "
                       "on PASS, 1 on FAIL, 2 on bad input).")
    p.add_argument("scenario", help="scenario name (scenarios/NAME.toml) or path")
    p.add_argument("--out", required=True, type=Path, help="run folder to write (must not "
                   "hold a run yet, unless --force)")
    p.add_argument("--seed", type=int, default=None, help="RNG seed (default: the scenario's)")
    p.add_argument("--baseline", choices=("periodic", "ideal"), default=None,
                   help="run a baseline give-way instead of the event-based one")
    p.add_argument("--vehicle-model", choices=VEHICLE_MODELS, default="quadrotor")
    add_force_argument(p)
    add_fault_arguments(p)
    p.set_defaults(func=_cli_run)


def add_fault_arguments(p: argparse.ArgumentParser) -> None:
    """``--fault`` and ``--disable-monitor``, the same in ``giveway sim``, ``bench`` and
    ``campaign`` (docs/faults.md)."""
    from onboard.config.faults import KINDS

    p.add_argument("--fault", action="append", default=[],
                   metavar="KIND:AGENT@T:DURATION[:AMOUNT]",
                   help=f"inject a fault (repeatable): {', '.join(KINDS)} on stand_on or "
                        f"give_way from mission time T [s] for DURATION [s] "
                        f"(clock_offset: KIND:AGENT@T:OFFSET); docs/faults.md")
    p.add_argument("--disable-monitor", action="append", default=[], choices=tuple(MONITORS),
                   metavar="NAME", help="switch a run-time monitor off (tests and campaigns "
                   f"only, to show what it does): {', '.join(MONITORS)}")


def _cli_run(args: argparse.Namespace) -> int:
    import sys

    from offboard.run_checks import EXIT_FAIL, claim_run_dir, print_verdict

    # Everything the user typed is checked before the run starts: one line, exit 2.
    try:
        if args.seed is not None and not 0 <= args.seed < 2**63:
            raise ValueError(f"--seed must be in [0, 2^63), got {args.seed}")
        faults = parse_faults(args.fault)
        out = claim_run_dir(args.out, args.force)
        scen = load_scenario(args.scenario)
    except (FileNotFoundError, ValueError) as exc:
        print(f"giveway sim: {exc}", file=sys.stderr)
        return 2
    s = run(scen, args.seed, out, vehicle_model=args.vehicle_model,
            baseline=args.baseline or "event", faults=faults,
            disable_monitors=args.disable_monitor)
    if "mission_refused" in s:
        print(f"giveway sim: mission refused before take-off: {s['mission_refused']}",
              file=sys.stderr)
        return EXIT_FAIL
    keys = ("scenario", "seed", "baseline", "min_separation_m", "max_separation_m",
            "violations_min", "violations_max", "messages_total", "events", "wall_s")
    print(json.dumps({k: s[k] for k in keys}, indent=1))
    return 0 if print_verdict(out) else EXIT_FAIL
