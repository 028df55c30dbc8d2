"""The bench: real processes on loopback (two sim_bridge vehicles, the radio emulator, two
onboard processes), shortened scenario durations so CI stays within its budget.

Safety is judged from the radio emulator's trace (``packets.jsonl``): its distances come
from the vehicles' truth datagrams, not from either agent's estimate. What each safety
assertion guards was checked by disabling the mechanism locally (docs/bench.md, "What the
tests check")."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from _ports import free_bench_base

from offboard import bench
from offboard.bench_config import SCENARIO_FIELDS, BenchRefused, emulator_toml, vehicle_argv
from onboard.config.channels import load_channel
from onboard.config.scenarios import Scenario, ScenarioError, load_scenario
from sim_bridge.vehicle import APPLIED_PREFIX

REPO = Path(__file__).resolve().parent.parent

# The relay's stand-on swerves towards the give-way at 14-34 s (closest at 22-26 s) and
# away at 34-50 s: flying 52 s covers both swerves and the return to the lanes.
MISSION_S = 52.0
# Kill the stand-on once it has cut into the give-way's lane (on it from 15 s), and fly on
# past the time the give-way would reach the held stand-on without its contingency (~21 s).
KILL_SCENARIO = REPO / "tests" / "data" / "kill_cut_in.toml"
KILL_T_S, KILL_MISSION_S = 15.5, 23.0
# study_infeasible's blackout is 20-26 s; 28 s shows the first reception after it.
BLACKOUT_MISSION_S = 28.0
PREFLIGHT_S = 15.0  # process start ~8 s on a loaded CI machine + arm + OFFBOARD + take-off


def _run(tmp_path, scenario="relay", duration_s=MISSION_S, **kw):
    base = free_bench_base()
    summary = bench.run_bench(scenario, tmp_path / "run", duration_s=duration_s,
                              mavlink_base_port=base, radio_base_port=base + 2,
                              preflight_s=PREFLIGHT_S, echo=lambda *_: None, **kw)
    return summary, base


def _trace(run_dir: Path) -> list[dict]:
    """The emulator's per-datagram trace: true distance ``d_m`` at each send time ``t``."""
    return [json.loads(line) for line in
            (run_dir / "bench" / "packets.jsonl").read_text().splitlines()]


def _applied_vehicles(run_dir: Path) -> dict[str, dict]:
    """What each vehicle process reported it uses (its ``sim-bridge applied`` line)."""
    out = {}
    for role in ("stand_on", "give_way"):
        text = (run_dir / "bench" / f"vehicle_{role}.log").read_text()
        line = next(ln for ln in text.splitlines() if ln.startswith(APPLIED_PREFIX))
        out[role] = json.loads(line[len(APPLIED_PREFIX):])
    return out


def _assert_vehicle_applied(applied: dict, scen) -> None:
    """The vehicle's reported environment is the scenario's ``[wind]`` and ``[sensors]``."""
    assert applied["wind_mean_mps"] == pytest.approx(list(scen.wind.mean_mps), abs=0.0)
    gust = scen.wind.gust_std_mps
    # wind_model: vertical turbulence is half the horizontal (sim_bridge.vehicle.wind_model)
    assert applied["gust_sigma_mps"] == pytest.approx([gust, gust, 0.5 * gust], abs=0.0)
    if gust > 0.0:
        assert applied["wind_model"] == "TurbulentWind" and applied["wind_seed"] == scen.seed
    assert applied["pos_noise_m"] == scen.sensors.position_std_m
    assert applied["vel_noise_mps"] == scen.sensors.velocity_std_mps
    assert applied["physics_hz"] == pytest.approx(scen.physics_hz, rel=1e-12)
    # The flight volume is the vehicle's geofence (issue 19), with no floor (as PX4's).
    from offboard.bench_config import FENCE_BELOW_GROUND_M

    space = scen.airspace
    floor = min(space.volume_min_m[2], 0.0) - FENCE_BELOW_GROUND_M
    assert applied["geofence_box_enu_m"] == [[*space.volume_min_m[:2], floor],
                                             list(space.volume_max_m)]


