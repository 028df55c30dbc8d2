"""The bench: real processes on loopback (two sim_bridge vehicles, the radio emulator, two
onboard processes), shortened scenario durations so CI stays within its budget."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from offboard import bench

REPO = Path(__file__).resolve().parent.parent

# CI budget: the relay scenario is 60 s; the bench tests fly its first MISSION_S seconds
# (hover, then the start of the eastward leg) after a shortened pre-flight.
MISSION_S = 7.0
PREFLIGHT_S = 15.0  # process start ~8 s on a loaded CI machine + arm + OFFBOARD + take-off
# The relay run the bench judges must reach the first swerve (14 s) and the give-way's
# proactive change: before it the acceptance criterion's method_exercised cannot pass.
RELAY_MISSION_S = 16.0


def _free_base(n: int = 5) -> int:
    """A base port with ``n`` consecutive free UDP ports (the bench checks them again)."""
    for base in range(21000, 60000, 37):
        try:
            bench.check_ports_free(bench.BenchPorts(
                mavlink=(base, base + 1), emulator_in=(base + 2, base + 3),
                radio=(base + 4, base + 5), truth=base + 6))
            return base
        except bench.PortTaken:
            continue
    raise RuntimeError("no free ports")


def _run(tmp_path, **kw):
    base = _free_base()
    summary = bench.run_bench("relay", tmp_path / "run", duration_s=MISSION_S,
                              mavlink_base_port=base, radio_base_port=base + 2,
                              preflight_s=PREFLIGHT_S, echo=lambda *_: None, **kw)
    return summary, base


def _no_children_left(run_dir: Path, base: int) -> None:
    """No process of this run survives: none names the run folder (onboard, emulator) or
    the run's MAVLink port (vehicles) on its command line."""
    out = subprocess.run(["ps", "-eo", "pid,args"], capture_output=True, text=True).stdout
    assert str(run_dir) not in out, out
    assert f"127.0.0.1:{base} " not in out + " " and f"127.0.0.1:{base + 1} " not in out, out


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


@pytest.mark.slow
@pytest.mark.bench
def test_relay_bench_run_keeps_separation_and_writes_the_run_folder(tmp_path):
    """`giveway bench relay` as a user types it (shortened), then its run folder."""
    from offboard.analysis.metrics import analyze
    from onboard.logs.flightlog import read_run

    base = _free_base()
    run_dir = tmp_path / "run"
    res = subprocess.run(
        [sys.executable, "-m", "offboard.cli", "bench", "relay", "--out", str(run_dir),
         "--duration", str(RELAY_MISSION_S), "--preflight", str(PREFLIGHT_S), "--no-plots",
         "--mavlink-base-port", str(base), "--radio-base-port", str(base + 2)],
        capture_output=True, text=True, cwd=REPO, timeout=240)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "violations_min: 0" in res.stdout and "report:" in res.stdout
    # The verdict of `giveway accept` on the same folder, printed by the bench itself.
    assert res.stdout.strip().splitlines()[-1] == "verdict: PASS", res.stdout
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
    metrics = analyze(run_dir)
    assert metrics.summary_consistent, metrics.checks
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
    base = _free_base()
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
    from onboard.logs.flightlog import read_agent_log

    kill_t = 3.0
    summary, base = _run(tmp_path, kill=("stand_on", kill_t))
    run_dir = tmp_path / "run"
    _no_children_left(run_dir, base)
    assert "onboard_stand_on=-9" in summary["processes"]
    assert "onboard_give_way=0" in summary["processes"]
    gw = read_agent_log(run_dir / "give_way.mcap")
    so = read_agent_log(run_dir / "stand_on.mcap")
    assert gw.lost.complete
    # The killed log reads up to its last closed chunk (at most ~1 s before the kill).
    assert so.topics["/state"] and so.lost.last_t >= kill_t - 1.5
    # The give-way noticed the silence and fell back on its contingency.
    types = {r["type"] for r in gw.topics["/events"] if r["t"] > kill_t}
    assert types & {"reactive_change", "request"}, types
    # True separation, from the emulator's trace (its distances come from the vehicles'
    # truth datagrams, not from either agent): never below s_min.
    trace = [json.loads(line) for line in
             (run_dir / "bench" / "packets.jsonl").read_text().splitlines()]
    assert trace and min(r["d_m"] for r in trace) >= summary["s_min_m"]
    p = np.array([r["p"] for r in gw.topics["/state"]])
    assert np.all(np.isfinite(p))


@pytest.mark.slow
@pytest.mark.bench
def test_ctrl_c_stops_every_part(tmp_path):
    base = _free_base()
    run_dir = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "offboard.cli", "bench", "relay", "--out", str(run_dir),
         "--mavlink-base-port", str(base), "--radio-base-port", str(base + 2)],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
    time.sleep(6.0)
    os.killpg(proc.pid, signal.SIGINT)
    proc.wait(timeout=60)
    _no_children_left(run_dir, base)


@pytest.mark.slow
@pytest.mark.bench
def test_sigkill_of_the_bench_itself_leaves_no_orphans(tmp_path):
    """PR_SET_PDEATHSIG: the kernel SIGTERMs every part when the bench dies uncleanly."""
    base = _free_base()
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
