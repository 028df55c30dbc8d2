"""The lockstep quadrotor's two compiled calls fly bit for bit as the objects do.

``sim_bridge.physics.closed_loop`` runs one vehicle's control step as ``sense_kernel`` (the
fix through ``_kf_measure``, a prediction ``_kf_predict_to``, or a hold) and ``act_kernel``
(``_control_law``, then ``_hold``) on one float64 buffer, and
``sim_bridge.lockstep.QuadrotorVehicle`` flies every lockstep quadrotor through them. Its
docstring claims the results are those of the object path, bit for bit, and identical
compiled or interpreted. Pinned here exactly (float bits, no tolerance):

* the object path (:class:`_ObjectVehicle`: ``QuadrotorVehicle.sense``/``act`` as they were
  before ee2bd08, on ``PositionFilter``, ``FlatnessController`` and ``Quadrotor``) against
  the kernels, after every control step, in all 68 buffer slots: physics state and flags,
  filter state, covariance, time, time of the last fix, rejections, controller memory and
  the step's outputs; plus the ``_kf_measure`` status against the ``UpdateReport`` reason.
  Flown at control 250 Hz / physics 1 kHz on both shipped quadrotors in turbulent wind with
  sensor noise from two generators of one seed (the draw order is part of the claim), a
  reference that steps and then sweeps beyond the tilt limit (saturated and tilt-limited
  steps are asserted to occur), fixes, predictions and held (stale, level) steps; outliers
  that gate and re-initialise the filter and a non-finite fix; a landing and a crash
  (``_hold``'s ground branch, a crashed vehicle's frozen physics);
* ``QuadrotorVehicle`` itself against the object path (its wiring: constants, noise, modes);
* the kernels compiled against their ``.py_func``. The interpreted outer kernels still call
  the compiled inner ones (``_kf_measure``, ``_control_law``, ``_hold``; tests/test_kernels.py
  pins those to their own ``py_func``): compared here is the outer kernels' own code (the
  buffer layout, the mode branches, the clamps and flags);
* a non-finite ``t`` or reference: ``act_kernel`` returns False with the buffer untouched,
  and ``QuadrotorVehicle.act`` raises ValueError.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable

import numpy as np
import pytest

from onboard.config.scenarios import Scenario, WindSpec, load_scenario
from onboard.config.vehicles import load_vehicle
from onboard.control import jit
from onboard.control.controller import ControlOutput, FlatnessController, VehicleEstimate
from onboard.control.estimation import (
    KF_ACCEPTED,
    KF_GATED,
    KF_REINITIALISED,
    PositionFilter,
    UpdateReport,
)
from sim_bridge.lockstep import QuadrotorVehicle, scenario_wind
from sim_bridge.physics import closed_loop as cl
from sim_bridge.physics.closed_loop import (
    SENSE_FIX,
    SENSE_HOLD,
    SENSE_PREDICT,
    act_kernel,
    new_buffer,
    sense_kernel,
)
from sim_bridge.physics.quadrotor import Quadrotor, QuadState, RotorCommand, SensorNoise
from sim_bridge.physics.wind import TurbulentWind

DT_C = 0.004  # control period [s] (250 Hz); physics 1 kHz: 4 steps of 1 ms
N_PHYS = 4
TILT_MAX_DEG = 30.0
WIND_SEED = 5
NOISE_SEED = 11
MAX_REJECTS = 10  # PositionFilter's default, which QuadrotorVehicle keeps


@functools.cache
def _scenario() -> Scenario:
    """The relay scenario's rates and sensors, in turbulent wind."""
    scen = dataclasses.replace(load_scenario("relay"),
                               wind=WindSpec(np.array([1.5, -0.5, 0.0]), 0.8))
    assert (scen.physics_hz, scen.control_hz) == (1000, 250)
    return scen


