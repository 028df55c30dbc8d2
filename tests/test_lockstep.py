"""Lockstep simulator: determinism by seed, run folder, containment from the logs, baselines."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from onboard.config.scenarios import apply_overrides, load_scenario
from onboard.logs.flightlog import read_agent_log
from onboard.units.prediction import Ellipsoid
from sim_bridge.lockstep import run

SUMMARY_KEYS = {"scenario", "seed", "duration_s", "s_min_m", "s_max_m", "min_separation_m",
                "max_separation_m", "violations_min", "violations_max", "messages", "events",
                "max_tracking_error_m", "wall_s", "baseline", "vehicle_model"}
# Containment from the logs: the sets are logged as float64 JSON; 1e-6 m covers the round
# trip of the quadratic form at these magnitudes (metres, Q entries up to ~1e2 m^2).
LOG_CONTAIN_TOL_M = 1e-6


def _short(name="relay", **over):
    return apply_overrides(load_scenario(name), {"duration_s": 12.0, **over})


def test_same_seed_same_run_and_other_seed_other_channel():
    scen = _short("study_loss")
    a = run(scen, 5, vehicle_model="kinematic")
    b = run(scen, 5, vehicle_model="kinematic")
    c = run(scen, 6, vehicle_model="kinematic")
    strip = lambda s: {k: v for k, v in s.items() if k != "wall_s"}  # noqa: E731
    assert strip(a) == strip(b)
    assert strip(a) != strip(c)
    assert SUMMARY_KEYS <= set(a)


@pytest.mark.slow
def test_full_physics_run_folder_and_containment_from_logs(tmp_path):
    """One quadrotor run (physics at 1 kHz): summary and MCAP files, and the stand-on's true
    position inside every logged P_S(t) of the give-way (checkable from the logs alone)."""
    out = tmp_path / "run"
    s = run(_short(duration_s=10.0), 2, out)
    assert s["violations_min"] == 0
    assert s["vehicle_model"] == "quadrotor"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["min_separation_m"] == pytest.approx(s["min_separation_m"])
    so, gw = read_agent_log(out / "stand_on.mcap"), read_agent_log(out / "give_way.mcap")
    assert so.lost.complete and gw.lost.complete
    p_true = {round(r["t"], 6): np.asarray(r["p"]) for r in so.records("/state")}
    preds = gw.records("/prediction")
    assert len(preds) == len(p_true)
    for rec in preds:
        x = p_true[round(rec["t"], 6)]
        for e in rec["ellipsoids"]:
            assert Ellipsoid.from_dict(e).contains(x, LOG_CONTAIN_TOL_M), rec["t"]
    kinds = {r["kind"] for r in gw.records("/radio")}
    assert {"request", "stand_on_data"} <= kinds
    assert gw.records("/events") and gw.records("/trajectory")
    # The measured tracking error stays inside the bound the prediction assumed.
    from onboard.control.controller import TRACKING_ERROR_BOUND_M
    assert s["max_tracking_error_m"] <= TRACKING_ERROR_BOUND_M


def test_full_physics_flies_from_t0_when_the_preflight_moved_the_give_way_plan_later():
    """A lossy pre-flight measures a clock offset of some microseconds and moves the
    give-way's plan onto its own clock by it. The quadrotor's filter is on mission time:
    it used to start at the moved plan's t0 (10 us) and the first step at t = 0 raised
    "before the current estimate time" (relay, loss 0.3, seed 3: any campaign with loss)."""
    scen = apply_overrides(load_scenario("relay"), {"channel.loss": 0.3, "duration_s": 2.0})
    s = run(scen, 3)
    assert s["preflight"]["ready"] and s["preflight"]["clock_offset_s"] != 0.0
    assert s["duration_s"] == 2.0 and s["violations_min"] == 0


def test_event_based_far_fewer_messages_than_periodic_at_equal_safety():
    scen = _short(duration_s=20.0, control_hz=50)
    ev = run(scen, 1, vehicle_model="kinematic")
    per = run(scen, 1, vehicle_model="kinematic", baseline="periodic")
    assert ev["violations_min"] == per["violations_min"] == 0
    assert ev["violations_max"] == per["violations_max"] == 0
    assert ev["messages_total"] <= 0.15 * per["messages_total"]


def test_ideal_baseline_keeps_the_band_without_messages():
    s = run(_short(duration_s=20.0, control_hz=50), 1, vehicle_model="kinematic",
            baseline="ideal")
    assert s["violations_min"] == 0 and s["violations_max"] == 0
    assert s["messages_total"] <= 4  # the stand-on's pushes of its two changes at most


def test_infeasible_study_keeps_s_min_and_breaches_s_max():
    s = run(load_scenario("study_infeasible"), 1, vehicle_model="kinematic")
    assert s["violations_min"] == 0
    assert s["violations_max"] > 0  # the blackout makes s_max impossible (docs/scenarios.md)


def test_bad_arguments_rejected():
    with pytest.raises(ValueError, match="vehicle_model"):
        run(_short(), 1, vehicle_model="bicycle")
    with pytest.raises(ValueError, match="baseline"):
        run(_short(), 1, baseline="telepathy")


def test_cli_prints_summary_and_writes_folder(tmp_path):
    out = tmp_path / "cli"
    proc = subprocess.run(
        [sys.executable, "-m", "offboard.cli", "sim", "acceptance", "--out", str(out), "--seed",
         "3", "--vehicle-model", "kinematic"], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    # The summary as JSON, then the verdict of `giveway accept` on the folder written.
    printed, end = json.JSONDecoder().raw_decode(proc.stdout)
    assert printed["seed"] == 3 and printed["violations_min"] == 0
    assert proc.stdout[end:].strip().splitlines()[-1] == "verdict: PASS", proc.stdout
    assert (out / "summary.json").is_file() and (out / "give_way.mcap").is_file()


def test_formation_keeps_phase_and_height_difference():
    """(1.3): phase difference in 180 +- gamma at every step; (1.7): height difference
    z_h - z_l (within both tracking bounds) whenever neither agent changes height."""
    s = run(apply_overrides(load_scenario("formation"), {"duration_s": 45.0}), 2,
            vehicle_model="kinematic")
    assert s["violations_phase"] == 0
    assert 180.0 - s["gamma_deg"] <= s["min_phase_diff_deg"] <= s["max_phase_diff_deg"] \
        <= 180.0 + s["gamma_deg"]
    assert s["level_steps"] > 0.5 * s["steps"]
    assert s["violations_height"] == 0
    # The stand-on changed speed and height; the give-way adapted with few messages.
    assert s["events"]["desired_change"] == 2
    assert s["messages_total"] < 0.2 * 3 * s["duration_s"] * 10


@pytest.mark.parametrize("model", ["quadrotor", "kinematic"])
def test_wind_and_gusts_act_on_both_vehicle_models(model):
    """Steady wind and gusts (wind.gust_std_mps) reach the vehicle: the tracking error grows
    with them, and the same seed gives the same gusts."""
    calm = run(_short(duration_s=6.0), 1, vehicle_model=model)
    steady = run(_short(duration_s=6.0, **{"wind.mean_mps.0": 1.0}), 1, vehicle_model=model)
    gusty = _short(duration_s=6.0, **{"wind.mean_mps.0": 1.0, "wind.gust_std_mps": 1.5})
    g1, g2 = (run(gusty, 1, vehicle_model=model) for _ in range(2))
    err = [s["max_tracking_error_m"] for s in (calm, steady, g1)]
    assert err[0] < err[1] < err[2], err
    assert g1["max_tracking_error_m"] == g2["max_tracking_error_m"]


def test_kinematic_wind_is_the_closed_loops_response():
    """Under a steady wind the controller's integrator holds ``int(e) = a / ki`` and the error
    returns to zero; a_w = k w / m with the vehicle file's drag and mass."""
    from onboard.config.vehicles import load_vehicle
    from onboard.control.controller import ControllerGains
    from sim_bridge.lockstep import _WindResponse
    from sim_bridge.physics.wind import ConstantWind

    params = load_vehicle("crazyflie")
    wind = ConstantWind(np.array([2.0, -1.0, 0.5]), float(np.mean(params.drag_n_per_mps)))
    resp = _WindResponse(wind, params.mass_kg, 1.0 / 250.0)
    peak = 0.0
    for k in range(250 * 40):
        resp.advance(k / 250.0, 1.0 / 250.0)
        peak = max(peak, float(np.abs(resp.error()[0]).max()))
    a = wind.drag_n_per_mps * wind.velocity_mps / params.mass_kg
    g = ControllerGains()
    np.testing.assert_allclose(resp._x[:, 0], a / [g.ki_xy, g.ki_xy, g.ki_z], rtol=1e-6)
    assert np.abs(resp.error()[0]).max() < 1e-6 < peak