def _assert_emulator_applied(applied: dict, scen) -> None:
    """The emulator's ``emulator_applied.json`` is the scenario's ``[channel]``."""
    ch = scen.channel
    assert applied["channel"] == ch.file and applied["seed"] == scen.seed
    base = dataclasses.asdict(load_channel(ch.file))
    for name, value in base.items():
        want = ch.overrides.get(name, value)
        got = applied["params"][name]
        assert (list(got) if isinstance(got, list) else got) == (
            list(want) if isinstance(want, tuple | list) else want), name
    assert applied["channel_overrides"] == dict(ch.overrides)
    if ch.loss > 0.0:
        assert applied["loss_override"] == {"p_loss": ch.loss,
                                            "mean_burst_len": ch.burst_len_mean,
                                            "replace": False}
    else:
        assert applied["loss_override"] is None
    assert applied["extra_delay_s"] == ch.extra_delay_s
    assert applied["outages"] == [{"t0_s": o.t0_s, "t1_s": o.t1_s, "loss": o.loss}
                                  for o in ch.outages]


def _no_children_left(run_dir: Path, base: int) -> None:
    """No process of this run survives: none names the run folder (onboard, emulator) or
    the run's MAVLink port (vehicles) on its command line."""
    out = subprocess.run(["ps", "-eo", "pid,args"], capture_output=True, text=True).stdout
    assert str(run_dir) not in out, out
    assert f"127.0.0.1:{base} " not in out + " " and f"127.0.0.1:{base + 1} " not in out, out


def test_bench_children_run_at_raised_priority_or_say_they_do_not(tmp_path):
    """The launcher's children run BENCH_NICE_INCREMENT below the bench when the host lets
    it (root, CAP_SYS_NICE), and the note says which (a loaded host starved the give-way's
    planning steps at equal priority: CI of b516e0c)."""
    launcher = bench.Launcher(tmp_path)
    child = launcher.start("sleeper", [sys.executable, "-c", "import time; time.sleep(30)"],
                           critical=False)
    try:
        own = os.getpriority(os.PRIO_PROCESS, 0)
        got = os.getpriority(os.PRIO_PROCESS, child.proc.pid)
        note = bench.niceness_note(child.proc.pid)
        if os.geteuid() == 0:  # CI's case
            assert got == own + bench.BENCH_NICE_INCREMENT, (own, got)
            assert note == f"bench processes at nice {got} (the bench's own: {own})"
        else:
            assert got < own or "not raised" in note
    finally:
        launcher.stop(grace_s=1.0)


def test_port_taken_is_reported_before_anything_starts(tmp_path):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        res = subprocess.run(
            [sys.executable, "-m", "offboard.cli", "bench", "relay", "--out",
             str(tmp_path / "run"), "--mavlink-base-port", str(port)],
            capture_output=True, text=True, cwd=REPO, timeout=60)
    assert res.returncode == 3
    assert f"UDP port {port}" in res.stderr and "taken" in res.stderr
    assert not (tmp_path / "run").exists()


def test_speed_other_than_one_is_refused_with_the_reason(tmp_path):
    with pytest.raises(ValueError, match="real time"):
        bench.run_bench("relay", tmp_path / "run", speed=4.0)


def _bench_cli(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "offboard.cli", "bench", *args],
                          capture_output=True, text=True, cwd=REPO, timeout=timeout)


@pytest.mark.parametrize(("args", "text"), [
    (["--loop-rate", "300"], "--loop-rate must be in [20, 250] Hz, got 300"),
    (["--duration", "0"], "--duration must be in (0, 60] s"),
    (["--duration", "61"], "--duration must be in (0, 60] s"),
    (["--preflight", "1"], "--preflight must be in [5, 600] s"),
    (["--mavlink-base-port", "70000"], "--mavlink-base-port must be in [1024, 65534]"),
])
def test_bad_arguments_are_refused_before_anything_starts(tmp_path, args, text):
    # `bench --loop-rate 300` used to start all five processes, then fail and leave an
    # empty run folder behind.
    run_dir = tmp_path / "run"
    res = _bench_cli("relay", "--out", str(run_dir), *args)
    assert res.returncode == 2, res.stdout + res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("giveway bench: "), res.stderr
    assert text in res.stderr, res.stderr
    assert not run_dir.exists()
    assert res.stdout == ""  # nothing was launched, nothing announced


