"""``giveway plan``: plan a relay-like avoidance and print what the planner produced.

The give-way agent's desired trajectory runs from ``S_A`` to ``S_B`` along the x axis; the
stand-on flies beside it and swerves onto its path mid-way (its obstacle avoidance in the
relay scenario, Fig. 1.3). The demo plans the proactive change (KeepSeparation) against the
swerving trajectory and a reactive evasion, verifies the result by dense sampling and
prints the figures: segments, separation extrema, peak speed/tilt/thrust, planning time.
This shell reads the clock (to time the planner); the planning core does not.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np

from onboard.planning.limits import Limits
from onboard.planning.planner import Evade, KeepSeparation, plan
from onboard.trajectories.bezier import BezierCurve
from onboard.trajectories.trajectory import Trajectory, distance_extrema, distance_extrema_bounds


def _straight(p0, v, t0: float, t1: float) -> Trajectory:
    k = np.arange(10)[:, None] / 9
    return Trajectory([BezierCurve(np.asarray(p0) + k * np.asarray(v) * (t1 - t0), t0, t1)])


def relay_scene(duration_s: float, speed_mps: float, lateral_m: float, swerve_m: float):
    """Desired give-way line and the swerving stand-on trajectory (both 3-D, ENU)."""
    desired = _straight([0.0, 0.0, 2.0], [speed_mps, 0.0, 0.0], 0.0, duration_s)
    pts = np.array([0.0, lateral_m, 2.0]) + np.arange(10)[:, None] / 9 * [
        speed_mps * duration_s, 0.0, 0.0]
    pts[3:7, 1] = lateral_m - swerve_m  # the swerve towards (and across) the desired path
    other = Trajectory([BezierCurve(pts, 0.0, duration_s)])
    return desired, other


def _time_ms(fn, repeat: int) -> tuple[float, float]:
    samples = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        samples.append((time.perf_counter() - t) * 1e3)
    samples.sort()
    return statistics.median(samples), samples[min(len(samples) - 1, int(0.99 * len(samples)))]


def run(args: argparse.Namespace) -> int:
    limits = Limits(args.v_max, args.tilt_max_deg, args.thrust_min, args.thrust_max)
    desired, other = relay_scene(args.duration, args.speed, args.lateral, args.swerve)
    horizon = args.duration
    start = desired.flat_outputs(0.0)
    task = KeepSeparation(start, 0.0, desired, other, args.s_min, args.s_max, horizon)
    result = plan(task, limits)
    keep_ms = _time_ms(lambda: plan(task, limits), args.repeat)
    free = distance_extrema(desired, other, 0.0, horizon)
    out: dict = {
        "scene": {"duration_s": args.duration, "s_min_m": args.s_min, "s_max_m": args.s_max,
                  "desired_min_sep_m": free[0], "desired_max_sep_m": free[2]},
        "keep_separation": {"feasible": result.feasible, "reason": result.reason,
                            "iterations": result.iterations,
                            "plan_ms_median": keep_ms[0], "plan_ms_p99": keep_ms[1]},
    }
    if result.trajectory is not None:
        traj = result.trajectory
        sep = distance_extrema_bounds(traj, other, 0.0, horizon, 1e-6)
        t = np.linspace(0.0, horizon, 20001)
        sampled = np.linalg.norm(traj.eval(t) - other.eval(t), axis=1)
        out["keep_separation"].update({
            "segments": len(traj.segments), "t_rejoin_s": result.t_rejoin,
            "min_sep_m": sep.d_min_m, "t_min_s": sep.t_min, "max_sep_m": sep.d_max_m,
            "t_max_s": sep.t_max, "sampled_min_sep_m": float(sampled.min()),
            "sampled_max_sep_m": float(sampled.max()), "c4": traj.is_c4(1e-6),
        })
        if result.report is not None:
            out["keep_separation"].update({
                "peak_speed_bound_mps": result.report.speed_max_mps,
                "peak_tilt_bound_deg": result.report.tilt_max_deg,
                "thrust_range_bound_mps2": [result.report.thrust_min_mps2,
                                            result.report.thrust_max_mps2]})
    # Reactive: the stand-on at its closest approach, coming at us.
    t_c = free[1]
    evade = Evade(desired.flat_outputs(t_c), t_c, other.eval(t_c), other.eval(t_c, 1))
    ev = plan(evade, limits)
    ev_ms = _time_ms(lambda: plan(evade, limits), args.repeat)
    out["evade"] = {"feasible": ev.feasible, "reason": ev.reason, "iterations": ev.iterations,
                    "plan_ms_median": ev_ms[0], "plan_ms_p99": ev_ms[1]}
    if ev.report is not None:
        out["evade"].update({"peak_speed_bound_mps": ev.report.speed_max_mps,
                             "reactive_cap_mps": limits.speed_cap_mps(True),
                             "peak_tilt_bound_deg": ev.report.tilt_max_deg})
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        _print(out)
    return 0 if result.feasible and ev.feasible else 1


def _print(out: dict) -> None:
    sc = out["scene"]
    print(f"relay scene: {sc['duration_s']:.1f} s, band [{sc['s_min_m']}, {sc['s_max_m']}] m; "
          f"desired alone: separation {sc['desired_min_sep_m']:.3f} .. "
          f"{sc['desired_max_sep_m']:.3f} m")
    for name in ("keep_separation", "evade"):
        print(f"{name}:")
        for key, value in out[name].items():
            if isinstance(value, float):
                value = f"{value:.4g}"
            elif isinstance(value, list):
                value = ", ".join(f"{v:.4g}" for v in value)
            print(f"  {key:24s} {value}")


def add_cli(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("plan", help="plan a relay-like avoidance and print the figures",
                       description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=20.0, help="scene length [s]")
    p.add_argument("--speed", type=float, default=1.0, help="desired speed [m/s]")
    p.add_argument("--lateral", type=float, default=3.0, help="stand-on lateral offset [m]")
    p.add_argument("--swerve", type=float, default=3.0, help="stand-on swerve [m]")
    p.add_argument("--s-min", type=float, default=2.0, help="s_min + delta [m]")
    p.add_argument("--s-max", type=float, default=5.0, help="s_max - delta [m]")
    p.add_argument("--v-max", type=float, default=3.0, help="v_max [m/s]")
    p.add_argument("--tilt-max-deg", type=float, default=25.0, help="phi_max [deg]")
    p.add_argument("--thrust-min", type=float, default=2.0, help="f_min/m [m/s^2]")
    p.add_argument("--thrust-max", type=float, default=18.0, help="f_max/m [m/s^2]")
    p.add_argument("--repeat", type=int, default=20, help="timing repetitions")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.set_defaults(func=run)
