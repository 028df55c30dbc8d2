"""Fault injection on the bench (issue 12, item 8): the ``--fault`` specs of ``giveway sim``
reach the process each happens in (docs/faults.md), and the done-when row: a telemetry
freeze of the stand-on is visible in its log as unchanged ``/state``, answered by a stale
event, and the vehicle stays airborne."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from _ports import free_bench_base
from test_bench import PREFLIGHT_S, _no_children_left

from offboard import bench
from offboard.bench_config import emulator_toml
from offboard.cli import main
from onboard.config.faults import KINDS, parse_fault, parse_faults
from onboard.config.scenarios import load_scenario

REPO = Path(__file__).resolve().parent.parent
FREEZE = "telemetry_freeze:stand_on@20:0.6"
#: The relay's stand-on is on its first swerve at 20 s; 23 s shows the recovery.
FREEZE_MISSION_S = 23.0


def test_every_kind_has_a_bench_route():
    assert set(bench.fault_routes()) == set(KINDS)


def test_vehicle_faults_go_to_their_agents_vehicle_only(tmp_path):
    scen = load_scenario("relay")
    ports = bench.BenchPorts.from_bases(21000, 21002)
    faults = parse_faults([FREEZE, "tracking_disturbance:give_way@5:1:3",
                           "clock_offset:stand_on@1:0.05"])
    so = bench.bench_vehicle_argv(scen, 1, scen.standon, ports, 0, tmp_path / "k", faults, 1e9)
    gw = bench.bench_vehicle_argv(scen, 2, scen.giveway, ports, 1, tmp_path / "k", faults, 1e9)
    assert [so[i + 1] for i, a in enumerate(so) if a == "--fault"] == [FREEZE]
    assert [gw[i + 1] for i, a in enumerate(gw) if a == "--fault"] == [
        "tracking_disturbance:give_way@5:1:3"]
    # The give-way is pushed towards the stand-on's start point (its lane is at +y).
    e, n = (float(x) for x in gw[gw.index("--push-toward") + 1].split(","))
    start_s, start_g = scen.standon.path.points_m[0], scen.giveway.path.points_m[0]
    assert (e, n) == pytest.approx((start_s[0] - start_g[0], start_s[1] - start_g[1]))
    assert "--epoch" in so and "--fault" not in bench.bench_vehicle_argv(
        scen, 1, scen.standon, ports, 0, tmp_path / "k")


def test_a_radio_blackout_is_a_full_loss_outage_of_the_emulator(tmp_path):
    text = emulator_toml(load_scenario("relay"), host="127.0.0.1", truth_port=1, out_dir=tmp_path,
                         epoch_unix_s=0.0, agents=[], blackouts=[(12.0, 13.5)])
    assert "[[outages]]\nt0_s = 12.0\nt1_s = 13.5\nloss = 1.0" in text


@pytest.mark.parametrize("argv, prefix", [
    (["bench", "relay", "--fault", "telemetry_freeze:stand_on@20"], "giveway bench: --fault"),
    (["sim", "relay", "--fault", "clock_offset:give_way@1:0"], "giveway sim: --fault"),
])
def test_bad_fault_specs_are_one_line_exit_2(tmp_path, capsys, argv, prefix):
    code = main([*argv, "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith(prefix) and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "run").exists()


def test_onboard_refuses_a_fault_it_does_not_inject(tmp_path):
    cfg = REPO / "configs" / "stand_on.toml"
    out = subprocess.run([sys.executable, "-m", "offboard.cli", "onboard", "--config", str(cfg),
                          "--check", "--fault", FREEZE], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 2, out
    assert "an onboard process injects only clock_offset and compute_delay" in out.stderr


def test_onboard_takes_its_own_clock_and_compute_faults(tmp_path):
    import time

    scen = load_scenario("relay")
    paths = bench.write_configs(tmp_path, "relay", scen, bench.BenchPorts.from_bases(
        21000, 21002), time.time() + 60.0, 100.0, 10.0)
    cfg = paths["stand_on"]
    out = subprocess.run([sys.executable, "-m", "offboard.cli", "onboard", "--config", str(cfg),
                          "--check", "--fault", "compute_delay:stand_on@1:2:0.1", "--fault",
                          "clock_offset:stand_on@3:0.05"], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr


def test_a_clock_offset_fault_shifts_the_run_clock_from_its_time_on():
    import time

    from onboard.runtime.process import RunClock

    f = parse_fault("clock_offset:stand_on@0:0.25")
    epoch = time.time()
    plain = RunClock(epoch)
    shifted = RunClock(epoch, lambda t: 0.25 if f.active(f.kind, f.agent, t) else 0.0)
    assert shifted() - plain() == pytest.approx(0.25, abs=0.01)
    before = RunClock(epoch + 100.0, lambda t: 0.25 if f.active(f.kind, f.agent, t) else 0.0)
    assert before() == pytest.approx(RunClock(epoch + 100.0)(), abs=0.01)  # t < 0: not yet


def test_the_run_clock_reports_each_step_of_its_offset_once_and_no_late_read():
    """The onboard loop hands these to the unit (``ClockStep``): a step cancels the
    article's schedule, a loop that reads the clock late is no step."""
    import time

    from onboard.runtime.process import RunClock
    from onboard.units.interfaces import ClockStep

    epoch = time.time()
    stepped = RunClock(epoch, lambda t: 0.25 if t >= 0.05 else 0.0)
    stepped()
    assert stepped.take_steps() == []
    time.sleep(0.08)
    t = stepped()
    stepped(), stepped()
    steps = stepped.take_steps()
    assert len(steps) == 1 and isinstance(steps[0], ClockStep)
    assert steps[0].jump_s == 0.25 and steps[0].t_s == pytest.approx(t, abs=0.01)
    assert stepped.take_steps() == []
    constant = RunClock(epoch, 1.5)  # --clock-offset: wrong from the start, never stepped
    constant(), time.sleep(0.02), constant()
    assert constant.take_steps() == []