def _slot_names() -> list[str]:
    names = [""] * cl.BUFFER_SIZE
    for start, name, n in ((cl.X, "state", 17), (cl.CRASHED, "crashed", 1),
                           (cl.ON_GROUND, "on_ground", 1), (cl.F_X, "filter x", 9),
                           (cl.F_P, "filter P", 9), (cl.F_T, "filter t", 1),
                           (cl.F_TMEAS, "filter t_meas", 1), (cl.F_REJECTS, "rejects", 1),
                           (cl.C_T, "ctrl t", 1), (cl.C_INT, "ctrl integral", 3),
                           (cl.C_HAS_MODEL, "ctrl has_model", 1), (cl.C_MODEL, "ctrl model", 4),
                           (cl.C_CMD, "ctrl cmd", 4), (cl.C_LIMITED, "ctrl limited", 1),
                           (cl.C_HAS_PREV, "ctrl has_prev", 1), (cl.C_AFB, "ctrl a_fb", 3),
                           (cl.O_ROTOR, "out rotor", 4), (cl.O_QSP, "out q_sp", 4),
                           (cl.O_THRUST, "out thrust", 1), (cl.O_TILT, "out tilt", 1)):
        for i in range(n):
            assert not names[start + i], f"slot {start + i} twice"
            names[start + i] = f"{name}[{i}]" if n > 1 else name
    assert all(names), "a buffer slot this test does not compare"
    return names


SLOTS = _slot_names()


# ---- the flights ---------------------------------------------------------------------------
def _modes(k: int) -> int:
    """Fixes, the odd lost one, a 100-ms drop-out predicted through, 160 ms of stale hold."""
    if 150 <= k < 175 or k % 9 == 4:
        return SENSE_PREDICT
    if 300 <= k < 340:
        return SENSE_HOLD
    return SENSE_FIX


def _step_and_sweep(t: float) -> np.ndarray:
    """A 1-m step at 0.2 s, then from 1 s a quartic sweep running away (acceleration to
    120 m/s^2): far beyond the tilt and thrust limits, so both vehicles saturate and
    tilt-limit (the crazyflie, with twice its weight in thrust, only on the sweep)."""
    ref = np.zeros((5, 3))
    ref[0] = (0.0, 0.0, 1.0)
    if t >= 0.2:
        ref[0] += (0.8, -0.5, 0.4)
    if t >= 1.0:
        s, d = t - 1.0, np.array([10.0, -6.0, 2.0])
        ref += np.outer([s**4, 4.0 * s**3, 12.0 * s**2, 24.0 * s, 24.0], d)
    return ref


def _hold_at(p: tuple[float, float, float]) -> Callable[[float], np.ndarray]:
    ref = np.zeros((5, 3))
    ref[0] = p
    return lambda t: ref.copy()


@dataclasses.dataclass(frozen=True)
class _Case:
    vehicle: str
    steps: int
    ref: Callable[[float], np.ndarray] = _step_and_sweep
    p0: tuple[float, float, float] = (0.0, 0.0, 1.0)
    v0: tuple[float, float, float] = (0.0, 0.0, 0.0)
    drag: bool = False
    mode: Callable[[int], int] = _modes
    dz: tuple[tuple[int, tuple[float, ...]], ...] = ()  # (step, offsets of the 6 normals)


_POS_STD = 0.01  # the relay scenario's (asserted in _rig)
_OUTLIERS = (*((k, (5.0 / _POS_STD, 0.0, 0.0, 0.0, 0.0, 0.0)) for k in range(200, 212)),
             (260, (math.nan,) * 6))
FLIGHT = {v: _Case(v, 500, drag=v == "px4_sih_quad") for v in ("crazyflie", "px4_sih_quad")}
OUTLIERS = _Case("crazyflie", 500, dz=_OUTLIERS)
GROUND = {
    "landing": _Case("crazyflie", 125, _hold_at((0.0, 0.0, -0.5)), p0=(0.0, 0.0, 0.05)),
    "crash": _Case("px4_sih_quad", 125, _hold_at((0.0, 0.0, 1.0)), p0=(0.0, 0.0, 0.2),
                   v0=(1.0, 0.0, -5.0)),
}


class _Normals:
    """A numpy Generator's standard normals, plus the case's offsets at its steps (6 per
    control step, on either path, drawn one step at a time (the objects) or in blocks of
    steps (``lockstep.NoiseStream``): counted by rows of 6, so a path drawing otherwise
    desyncs)."""

    def __init__(self, dz: tuple[tuple[int, tuple[float, ...]], ...]) -> None:
        self._rng = np.random.default_rng(NOISE_SEED)
        self._dz = dict(dz)
        self._k = 0

    def standard_normal(self, size: int | tuple[int, ...]) -> np.ndarray:
        z = self._rng.standard_normal(size)
        for row in z.reshape(-1, 6):  # views: the offsets land in z
            if self._k in self._dz:
                row += np.array(self._dz[self._k])
            self._k += 1
        return z


