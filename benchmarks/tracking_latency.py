"""Tracking error of the bench's control path, deterministic, with a late onboard loop.

Run: ``.venv/bin/python benchmarks/tracking_latency.py [RUN_DIR] [--agent give_way]
[--vehicle px4_sih_quad crazyflie] [--seeds 3] [--untuned] [--age-unknown]``.

Flies the trajectories an agent logged (``/trajectory`` of a lockstep or bench run folder;
default: a fresh lockstep run of ``scenarios/acceptance.toml``) the way the bench flies them:
the onboard loop at 100 Hz sends attitude + thrust setpoints to the sim_bridge vehicle's
PX4-like attitude loop (``sim_bridge.physics.quadrotor``, 1 kHz), position fixes arrive at
30 Hz (PX4's LOCAL_POSITION_NED rate on the onboard link) with the scenario's noise. The
loop can be late: a stall holds the last setpoint for ``stall`` seconds, as a descheduled
onboard process on a loaded host does (docs/bench.md quotes jitter p99 of 19-41 ms at load
12), and telemetry can be old when the loop reads it (a late vehicle process, a late loop).
The onboard side is the flight code's FlightTracker. Prints the largest tracking error per
vehicle and case; no wall clock is read, the same seed gives the same figures.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from onboard.autopilot.translate import Attitude, LocalPosition
from onboard.config.vehicles import load_vehicle
from onboard.control.controller import ControllerGains, FlatnessController
from onboard.logs.flightlog import read_run
from onboard.runtime.loop import FlightTracker
from onboard.trajectories.bezier import BezierCurve
from onboard.trajectories.trajectory import Trajectory
from sim_bridge.physics.quadrotor import AttitudeCommand, Quadrotor, QuadState, SensorNoise

PHYSICS_DT = 1e-3
FIX_HZ = 30.0
NOISE = SensorNoise(pos_sigma_m=0.01, vel_sigma_mps=0.02)  # the shipped scenarios' [sensors]

#: (name, probability per tick that the loop stalls, stall length [s], largest telemetry
#: age [s]).
#: The last row is what a bench run at load 16 logged (docs/vehicle.md): ticks 15-30 ms
#: apart instead of 10, and telemetry that is one vehicle turn plus a UDP hop old.
STALLS = (("on time", 0.0, 0.0, 0.0), ("20 ms stalls, 5 %", 0.05, 0.02, 0.0),
          ("100 ms stalls, 1 %", 0.01, 0.1, 0.0), ("telemetry 0-30 ms old", 0.0, 0.0, 0.03),
          ("telemetry 0-90 ms old", 0.0, 0.0, 0.09),
          ("50 % stalls, 0-60 ms old", 0.5, 0.015, 0.06))


def logged_references(run_dir: Path, agent: str) -> list[tuple[float, Trajectory]]:
    """``(t_in_force, Trajectory)`` for each ``/trajectory`` record of the agent's log."""
    recs = read_run(run_dir).agents[agent].records("/trajectory")
    return [(float(r["t"]), Trajectory([BezierCurve(np.asarray(s["points"], float)[:, :3],
                                                    s["t0"], s["t1"]) for s in r["segments"]]))
            for r in recs]


def _in_force(refs: list[tuple[float, Trajectory]], t: float) -> Trajectory:
    cur = refs[0][1]
    for t0, traj in refs:
        if t0 <= t:
            cur = traj
    return cur


