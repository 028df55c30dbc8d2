"""Vehicle calibration recovers the parameters of a simulated flight
(sim_bridge.physics.quadrotor)."""

from __future__ import annotations

import argparse
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from calibration import vehicle as cal
from onboard.config.vehicles import DEFAULT_VEHICLE, load_vehicle
from onboard.control.frames import enu_to_ned, quat_enu_flu_to_ned_frd
from onboard.logs.flightlog import RunLogger, read_agent_log
from sim_bridge.physics.quadrotor import AttitudeCommand, Quadrotor, QuadState

CONTROL_DT_S = 0.004  # 250 Hz logging, the lockstep control rate
FLIGHT_S = 20.0
# Tolerances: the fit's model omits the rotors' differential-thrust transients of the
# simulator's rate loop (body-z residual ~0.05 m/s^2). On this excitation, seeds 0-4, the
# observed relative errors were at most: hover thrust and k_eta 0.09 %, tau_m 1.6 %, drag
# x/y 0.002 %, drag z 1.2 %. The bounds are about 5x those.
HOVER_REL_TOL = 5e-3
TAU_REL_TOL = 0.08
DRAG_XY_REL_TOL = 1e-4
DRAG_Z_REL_TOL = 0.06


def _fly(params, seed: int):
    """20 s of random tilts, thrust steps and altitude swings; yields logged samples."""
    quad = Quadrotor(params, drag=True)
    rng = np.random.default_rng(seed)
    state = QuadState.hover_at([0.0, 0.0, 10.0], params)
    tilt, du = np.zeros(2), 0.0
    for k in range(round(FLIGHT_S / CONTROL_DT_S)):
        t = k * CONTROL_DT_S
        if k % 100 == 0:  # a new excitation every 0.4 s
            tilt, du = rng.uniform(-0.25, 0.25, 2), rng.uniform(-0.15, 0.15)
        roll, pitch = tilt
        cr, sr, cp, sp = (math.cos(roll / 2), math.sin(roll / 2), math.cos(pitch / 2),
                          math.sin(pitch / 2))
        q_sp = np.array([cr * cp, sr * cp, cr * sp, -sr * sp])  # roll, then pitch, zero yaw
        z_ref = 10.0 + 3.0 * math.sin(2 * math.pi * t / 5.0)  # vertical speed excites c_z
        hover = params.hover_thrust_norm
        u = hover / (math.cos(roll) * math.cos(pitch)) * (
            1 + 0.5 * (z_ref - state.p_m[2]) - 0.5 * state.v_mps[2]) + du * hover
        u = min(max(u, 0.05), 0.95)
        yield t, state, q_sp, u
        state = quad.advance(state, AttitudeCommand(q_sp, u), t, CONTROL_DT_S)


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory):
    params = load_vehicle("crazyflie")
    run_dir = tmp_path_factory.mktemp("cal")
    samples = []
    with RunLogger(run_dir, "vehicle") as log:
        for t, s, q_sp, u in _fly(params, seed=0):
            log.state(t, s.p_m, s.v_mps, s.p_m, s.v_mps, q=s.q_wxyz)
            log.setpoint(t, thrust_norm=u, q_sp=q_sp)
            samples.append((t, s.v_mps, s.q_wxyz, u))
    return params, run_dir, samples


def _check(fit: cal.VehicleFit, params) -> None:
    assert fit.hover_thrust_norm == pytest.approx(params.hover_thrust_norm, rel=HOVER_REL_TOL)
    assert fit.k_eta(params.mass_kg, params.rotor_max_radps) == pytest.approx(
        params.k_eta, rel=HOVER_REL_TOL)
    assert fit.tau_m_s == pytest.approx(params.tau_m_s, rel=TAU_REL_TOL)
    drag = fit.drag_n_per_mps(params.mass_kg)
    assert drag[:2] == pytest.approx(params.drag_n_per_mps[:2], rel=DRAG_XY_REL_TOL)
    assert drag[2] == pytest.approx(params.drag_n_per_mps[2], rel=DRAG_Z_REL_TOL)


def test_recovers_known_parameters_from_our_log(flight) -> None:
    params, run_dir, _ = flight
    data = cal.flight_data_from_log(read_agent_log(run_dir / "vehicle.mcap"))
    _check(cal.fit_vehicle([data]), params)


