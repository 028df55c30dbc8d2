"""Speed of the software quadrotor, the flatness controller and the position filter.

Run: ``.venv/bin/python benchmarks/bench_quadrotor.py [--seconds 10] [--repeats 3]``.

Prints a table:

* real-time factor (simulated seconds per wall second) of one vehicle with physics at
  1 kHz, controller and filter at 250 Hz and noisy position fixes, flying a 3-D Bézier loop
  (target >= 50x), and of the physics alone;
* median and p99 of one controller step and one filter update in microseconds (targets
  < 50 us and < 30 us), and of ``Trajectory.flat_outputs`` for reference.

Real-time factors use process CPU time, best of ``--repeats`` runs: the machine is shared,
and under a load above the core count wall time measures the other jobs as much as this
one (the load average is printed with the table; wall-time factors are printed too).
Per-step figures are wall-clock medians and 99th percentiles of single calls.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from onboard.config.vehicles import load_vehicle
from onboard.control.controller import FlatnessController, VehicleEstimate
from onboard.control.estimation import PositionFilter
from sim_bridge.physics.quadrotor import Quadrotor, QuadState, RotorCommand, SensorNoise

CONTROL_DT = 0.004
NOISE = SensorNoise(pos_sigma_m=0.01, vel_sigma_mps=0.05)


def _loop_trajectory():
    """The closed-loop test's 3-D loop at 1 m/s (10.2 s long, then it holds the end)."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from test_closed_loop import loop_3d

    return loop_3d(1.0, size_m=0.5)


def closed_loop_rtf(vehicle: str, seconds: float) -> tuple[float, float]:
    """Real-time factors (CPU time, wall time) of the full loop on the 3-D loop reference."""
    params = load_vehicle(vehicle)
    quad = Quadrotor(params)
    ctrl = FlatnessController(params)
    filt = PositionFilter(CONTROL_DT, 3.0, NOISE.pos_sigma_m)
    traj = _loop_trajectory()
    rng = np.random.default_rng(0)
    x = QuadState.hover_at(traj.eval(traj.t0), params)
    filt.reset(0.0, x.p_m)
    n = int(round(seconds / CONTROL_DT))
    t0, c0 = time.perf_counter(), time.process_time()
    for k in range(n):
        t = k * CONTROL_DT
        p_meas, _ = NOISE.measure(x, rng)
        est, _ = filt.update(t, p_meas)
        out = ctrl.update(t, traj.flat_outputs(t),
                          VehicleEstimate(est.p_m, est.v_mps, x.q_wxyz, x.w_radps))
        x = quad.advance(x, RotorCommand(out.rotor_radps), t, CONTROL_DT)
    return seconds / (time.process_time() - c0), seconds / (time.perf_counter() - t0)


def physics_rtf(vehicle: str, seconds: float) -> tuple[float, float]:
    """Real-time factors (CPU time, wall time) of the physics alone, hovering."""
    params = load_vehicle(vehicle)
    quad = Quadrotor(params)
    x = QuadState.hover_at([0.0, 0.0, 50.0], params)
    # Hover (an equilibrium): the vehicle must stay airborne, or a crash would end the run.
    cmd = RotorCommand(x.rotor_radps)
    t0, c0 = time.perf_counter(), time.process_time()
    out = quad.advance(x, cmd, 0.0, seconds)
    cpu, wall = time.process_time() - c0, time.perf_counter() - t0
    assert not out.crashed and not out.on_ground
    return seconds / cpu, seconds / wall


def _percentiles(samples_s: list[float]) -> tuple[float, float]:
    us = np.array(samples_s) * 1e6
    return float(np.median(us)), float(np.percentile(us, 99))


def step_costs(vehicle: str, n: int = 5000) -> dict[str, tuple[float, float]]:
    params = load_vehicle(vehicle)
    ctrl = FlatnessController(params)
    filt = PositionFilter(CONTROL_DT, 3.0, NOISE.pos_sigma_m)
    traj = _loop_trajectory()
    rng = np.random.default_rng(1)
    refs = [traj.flat_outputs(t) for t in np.linspace(traj.t0, traj.t1, n)]
    ests = [VehicleEstimate(r[0] + 0.01 * rng.standard_normal(3), r[1], [1.0, 0.0, 0.0, 0.0],
                            np.zeros(3)) for r in refs]
    meas = [r[0] + 0.01 * rng.standard_normal(3) for r in refs]
    c_times, f_times, t_times = [], [], []
    filt.reset(0.0, meas[0])
    for k in range(n):
        t = (k + 1) * CONTROL_DT
        a = time.perf_counter()
        ctrl.update(t, refs[k], ests[k])
        b = time.perf_counter()
        filt.update(t, meas[k])
        c = time.perf_counter()
        traj.flat_outputs(t)
        d = time.perf_counter()
        c_times.append(b - a)
        f_times.append(c - b)
        t_times.append(d - c)
    return {"controller step": _percentiles(c_times), "filter update": _percentiles(f_times),
            "Trajectory.flat_outputs": _percentiles(t_times)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="simulated seconds per run")
    ap.add_argument("--repeats", type=int, default=3, help="runs per figure (best is kept)")
    args = ap.parse_args(argv)
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    print(f"{'figure':58s} {'crazyflie':>12s} {'px4_sih_quad':>12s}")
    rows = {
        "RTF physics 1 kHz + ctrl/filter 250 Hz": closed_loop_rtf,
        "RTF physics alone 1 kHz": physics_rtf,
    }
    for label, fn in rows.items():
        runs = {v: [fn(v, args.seconds) for _ in range(args.repeats)]
                for v in ("crazyflie", "px4_sih_quad")}
        for i, clock in enumerate(("CPU", "wall")):
            vals = [max(r[i] for r in runs[v]) for v in ("crazyflie", "px4_sih_quad")]
            print(f"{label + f' ({clock}) [x]':58s} {vals[0]:12.1f} {vals[1]:12.1f}")
    costs = {v: min((step_costs(v) for _ in range(args.repeats)),
                    key=lambda c: c["controller step"][0]) for v in ("crazyflie", "px4_sih_quad")}
    for name in costs["crazyflie"]:
        for i, stat in enumerate(("median", "p99")):
            vals = [costs[v][name][i] for v in ("crazyflie", "px4_sih_quad")]
            print(f"{name + ' ' + stat + ' [us]':58s} {vals[0]:12.1f} {vals[1]:12.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