@dataclasses.dataclass
class _Rig:
    """What QuadrotorVehicle.__init__ builds for the scenario, fresh for each path."""

    quad: Quadrotor
    ctrl: FlatnessController
    filt: PositionFilter
    noise: SensorNoise
    state: QuadState


def _rig(vehicle: str, p0=(0.0, 0.0, 1.0), v0=(0.0, 0.0, 0.0), drag: bool = False) -> _Rig:
    scen = _scenario()
    params = load_vehicle(vehicle)
    wind = scenario_wind(scen, params.drag_n_per_mps, WIND_SEED)
    assert isinstance(wind, TurbulentWind)
    std_p = max(scen.sensors.position_std_m, 1e-4)
    std_v = max(scen.sensors.velocity_std_mps, 1e-4)
    assert std_p == _POS_STD
    state = dataclasses.replace(QuadState.hover_at(p0, params), v_mps=np.array(v0))
    filt = PositionFilter(1.0 / scen.control_hz, accel_noise=5.0, pos_sigma_m=std_p,
                          vel_sigma_mps=std_v)
    filt.reset(0.0, state.p_m, state.v_mps)
    return _Rig(Quadrotor(params, wind=wind, drag=drag, dt_s=1.0 / scen.physics_hz),
                FlatnessController(params, tilt_max_deg=TILT_MAX_DEG), filt,
                SensorNoise(std_p, std_v), state)


def _case_rig(case: _Case) -> _Rig:
    return _rig(case.vehicle, case.p0, case.v0, case.drag)


_STATUS = {"accepted": KF_ACCEPTED, "gated": KF_GATED, "reinitialised": KF_REINITIALISED}


def _status(report: UpdateReport | None) -> int:
    """The ``_kf_measure`` status an UpdateReport tells (-1: no fix, or a non-finite one)."""
    if report is None or report.reason.startswith("rejected: non-finite"):
        return -1
    status = _STATUS[report.reason.split(":")[0]]
    assert report.accepted == (status != KF_GATED)
    return status


class _ObjectVehicle:
    """The object path: QuadrotorVehicle.sense/act before ee2bd08
    (``git show ee2bd08~1:sim_bridge/lockstep.py``); ``mode`` is what its Telemetry said
    (fresh: a fix; stale: hold; else predict)."""

    def __init__(self, rig: _Rig, rng: _Normals) -> None:
        self.rig, self.rng, self.state = rig, rng, rig.state
        self.est = None
        self.level = False

    def sense(self, t: float, mode: int) -> int:
        p_meas, v_meas = self.rig.noise.measure(self.state, self.rng)
        report = None
        if mode == SENSE_FIX:
            (self.est, report), self.level = self.rig.filt.update(t, p_meas, v_meas), False
        elif mode == SENSE_HOLD:
            self.level = True  # self.est stays the estimate of the last fix
        else:
            self.est, self.level = self.rig.filt.predict(t), False
        return _status(report)

    def act(self, t: float, ref: np.ndarray) -> ControlOutput:
        s, est = self.state, self.est
        if self.level:
            ref = np.zeros((5, 3))
            ref[0] = est.p_m
            e = VehicleEstimate.of_simulator(est.p_m, np.zeros(3), s.q_wxyz, s.w_radps)
        else:
            e = VehicleEstimate.of_simulator(est.p_m, est.v_mps, s.q_wxyz, s.w_radps)
        out = self.rig.ctrl.update(t, ref, e)
        self.state = self.rig.quad.advance(s, RotorCommand(out.rotor_radps), t, DT_C)
        return out

    def image(self, out: ControlOutput) -> np.ndarray:
        """The objects' memory and the step's output, laid out as the kernels' buffer."""
        s, c = self.state, self.rig.ctrl.state
        x, P, t_x, t_meas, rejects = self.rig.filt.kernel_state()
        b = np.full(cl.BUFFER_SIZE, -7.0)
        b[cl.X:cl.X + 17] = [*s.p_m, *s.v_mps, *s.q_wxyz, *s.w_radps, *s.rotor_radps]
        b[cl.CRASHED], b[cl.ON_GROUND] = s.crashed, s.on_ground
        b[cl.F_X:cl.F_X + 9], b[cl.F_P:cl.F_P + 9] = x, P
        b[cl.F_T], b[cl.F_TMEAS], b[cl.F_REJECTS] = t_x, t_meas, rejects
        b[cl.C_T], b[cl.C_INT:cl.C_INT + 3] = c.t_s, c.int_e_p_ms
        b[cl.C_HAS_MODEL], b[cl.C_MODEL:cl.C_MODEL + 4] = True, c.rotor_model_radps
        b[cl.C_CMD:cl.C_CMD + 4], b[cl.C_LIMITED] = c.rotor_cmd_radps, c.limited
        b[cl.C_HAS_PREV], b[cl.C_AFB:cl.C_AFB + 3] = True, c.a_fb_mps2
        b[cl.O_ROTOR:cl.O_ROTOR + 4], b[cl.O_QSP:cl.O_QSP + 4] = out.rotor_radps, out.q_sp_wxyz
        b[cl.O_THRUST], b[cl.O_TILT] = out.thrust_n, out.tilt_deg
        return b