def test_an_existing_run_is_never_overwritten_without_force(tmp_path):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "stand_on.mcap").write_bytes(b"a 60-s flight")
    res = _bench_cli("relay", "--out", str(run_dir))
    assert res.returncode == 2
    assert "already holds a run (stand_on.mcap)" in res.stderr and "--force" in res.stderr
    assert (run_dir / "stand_on.mcap").read_bytes() == b"a 60-s flight"
    assert sorted(p.name for p in run_dir.iterdir()) == ["stand_on.mcap"]
    # --force lets the same folder through the check (here the next check, a bad loop
    # rate, stops it: still nothing is written).
    res = _bench_cli("relay", "--out", str(run_dir), "--force", "--loop-rate", "300")
    assert res.returncode == 2 and "--loop-rate" in res.stderr, res.stderr
    assert (run_dir / "stand_on.mcap").read_bytes() == b"a 60-s flight"
def _scenario_file(tmp_path: Path, physics_hz: int = 1000) -> Path:
    """study_infeasible with every environment field set away from its default: channel
    overrides, extra delay, a second (partial) outage, wind, gusts and telemetry noise."""
    text = (REPO / "scenarios" / "study_infeasible.toml").read_text()
    edits = [
        ('file = "default"\nloss = 0.1\n', 'file = "default"\nloss = 0.1\nburst_len_mean = 3.0\n'
         'extra_delay_s = 0.05\noverrides = { rice_k_db = 6.0, path_loss_exponent = 2.2 }\n'),
        ("[wind]\nmean_mps = [0.0, 0.0, 0.0]\ngust_std_mps = 0.0",
         "[[channel.outages]]\nt0_s = 40.0\nt1_s = 41.5\nloss = 0.5\n\n"
         "[wind]\nmean_mps = [1.0, -0.5, 0.25]\ngust_std_mps = 0.4"),
        ("position_std_m = 0.01\nvelocity_std_mps = 0.02",
         "position_std_m = 0.03\nvelocity_std_mps = 0.05"),
        ("physics_hz = 1000", f"physics_hz = {physics_hz}"),
    ]
    for old, new in edits:
        assert old in text, old
        text = text.replace(old, new)
    path = tmp_path / "windy.toml"
    path.write_text(text)
    return path


def test_every_scenario_field_has_a_bench_destination():
    """A field added to Scenario must be routed by the bench or refused, never dropped."""
    assert {f.name for f in dataclasses.fields(Scenario)} == set(SCENARIO_FIELDS)


def _first_line(proc: subprocess.Popen, prefix: str, timeout_s: float = 30.0) -> str:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if line.startswith(prefix):
            return line[len(prefix):]
        if not line and proc.poll() is not None:
            break
    raise AssertionError(f"no {prefix!r} line from {proc.args}")