def fly(vehicle: str, refs: list[tuple[float, Trajectory]], t_end_s: float, seed: int,
        stall_p: float, stall_s: float, age_s: float = 0.0, loop_hz: float = 100.0,
        tuned: bool = True, age_known: bool = True) -> dict:
    """Largest and RMS tracking error [m] after 1 s, and how often the output saturated.

    The onboard side is the flight code's own :class:`onboard.runtime.loop.FlightTracker`
    (filter, controller, the fix-age correction). Telemetry is ``age_s`` old when the loop
    reads it; with ``age_known`` False its autopilot timestamp says it is fresh (what the
    tracker saw before it read the timestamps), so the age goes uncorrected.
    """
    params = load_vehicle(vehicle)
    dt = 1.0 / loop_hz
    tracker = FlightTracker(params, dt, 30.0, NOISE.pos_sigma_m, NOISE.vel_sigma_mps)
    if not tuned:
        tracker.controller = FlatnessController(params, ControllerGains(control_period_s=dt),
                                                tilt_max_deg=30.0)
    quad = Quadrotor(params, dt_s=PHYSICS_DT)
    rng = np.random.default_rng(seed)
    x = QuadState.hover_at(refs[0][1].eval(0.0), params)
    steps_per_tick = int(round(dt / PHYSICS_DT))
    steps_per_fix = int(round(1.0 / FIX_HZ / PHYSICS_DT))
    n_steps = int(round(t_end_s / PHYSICS_DT))
    cmd = AttitudeCommand(x.q_wxyz, params.hover_thrust_norm)
    busy_until, errs, sat = 0.0, [], 0
    n_lag = int(round(age_s / PHYSICS_DT))
    past: list[QuadState] = [x] * (n_lag + 1)  # past[-1 - j] is the state j steps ago
    pos = att = None
    for k in range(n_steps):
        t = k * PHYSICS_DT
        if k % steps_per_fix == 0:
            j = int(rng.integers(0, n_lag + 1))
            seen = past[-1 - j]
            p_meas, v_meas = NOISE.measure(seen, rng)
            pos = LocalPosition(t, t - j * PHYSICS_DT if age_known else t, p_meas, v_meas)
            att = Attitude(t, pos.time_boot_s, seen.q_wxyz, seen.w_radps)
        if k % steps_per_tick == 0 and t >= busy_until:
            if stall_p and rng.random() < stall_p:
                busy_until = t + stall_s  # this tick and the ones it overruns send nothing
            else:
                tracker.observe(pos, att)
                out = tracker.control(t, _in_force(refs, t).flat_outputs(t), tracker.estimate(t))
                cmd = AttitudeCommand(out.q_sp_wxyz, out.thrust_norm, out.body_rates_ff_radps)
                sat += out.saturated
            if t >= 1.0:
                errs.append(float(np.linalg.norm(x.p_m - _in_force(refs, t).eval(t))))
        x = quad.step(x, cmd, t)
        past = past[1:] + [x]
    e = np.asarray(errs)
    return {"max_m": float(e.max()), "rms_m": float(np.sqrt(np.mean(e ** 2))), "saturated": sat,
            "crashed": bool(x.crashed)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", nargs="?", type=Path, default=None)
    ap.add_argument("--agent", default="give_way")
    ap.add_argument("--vehicle", nargs="+", default=["px4_sih_quad", "crazyflie"])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--untuned", action="store_true",
                    help="also fly the vehicle-independent default gains")
    ap.add_argument("--age-unknown", action="store_true",
                    help="also fly with the telemetry age uncorrected (timestamps say fresh)")
    args = ap.parse_args(argv)
    run_dir = args.run_dir
    if run_dir is None:
        from sim_bridge.lockstep import run

        run_dir = Path(tempfile.mkdtemp(prefix="tracking_latency_")) / "run"
        run("acceptance", out_dir=run_dir, vehicle_model="quadrotor")
    refs = logged_references(run_dir, args.agent)
    t_end = max(seg.t1 for _, tr in refs for seg in tr.segments)
    print(f"{run_dir} {args.agent}: {len(refs)} trajectories, {t_end:.1f} s, loop 100 Hz, "
          f"fixes {FIX_HZ:g} Hz, attitude setpoints; max / RMS error [m] over {args.seeds} seeds")
    for vehicle in args.vehicle:
        cases = [(True, True)] + [(False, True)] * args.untuned + [(True, False)] * args.age_unknown
        for tuned, known in cases:
            for name, p, s, age in STALLS:
                res = [fly(vehicle, refs, t_end, seed, p, s, age, tuned=tuned, age_known=known)
                       for seed in range(args.seeds)]
                label = (f"{vehicle}{'' if tuned else ' (default gains)'}"
                         f"{'' if known else ' (age uncorrected)'}")
                print(f"{label:34s} {name:20s} max {max(r['max_m'] for r in res):.3f}  "
                      f"RMS {np.mean([r['rms_m'] for r in res]):.3f}  saturated steps "
                      f"{sum(r['saturated'] for r in res)}"
                      + ("  CRASHED" if any(r["crashed"] for r in res) else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