Flight = list[tuple[np.ndarray, int]]  # per control step: buffer (or image), status


def _fly_objects(case: _Case) -> tuple[Flight, list[ControlOutput]]:
    v = _ObjectVehicle(_case_rig(case), _Normals(case.dz))
    flight, outs = [], []
    for k in range(case.steps):
        t = k * DT_C
        status = v.sense(t, case.mode(k))
        outs.append(v.act(t, case.ref(t)))
        flight.append((v.image(outs[-1]), status))
    return flight, outs


def _buffer_rig(case: _Case) -> tuple[_Rig, np.ndarray, tuple[np.ndarray, ...]]:
    """The rig, a buffer as QuadrotorVehicle builds it, and the kernels' constants."""
    rig = _case_rig(case)
    s = rig.state
    b = new_buffer(np.concatenate([s.p_m, s.v_mps, s.q_wxyz, s.w_radps, s.rotor_radps]),
                   *rig.filt.kernel_state())
    cs, vc = (np.array(c) for c in rig.ctrl.kernel_consts)
    return rig, b, (np.array(rig.filt.kernel_consts(True)), cs, vc,
                    np.array(rig.quad.kernel_consts))


def _fly_buffer(case: _Case, sense=sense_kernel, act=act_kernel) -> Flight:
    rig, b, (kc, cs, vc, qc) = _buffer_rig(case)
    rng, no_ref = _Normals(case.dz), np.zeros((5, 3))
    flight = []
    for k in range(case.steps):
        t, mode = k * DT_C, case.mode(k)
        status = sense(b, rng.standard_normal(6), t, mode, kc, rig.noise.pos_sigma_m,
                       rig.noise.vel_sigma_mps)
        level = mode == SENSE_HOLD
        air = rig.quad.air_steps(t, tuple(b[0:3].tolist()), N_PHYS)
        assert act(b, no_ref if level else case.ref(t), t, level, air, N_PHYS, rig.quad.dt_s,
                   cs, vc, qc)
        flight.append((b.copy(), int(status)))
    return flight


def _assert_same(got: Flight, want: Flight) -> None:
    """Every step's buffer bit for bit, and its status."""
    assert len(got) == len(want)
    for k, ((b1, s1), (b2, s2)) in enumerate(zip(got, want, strict=True)):
        diff = np.flatnonzero(b1.view(np.uint64) != b2.view(np.uint64))
        assert not diff.size and s1 == s2, (
            f"step {k} (t={k * DT_C:.3f} s): status {s1} vs {s2}; "
            + ", ".join(f"{SLOTS[i]}: {b1[i].hex()} vs {b2[i].hex()}" for i in diff[:8]))