def test_emulator_and_vehicles_apply_the_scenario_field_by_field(tmp_path):
    """The emulator and vehicle processes, started from what the bench writes and passes,
    report the scenario's channel, outages, wind, gusts and noise as they use them."""
    path = _scenario_file(tmp_path)
    scen = load_scenario(path)
    base = free_bench_base()
    ports = bench.BenchPorts.from_bases(base, base + 2)
    paths = bench.write_configs(tmp_path / "run", str(path), scen, ports, time.time(), 100.0,
                                30.0)
    emu = subprocess.Popen([sys.executable, "-m", "sim_bridge.radio.emulator", "--config",
                            str(paths["emulator"])], cwd=REPO, stdout=subprocess.PIPE,
                           stderr=subprocess.STDOUT, text=True)
    vehicles = {}
    try:
        _first_line(emu, "radio emulator ready")
        applied = json.loads((tmp_path / "run" / "bench" / "emulator_applied.json").read_text())
        _assert_emulator_applied(applied, scen)
        assert applied["params"]["rice_k_db"] == 6.0 and len(applied["outages"]) == 2
        for role, sysid, spec, i in (("stand_on", 1, scen.standon, 0),
                                     ("give_way", 2, scen.giveway, 1)):
            start = spec.path.points_m[0]
            vehicles[role] = subprocess.Popen(
                bench._cli(*vehicle_argv(scen, spec.vehicle, sysid, ports.mavlink[i],
                                         (start[0], start[1]), ports.truth)),
                cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        for proc in vehicles.values():
            got = json.loads(_first_line(proc, APPLIED_PREFIX))
            _assert_vehicle_applied(got, scen)
            assert got["wind_mean_mps"] == [1.0, -0.5, 0.25] and got["pos_noise_m"] == 0.03
    finally:
        for proc in (emu, *vehicles.values()):
            proc.send_signal(signal.SIGTERM)
            proc.wait(timeout=20)
            proc.stdout.close()


def test_emulator_config_carries_every_outage_window():
    scen = load_scenario("study_infeasible")
    text = emulator_toml(scen, host="127.0.0.1", truth_port=1, out_dir=Path("/tmp"),
                         epoch_unix_s=0.0, agents=[("a", 1, 2, 3), ("b", 2, 4, 5)])
    assert "[[outages]]\nt0_s = 20.0\nt1_s = 26.0\nloss = 1.0" in text


def test_what_the_bench_cannot_fly_is_refused_by_field(tmp_path):
    with pytest.raises(BenchRefused, match="kind = 'formation'"):
        bench.run_bench("formation", tmp_path / "f")
    path = _scenario_file(tmp_path, physics_hz=2000)
    res = subprocess.run([sys.executable, "-m", "offboard.cli", "bench", str(path), "--out",
                          str(tmp_path / "run")], capture_output=True, text=True, cwd=REPO,
                         timeout=60)
    assert res.returncode == 2
    assert res.stderr.startswith("giveway bench: physics_hz = 2000:"), res.stderr
    assert len(res.stderr.strip().splitlines()) == 1, res.stderr  # one line, no traceback
    assert not (tmp_path / "run").exists()
    bad = tmp_path / "bad_override.toml"
    bad.write_text(_scenario_file(tmp_path).read_text().replace("rice_k_db = 6.0",
                                                                "rice_k = 6.0"))
    # An unknown override is refused by the scenario loader already, before the bench looks.
    with pytest.raises(ScenarioError, match=r"channel\.overrides\.rice_k: .*not a channel"):
        bench.run_bench(str(bad), tmp_path / "run")


@pytest.mark.slow
@pytest.mark.bench
def test_study_infeasible_bench_flies_its_blackout(tmp_path):
    """`giveway bench study_infeasible`: the 20-26 s blackout is in the emulator's trace,
    the 10 % loss, the noise reach the processes, and the give-way escapes on the silence."""
    from onboard.logs.flightlog import read_agent_log

    scen = load_scenario("study_infeasible")
    (o,) = scen.channel.outages
    _, base = _run(tmp_path, "study_infeasible", BLACKOUT_MISSION_S)
    run_dir = tmp_path / "run"
    _no_children_left(run_dir, base)
    _assert_emulator_applied(json.loads((run_dir / "bench" / "emulator_applied.json")
                                        .read_text()), scen)
    for applied in _applied_vehicles(run_dir).values():
        _assert_vehicle_applied(applied, scen)
    trace = _trace(run_dir)
    inside = [r for r in trace if o.t0_s <= r["t"] < o.t1_s]
    outside = [r for r in trace if not o.t0_s <= r["t"] < o.t1_s]
    # The give-way keeps requesting into the blackout, every answer bound: all are lost to
    # it. How often depends on the host's load: 82 datagrams in the 6 s on an idle machine,
    # 8 in the fresh-clone CI of 9ec1495 (the article's flow; the thesis' gave >= 20 there).
    assert len(inside) >= 5, len(inside)
    assert all(not r["delivered"] and r["outage"] for r in inside)
    assert not any(r["outage"] for r in outside)
    assert any(r["delivered"] for r in outside if r["t"] >= o.t1_s)
    gw = read_agent_log(run_dir / "give_way.mcap")
    ev = [(r["t"], r["type"]) for r in gw.topics["/events"]]
    # Nothing received between the last datagram in flight and the blackout's end, and the
    # contingency takes over within the request-answer bound of the blackout's start.
    assert not [t for t, k in ev if k == "reception" and o.t0_s + 0.5 < t < o.t1_s], ev
    assert [t for t, k in ev if k == "reactive_change" and o.t0_s <= t < o.t0_s + 1.5], ev
    # (No s_min check here: the stand-on flies straight on through the blackout, so s_min is
    # not threatened with or without the contingency; the kill test judges that.)


@pytest.mark.slow
@pytest.mark.bench
def test_relay_bench_run_keeps_separation_and_writes_the_run_folder(tmp_path):
    """`giveway bench relay` as a user types it, through both swerves of the stand-on (14 s
    towards the give-way, 34 s away), then its run folder."""
    from offboard.analysis.metrics import analyze
    from onboard.logs.flightlog import read_run

    base = free_bench_base()
    run_dir = tmp_path / "run"
    res = subprocess.run(
        [sys.executable, "-m", "offboard.cli", "bench", "relay", "--out", str(run_dir),
         "--duration", str(MISSION_S), "--preflight", str(PREFLIGHT_S), "--no-plots",
         "--mavlink-base-port", str(base), "--radio-base-port", str(base + 2)],
        capture_output=True, text=True, cwd=REPO, timeout=PREFLIGHT_S + MISSION_S + 120)
    assert "violations_min: 0" in res.stdout and "report:" in res.stdout, res.stdout + res.stderr
    # The bench prints `giveway accept`'s verdict on its own folder and exits by it. One known
    # limit may fail it, nothing else: on a loaded host the vehicles' telemetry lags and the
    # tracking error passes its declared bound (0.207-0.214 m against 0.2 measured, issue 11);
    # the agent then says tracking_bound_exceeded and widens its margins, which can cost
    # s_max (the band plan needs the margins it had), never s_min.
    verdict = res.stdout.strip().splitlines()[-1]
    failed = [row.split()[0] for row in res.stdout.splitlines()
              if len(row.split()) > 1 and row.split()[1] == "NO"]  # the verdict table's rows
    assert verdict == "verdict: PASS" or (
        verdict.startswith("verdict: FAIL: ") and failed
        and set(failed) <= {"s_max_kept", "tracking_within_bound"}), res.stdout + res.stderr
    assert res.returncode == (0 if verdict == "verdict: PASS" else 1), res.stderr
    assert (run_dir / "analysis" / "report.md").exists()
    _no_children_left(run_dir, base)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["violations_min"] == 0
    assert summary["min_separation_m"] >= summary["s_min_m"]
    for key in ("scenario", "seed", "duration_s", "s_min_m", "s_max_m", "min_separation_m",
                "max_separation_m", "violations_min", "violations_max", "messages",
                "events", "max_tracking_error_m", "wall_s"):
        assert key in summary, key
    run = read_run(run_dir)
    assert set(run.agents) == {"stand_on", "give_way"}
    for name, log in run.agents.items():
        assert log.lost.complete, (name, log.lost.describe())
        for topic in ("/state", "/setpoint", "/trajectory", "/events", "/loop", "/radio"):
            assert log.has(topic), (name, topic)
        # The logs share one time base: both start at the mission start t = 0.
        assert 0.0 <= log.topics["/state"][0]["t"] < 0.1
    assert run.agents["give_way"].has("/prediction")
    # Both swerves were flown. The first (towards, s_min) needs a change of the give-way
    # (proactive at 14.2 s measured). The second (away, s_max) came within 0.1 m of needing
    # none: in 3 of 5 runs under load average 5-6 the give-way made no change and the true
    # distance peaked at 12.85-12.86 m of s_max = 13 m, in the others a proactive change at ~35.4 s
    # kept it below 9.9 m; so only the band is asserted there. The band is what fails
    # without the proactive change (the give-way escaped reactively and drifted to 57 m).
    so_ev = [(r["t"], r["type"]) for r in run.agents["stand_on"].topics["/events"]]
    gw_ev = [(r["t"], r["type"]) for r in run.agents["give_way"].topics["/events"]]
    changes = [t for t, k in so_ev if k == "desired_change"]
    assert [round(t) for t in changes] == [14, 34], so_ev
    assert [t for t, k in gw_ev if k in ("proactive_change", "reactive_change")
            and 14.0 <= t < 34.0], gw_ev
    # The article's flow is flown: no clock steps, so no schedule is cancelled (late loop
    # ticks cancelled it 47-63 times a run before 8372a37; the give-way then asked 48-64
    # times in 52 s instead of 15).
    assert not [t for t, k in so_ev + gw_ev if k == "clock_step"], so_ev + gw_ev
    trace = _trace(run_dir)
    assert trace[-1]["t"] > 50.0
    d = [r["d_m"] for r in trace if r["t"] >= 0.0]
    metrics = analyze(run_dir)
    assert metrics.summary_consistent, metrics.checks
    # The band on the emulator's truth. s_min holds outright. s_max holds as the method
    # guarantees it: up to the agents' tracking errors beyond their declared bounds, which
    # the margins assumed (the known limit above). CI of f380d2c: 13.02 m of 13 with the
    # article's flow and no change at the second swerve; a loaded run here had 0.389 m of
    # tracking error against 0.2 declared.
    beyond = sum(max(0.0, metrics.tracking[a]["max_m"] - metrics.tracking[a]["bound_m"])
                 for a in ("stand_on", "give_way"))
    assert summary["s_min_m"] <= min(d), min(d)
    assert max(d) <= summary["s_max_m"] + beyond, (max(d), beyond)
    # The command line reads the same folder (docs/deploy.md section 6).
    res = subprocess.run([sys.executable, "-m", "offboard.cli", "analyze", str(run_dir)],
                         capture_output=True, text=True, cwd=REPO, timeout=120)
    assert res.returncode == 0, res.stderr


@pytest.mark.slow
@pytest.mark.bench
def test_a_bench_run_that_breaks_the_band_fails_with_the_reason(tmp_path):
    """The bench judges its own run: s_max 6 m with the agents starting 6.52 m apart."""
    from test_scenario_checks import relay_with

    scenario = relay_with(tmp_path, "s_max_m = 13.0", "s_max_m = 6.0", "tight.toml")
    base = free_bench_base()
    run_dir = tmp_path / "run"
    res = subprocess.run(
        [sys.executable, "-m", "offboard.cli", "bench", str(scenario), "--out", str(run_dir),
         "--duration", str(MISSION_S), "--preflight", str(PREFLIGHT_S), "--no-plots",
         "--mavlink-base-port", str(base), "--radio-base-port", str(base + 2)],
        capture_output=True, text=True, cwd=REPO, timeout=180)
    assert res.returncode == 1, res.stdout + res.stderr
    verdict = res.stdout.strip().splitlines()[-1]
    assert verdict.startswith("verdict: FAIL: ") and "s_max_kept" in verdict, res.stdout
    assert "s_min_kept" not in verdict, verdict
    # `giveway accept` reads the same folder the same way.
    acc = subprocess.run([sys.executable, "-m", "offboard.cli", "accept", str(run_dir)],
                         capture_output=True, text=True, cwd=REPO, timeout=120)
    assert acc.returncode == 1 and "verdict: FAIL" in acc.stdout
    _no_children_left(run_dir, base)


@pytest.mark.slow
@pytest.mark.bench
def test_killing_the_stand_on_leaves_the_give_way_safe(tmp_path):
    """SIGKILL the stand-on's onboard process during its swerve into the give-way's lane
    (tests/data/kill_cut_in.toml): its vehicle brakes into a hold on that lane, 6 m ahead of
    the give-way. The give-way must notice the silence and switch to its verified
    contingency; the true distance (emulator trace) must stay above s_min. With the reactive
    change disabled the give-way flies on into the held stand-on: 0.63 m measured."""
    from onboard.logs.flightlog import read_agent_log

    summary, base = _run(tmp_path, str(KILL_SCENARIO), KILL_MISSION_S,
                         kill=("stand_on", KILL_T_S))
    run_dir = tmp_path / "run"
    _no_children_left(run_dir, base)
    assert "onboard_stand_on=-9" in summary["processes"]
    assert "onboard_give_way=0" in summary["processes"]
    gw = read_agent_log(run_dir / "give_way.mcap")
    so = read_agent_log(run_dir / "stand_on.mcap")
    assert gw.lost.complete
    # The killed log reads up to its last closed chunk (at most ~1 s before the kill), and
    # by then the stand-on was on the give-way's lane (y = 4 m).
    assert so.topics["/state"] and so.lost.last_t >= KILL_T_S - 1.5
    assert so.topics["/state"][-1]["p"][1] > 3.0, so.topics["/state"][-1]
    trace = _trace(run_dir)
    # Flown past the moment the give-way would reach the held stand-on (~21 s).
    assert trace[-1]["t"] > KILL_MISSION_S - 1.0
    # Safety from the truth: measured 6.0 m with the contingency, 0.63 m without.
    assert min(r["d_m"] for r in trace if r["t"] >= 0.0) >= summary["s_min_m"]
    ev = [(r["t"], r["type"]) for r in gw.topics["/events"]]
    # After the kill nothing more is received (the last answer in flight aside), and the
    # give-way falls back on its contingency: a reactive change (measured 0.3 s after).
    assert not [t for t, k in ev if k == "reception" and t > KILL_T_S + 0.5], ev
    reactive = [t for t, k in ev if k == "reactive_change" and t > KILL_T_S]
    assert reactive and reactive[0] < KILL_T_S + 3.0, ev
    p = np.array([r["p"] for r in gw.topics["/state"]])
    assert np.all(np.isfinite(p))


@pytest.mark.slow
@pytest.mark.bench
def _sigint_ignored() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def test_ctrl_c_stops_every_part(tmp_path):
    """Started as a script's background job is (SIGINT inherited ignored), the bench still
    stops on SIGINT: it installs its own handler rather than rely on Python's default."""
    base = free_bench_base()
    run_dir = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "offboard.cli", "bench", "relay", "--out", str(run_dir),
         "--mavlink-base-port", str(base), "--radio-base-port", str(base + 2)],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True,
        preexec_fn=_sigint_ignored)
    time.sleep(6.0)
    os.killpg(proc.pid, signal.SIGINT)
    proc.wait(timeout=60)
    _no_children_left(run_dir, base)