def test_recovers_known_parameters_from_a_ulog(flight, tmp_path: Path) -> None:
    """The same flight as PX4 would log it (NED/FRD, microseconds, float32)."""
    from test_analysis import _ulog_bytes

    params, _, samples = flight
    ts = np.array([s[0] for s in samples]) + 12.0  # boot time differs from the run's
    v_ned = enu_to_ned(np.array([s[1] for s in samples]))
    q_ned = np.array([quat_enu_flu_to_ned_frd(s[2]) for s in samples])
    u = np.array([s[3] for s in samples])
    stamp = np.round(ts * 1e6)
    path = tmp_path / "flight.ulg"
    path.write_bytes(_ulog_bytes({
        "vehicle_local_position": {"timestamp": stamp, "vx": v_ned[:, 0], "vy": v_ned[:, 1],
                                   "vz": v_ned[:, 2]},
        "vehicle_attitude": {"timestamp": stamp, **{f"q[{i}]": q_ned[:, i] for i in range(4)}},
        "vehicle_attitude_setpoint": {"timestamp": stamp, "thrust_body[2]": -u},
    }))
    _check(cal.fit_vehicle(cal.load_flight_data(path)), params)


EXAMPLE_RUN = Path(__file__).resolve().parents[1] / "flight_logs" / "examples" / "relay_6s"


@pytest.mark.skipif(not EXAMPLE_RUN.is_dir(), reason="example run not in this checkout")
def test_recovers_the_lockstep_vehicle_from_its_rotor_commands() -> None:
    """The shipped lockstep run flies the default vehicle by rotor-speed commands
    (RotorCommand)."""
    params = load_vehicle(DEFAULT_VEHICLE)
    fit = cal.fit_vehicle(cal.load_flight_data(EXAMPLE_RUN, "give_way", params.rotor_max_radps))
    assert fit.hover_thrust_norm == pytest.approx(params.hover_thrust_norm, rel=HOVER_REL_TOL)
    assert fit.tau_m_s == pytest.approx(params.tau_m_s, rel=TAU_REL_TOL)
    lo, hi = fit.tau_m_interval_s
    assert lo < fit.tau_m_s < hi and hi / lo < 1.5


def test_cli_writes_a_loadable_vehicle_file(flight, tmp_path: Path) -> None:
    params, run_dir, _ = flight
    parser = argparse.ArgumentParser()
    cal.add_cli(parser.add_subparsers())
    out = tmp_path / "cf.toml"
    args = parser.parse_args(["vehicle", str(run_dir), "--base", "crazyflie", "--out", str(out)])
    assert args.func(args) == 0
    got = load_vehicle(out)
    assert got.k_eta == pytest.approx(params.k_eta, rel=HOVER_REL_TOL)
    assert got.mass_kg == params.mass_kg and np.array_equal(got.inertia_kgm2, params.inertia_kgm2)
    assert "calibrated" in tomllib.loads(out.read_text())["vehicle"]["source"]


def test_unusable_logs_are_rejected_by_name(tmp_path: Path, capsys) -> None:
    with RunLogger(tmp_path, "a") as log:
        for k in range(200):
            log.state(k * CONTROL_DT_S, [0, 0, 1], [0, 0, 0], [0, 0, 1], [0, 0, 0],
                      q=[1.0, 0, 0, 0])
            log.setpoint(k * CONTROL_DT_S, thrust_norm=0.5)
    data = cal.load_flight_data(tmp_path)
    with pytest.raises(ValueError, match="never changes"):
        cal.fit_vehicle(data)
    with pytest.raises(ValueError, match="at least"):
        cal.fit_vehicle([cal.FlightData(data[0].t_s[:10], data[0].v_mps[:10],
                                        data[0].q_wxyz[:10], data[0].thrust_norm[:10])])
    with RunLogger(tmp_path / "b", "b") as log:
        log.state(0.0, [0, 0, 1], [0, 0, 0], [0, 0, 1], [0, 0, 0])
    parser = argparse.ArgumentParser()
    cal.add_cli(parser.add_subparsers())
    args = parser.parse_args(["vehicle", str(tmp_path / "b")])
    assert args.func(args) == 2
    err = capsys.readouterr().err
    assert "field 'q' absent" in err  # /state without attitude: named, no traceback