# ---- the tests -----------------------------------------------------------------------------
@pytest.mark.parametrize("vehicle", sorted(FLIGHT))
def test_the_kernels_fly_bit_for_bit_as_the_objects(vehicle: str) -> None:
    case = FLIGHT[vehicle]
    want, outs = _fly_objects(case)
    _assert_same(_fly_buffer(case), want)
    # The flight went where the claim is hard: limits hit, every mode, wind, no crash.
    assert any(o.saturated for o in outs) and any(o.tilt_limited for o in outs)
    assert {case.mode(k) for k in range(case.steps)} == {SENSE_FIX, SENSE_PREDICT, SENSE_HOLD}
    assert np.ptp(_case_rig(case).quad.air_steps(0.0, (0.0, 0.0, 1.0), 500), axis=0).min() > 0
    assert not want[-1][0][cl.CRASHED] and not any(b[cl.ON_GROUND] for b, _ in want)


def test_outliers_gate_and_reinitialise_alike() -> None:
    want, _ = _fly_objects(OUTLIERS)
    _assert_same(_fly_buffer(OUTLIERS), want)
    statuses = [s for _, s in want]
    assert {KF_ACCEPTED, KF_GATED, KF_REINITIALISED} <= set(statuses)
    assert max(b[cl.F_REJECTS] for b, _ in want) == MAX_REJECTS - 1
    # The non-finite fix is predicted through: the filter moves on, the last fix stays.
    b259, b260 = want[259][0], want[260][0]
    assert statuses[260] == -1 and b260[cl.F_T] == 260 * DT_C
    assert b260[cl.F_TMEAS] == b259[cl.F_TMEAS] < b260[cl.F_T]


@pytest.mark.parametrize("kind", sorted(GROUND))
def test_touchdown_and_crash_alike(kind: str) -> None:
    case = GROUND[kind]
    want, _ = _fly_objects(case)
    _assert_same(_fly_buffer(case), want)
    last = want[-1][0]
    assert last[cl.ON_GROUND] and bool(last[cl.CRASHED]) == (kind == "crash")


def test_compiled_and_interpreted_kernels_give_identical_buffers() -> None:
    assert jit.COMPILED and sense_kernel.py_func is not sense_kernel
    for case in (OUTLIERS, GROUND["crash"]):
        _assert_same(_fly_buffer(case, sense_kernel.py_func, act_kernel.py_func),
                     _fly_buffer(case))


class _Traj:
    """A trajectory of one reference function (what QuadrotorVehicle asks of one)."""

    t0 = 0.0

    def __init__(self, ref: Callable[[float], np.ndarray]) -> None:
        self.ref = ref

    def eval(self, t: float, order: int = 0) -> np.ndarray:
        return self.ref(t)[order].copy()

    def flat_outputs(self, t: float) -> np.ndarray:
        return self.ref(t)


class _Fixes:
    """A Telemetry whose fixes arrive, stop and go stale by the case's schedule."""

    def __init__(self, mode: Callable[[int], int]) -> None:
        self.mode = mode

    def fresh(self, t: float, *_: object) -> bool:
        return self.mode(round(t / DT_C)) == SENSE_FIX

    def stale(self, t: float) -> bool:
        return self.mode(round(t / DT_C)) == SENSE_HOLD


def _hexes(*values) -> list[str]:
    return [float(v).hex() for v in np.concatenate([np.ravel(v) for v in values])]


def test_quadrotor_vehicle_flies_as_the_objects() -> None:
    case = dataclasses.replace(OUTLIERS, steps=400)
    traj = _Traj(case.ref)
    veh = QuadrotorVehicle(case.vehicle, traj, _scenario(), TILT_MAX_DEG, _Normals(case.dz),
                           WIND_SEED)
    obj, fixes = _ObjectVehicle(_case_rig(case), _Normals(case.dz)), _Fixes(case.mode)
    for k in range(case.steps):
        t = k * DT_C
        truth = veh.sense(t, traj, fix=fixes)
        obj.sense(t, case.mode(k))
        s = obj.state
        assert _hexes(truth.p, truth.v, truth.p_est, truth.v_est, truth.extra["q"]) == _hexes(
            s.p_m, s.v_mps, obj.est.p_m, obj.est.v_mps, s.q_wxyz), f"sense, step {k}"
        got = veh.act(t, traj, DT_C)
        out = obj.act(t, traj.flat_outputs(t))
        assert _hexes(got["rotor_radps"], got["q_sp"], got["thrust_n"], got["thrust_norm"],
                      got["tilt_deg"]) == _hexes(out.rotor_radps, out.q_sp_wxyz, out.thrust_n,
                                                 out.thrust_norm, out.tilt_deg), f"act, step {k}"