@pytest.mark.slow
@pytest.mark.bench
def test_sigkill_of_the_bench_itself_leaves_no_orphans(tmp_path):
    """PR_SET_PDEATHSIG: the kernel SIGTERMs every part when the bench dies uncleanly."""
    base = free_bench_base()
    run_dir = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "offboard.cli", "bench", "relay", "--out", str(run_dir),
         "--mavlink-base-port", str(base), "--radio-base-port", str(base + 2)],
        cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(6.0)
    proc.kill()
    proc.wait(timeout=10)
    # The onboard processes land (here: give up waiting for a vehicle that also went away)
    # within the supervisor's land/heartbeat timeouts.
    deadline = time.monotonic() + 20.0
    while True:
        try:
            _no_children_left(run_dir, base)
            break
        except AssertionError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.5)


def test_emulator_outages_drop_at_their_rate_and_only_inside(tmp_path):
    """The emulator's outage windows on its own: loss 1 drops everything inside, loss 0.5
    half (binomial, 4 sigma), nothing outside; the trace marks each such drop."""
    from sim_bridge.radio.emulator import AgentPort, EmulatorConfig, IdealLink, RadioEmulator

    now = [0.0]
    cfg = EmulatorConfig(
        (AgentPort("a", 1, 0, ("127.0.0.1", 9)), AgentPort("b", 2, 0, ("127.0.0.1", 9))),
        truth_port=0, channel="ideal", out_dir=tmp_path, seed=4,
        outages=((10.0, 20.0, 1.0), (30.0, 40.0, 0.5)), max_in_flight=100_000)
    emu = RadioEmulator(cfg, links=(IdealLink(), IdealLink()), clock=lambda: now[0])
    emu._trace = open(tmp_path / "packets.jsonl", "w")
    n = 2000
    try:
        for i in range(4 * n):
            now[0] = 50.0 * i / (4 * n) + emu._t0
            emu._on_packet(i % 2, b"x")
    finally:
        emu._trace.close()
        emu.close()
    trace = [json.loads(line) for line in (tmp_path / "packets.jsonl").read_text().splitlines()]
    full = [r for r in trace if 10.0 <= r["t"] < 20.0]
    half = [r for r in trace if 30.0 <= r["t"] < 40.0]
    rest = [r for r in trace if not (10.0 <= r["t"] < 20.0 or 30.0 <= r["t"] < 40.0)]
    assert full and all(r["outage"] and not r["delivered"] for r in full)
    assert all(r["delivered"] and not r["outage"] for r in rest)
    lost = sum(r["outage"] for r in half)
    assert abs(lost / len(half) - 0.5) < 4.0 * math.sqrt(0.25 / len(half)), lost
    assert all(r["outage"] != r["delivered"] for r in half)