def test_a_companion_freeze_stops_the_onboard_process_for_its_window(tmp_path):
    """The bench's supervisor SIGSTOPs the onboard process group for the window and lets
    it go on after: a process ticking every 20 ms shows one gap of the freeze's length."""
    import time

    ticks = tmp_path / "ticks.txt"
    launcher = bench.Launcher(tmp_path)
    epoch = time.time() + 0.5
    launcher.start("onboard_stand_on", [sys.executable, "-c",
                   "import time, sys\nf = open(sys.argv[1], 'w')\n"
                   "for _ in range(150):\n    f.write(f'{time.time()}\\n'); f.flush(); "
                   "time.sleep(0.02)\n", str(ticks)], critical=False)
    try:
        bench._supervise(launcher, epoch, 6.0, None, lambda *_: None,
                         [parse_fault("companion_freeze:stand_on@0.5:1.0")])
    finally:
        launcher.stop(grace_s=1.0)
    t = np.array([float(x) for x in ticks.read_text().split()])
    gaps = np.diff(t)
    # One gap of the 1-s window (the supervisor looks every 0.1 s), the rest ticks.
    assert 0.8 <= gaps.max() <= 1.3, gaps.max()
    assert np.sum(gaps > 0.3) == 1
    i = int(np.argmax(gaps))
    assert epoch + 0.5 - 0.15 <= t[i] <= epoch + 0.5 + 0.15


def test_a_pushed_vehicle_leaves_its_bound_in_the_lockstep_wind_model():
    """The push is a force ``m a``: the kinematic closed loop's response to 5 m/s^2 for 1 s
    leaves the 0.2-m bound (kp 6.5: the steady offset a / kp is 0.77 m)."""
    from onboard.config.scenarios import apply_overrides
    from sim_bridge.lockstep import run

    scen = apply_overrides(load_scenario("relay"), {"duration_s": 8.0, "control_hz": 25})
    calm = run(scen, 1, vehicle_model="kinematic", faults=[])
    pushed = run(scen, 1, vehicle_model="kinematic",
                 faults=[parse_fault("tracking_disturbance:give_way@5:1")])
    assert calm["max_tracking_error_m"] <= 0.2
    assert pushed["max_tracking_error_m"] > 0.5
    assert pushed["events"].get("tracking_bound_exceeded", 0) >= 1


@pytest.mark.slow
@pytest.mark.bench
def test_a_telemetry_freeze_on_the_bench_is_noticed_and_flown_through(tmp_path):
    from onboard.logs.flightlog import read_agent_log

    base = free_bench_base()
    summary = bench.run_bench("relay", tmp_path / "run", duration_s=FREEZE_MISSION_S,
                              mavlink_base_port=base, radio_base_port=base + 2,
                              preflight_s=PREFLIGHT_S, echo=lambda *_: None,
                              faults=parse_faults([FREEZE]))
    run_dir = tmp_path / "run"
    _no_children_left(run_dir, base)
    assert summary["faults"] == [{"spec": FREEZE, "kind": "telemetry_freeze",
                                  "agent": "stand_on", "t0_s": 20.0, "duration_s": 0.6,
                                  "amount": None, "injected_by": "vehicle"}]
    so = read_agent_log(run_dir / "stand_on.mcap").topics
    states = [(r["t"], r["p"]) for r in so["/state"]]
    # Unchanged /state: the last fix before the freeze is what the log holds throughout
    # (the vehicle sends no position for 0.6 s; 0.05 s at either end for the 30-Hz fixes
    # and the loop's period).
    frozen = np.array([p for t, p in states if 20.05 <= t < 20.55])
    assert len(frozen) > 20 and np.ptp(frozen, axis=0).max() == 0.0
    moving = np.array([p for t, p in states if 19.0 <= t < 19.5])
    assert np.ptp(moving, axis=0).max() > 0.0  # (it was moving before: a real freeze)
    ev = [(r["t"], r["type"]) for r in so["/events"]]
    stale = [t for t, k in ev if "stale" in k and 20.0 <= t < 20.6]
    fresh = [t for t, k in ev if k == "telemetry_fresh" and t >= 20.5]
    assert stale and stale[0] <= 20.0 + 0.1 + 0.1, ev  # the bound plus a fix period or two
    assert fresh and fresh[0] < 21.0, ev
    # Airborne throughout and after (it flies the relay at 2 m): the fixes after the freeze.
    z = np.array([p[2] for t, p in states if t >= 1.0])
    assert z.min() > 1.5, z.min()
    assert summary["min_separation_m"] >= summary["s_min_m"]