@pytest.mark.parametrize("kernel", [act_kernel, act_kernel.py_func], ids=["compiled", "py"])
@pytest.mark.parametrize("bad", [("t", math.nan), ("t", math.inf), ((0, 0), math.nan),
                                 ((2, 1), -math.inf), ((4, 2), math.inf)])
def test_a_non_finite_reference_or_time_is_refused_untouched(kernel, bad) -> None:
    rig, b, (kc, cs, vc, qc) = _buffer_rig(FLIGHT["crazyflie"])
    assert act_kernel(b, _step_and_sweep(0.0), 0.0, False, np.zeros((0, 3)), N_PHYS,
                      rig.quad.dt_s, cs, vc, qc)  # a buffer that has flown a step
    where, value = bad
    t, ref = DT_C, _step_and_sweep(DT_C)
    if where == "t":
        t = value
    else:
        ref[where] = value
    before = b.copy()
    for level in (False, True):
        assert not kernel(b, ref, t, level, np.zeros((N_PHYS, 3)), N_PHYS, rig.quad.dt_s,
                          cs, vc, qc)
        assert b.tobytes() == before.tobytes()


@pytest.mark.parametrize("bad", ["t", "ref"])
def test_quadrotor_vehicle_act_names_a_non_finite_input(bad: str) -> None:
    def ref(t: float) -> np.ndarray:
        r = _step_and_sweep(t)
        r[1, 2] = math.nan if bad == "ref" and t > 0.0 else r[1, 2]
        return r

    traj = _Traj(ref)
    veh = QuadrotorVehicle("crazyflie", traj, _scenario(), TILT_MAX_DEG,
                           np.random.default_rng(NOISE_SEED), WIND_SEED)
    veh.sense(0.0, traj)
    veh.act(0.0, traj, DT_C)
    veh.sense(DT_C, traj)
    before = veh._buf.copy()
    with pytest.raises(ValueError, match="must be finite"):
        veh.act(math.nan if bad == "t" else DT_C, traj, DT_C)
    assert veh._buf.tobytes() == before.tobytes()


@pytest.mark.parametrize("compiled", [True, False], ids=["compiled", "py"])
@pytest.mark.parametrize("t_bad", [math.nan, -math.inf, 0.5 * DT_C])
def test_a_time_the_objects_refuse_is_refused_untouched(compiled: bool, t_bad: float) -> None:
    """Where PositionFilter and FlatnessController raise (a time that is not finite, or
    before the last one), the kernels refuse and touch nothing, and the vehicle raises."""
    sense = sense_kernel if compiled else sense_kernel.py_func
    act = act_kernel if compiled else act_kernel.py_func
    rig, b, (kc, cs, vc, qc) = _buffer_rig(FLIGHT["crazyflie"])
    for t in (0.0, DT_C):  # two steps flown: estimate and controller at DT_C
        sense(b, np.zeros(6), t, SENSE_FIX, kc, rig.noise.pos_sigma_m, rig.noise.vel_sigma_mps)
        assert act(b, _step_and_sweep(t), t, False, np.zeros((0, 3)), N_PHYS, rig.quad.dt_s,
                   cs, vc, qc)
    before = b.tobytes()
    for mode in (SENSE_FIX, SENSE_PREDICT, SENSE_HOLD):
        assert sense(b, np.zeros(6), t_bad, mode, kc, rig.noise.pos_sigma_m,
                     rig.noise.vel_sigma_mps) == cl.SENSE_REFUSED
    assert not act(b, _step_and_sweep(DT_C), t_bad, False, np.zeros((0, 3)), N_PHYS,
                   rig.quad.dt_s, cs, vc, qc)
    assert b.tobytes() == before
    traj = _Traj(_step_and_sweep)
    veh = QuadrotorVehicle("crazyflie", traj, _scenario(), TILT_MAX_DEG,
                           np.random.default_rng(NOISE_SEED), WIND_SEED)
    veh.sense(DT_C, traj)
    with pytest.raises(ValueError, match="not before the estimate"):
        veh.sense(t_bad, traj)
