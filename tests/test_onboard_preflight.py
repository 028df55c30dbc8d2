"""`giveway onboard` says why it stopped before the mission: a real onboard process, once with
no autopilot on its port, once against a real sim_bridge vehicle that refuses to arm.

docs/deploy.md promises a reason line (stderr, so journalctl shows it) and the details in
the run folder's ``/events``; before this the process was silent and its log empty.
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest
from _ports import free_port
from test_runtime import _solo_config
from test_vehicle_mavlink import _M, Client

from onboard.logs.flightlog import read_agent_log
from sim_bridge.vehicle_launcher import start_vehicle

REPO = Path(__file__).resolve().parent.parent
#: The mission starts long after every failure below: they all happen in pre-flight.
EPOCH_AHEAD_S = 120.0


def _onboard(tmp_path: Path, port: int, *extra: str, timeout_s: float) -> tuple:
    cfg = _solo_config(tmp_path, port, duration_s=30.0)
    run_dir = tmp_path / "run"
    res = subprocess.run(
        [sys.executable, "-m", "offboard.cli", "onboard", "--config", str(cfg), "--run-dir",
         str(run_dir), "--epoch", repr(time.time() + EPOCH_AHEAD_S), *extra],
        capture_output=True, text=True, cwd=REPO, timeout=timeout_s)
    return res, run_dir / "solo.mcap"


def _reason_lines(stderr: str) -> list[str]:
    return [line for line in stderr.splitlines() if "stopped in pre-flight" in line]


def _failure_event(log_path: Path) -> dict:
    log = read_agent_log(log_path)
    assert log.lost.complete
    events = [r for r in log.topics["/events"] if r["type"] == "preflight_failed"]
    assert len(events) == 1, log.topics.get("/events")
    return events[0]


def test_no_autopilot_on_the_port_is_reported_on_stderr_and_in_the_log(tmp_path):
    port = free_port()
    res, log_path = _onboard(tmp_path, port, "--connect-timeout", "2", timeout_s=90)
    assert res.returncode == 2, res.stderr
    assert f"waiting for heartbeat on udp://127.0.0.1:{port}" in res.stderr, res.stderr
    lines = _reason_lines(res.stderr)
    assert len(lines) == 1, res.stderr
    assert "failed: no autopilot heartbeat within 2 s" in lines[0] and "exit code 2" in lines[0]
    ev = _failure_event(log_path)
    assert ev["t"] == 0.0 and ev["details"]["phase"] == "failed"
    assert ev["details"]["reason"] == "no autopilot heartbeat within 2 s"
    assert -EPOCH_AHEAD_S < ev["details"]["t_s"] < 0.0
    # How far it got, for the mode timeline: waited for a heartbeat, then failed; written
    # at t = 0 with the pre-flight times in t_s.
    modes = read_agent_log(log_path).topics["/mode"]
    assert [(r["phase"], r["mode"], r["armed"]) for r in modes] == [
        ("wait_heartbeat", None, None), ("failed", None, None)]
    assert all(r["t"] == 0.0 and -EPOCH_AHEAD_S < r["t_s"] < 0.0 for r in modes)


def test_connect_timeout_out_of_range_is_one_line(tmp_path):
    res, _ = _onboard(tmp_path, free_port(), "--connect-timeout", "0", timeout_s=60)
    assert res.returncode == 2
    assert res.stderr.strip() == ("giveway onboard: --connect-timeout must be in [0.5, 600] s, "
                                  "got 0")


@pytest.mark.slow
@pytest.mark.bench
def test_a_vehicle_that_refuses_to_arm_is_reported_with_its_words(tmp_path):
    port = free_port()
    with start_vehicle(1, port) as vehicle:
        # Put the vehicle in AUTO.LAND on the ground, where PX4 denies arming, then hand its
        # MAVLink port to the onboard process.
        client = Client(port)
        try:
            assert client.heartbeat() is not None, vehicle.stderr_text()
            ack = client.command(1, _M.MAV_CMD_DO_SET_MODE,
                                 _M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 6)
            assert ack is not None and ack.result == _M.MAV_RESULT_ACCEPTED
        finally:
            client.close()
        res, log_path = _onboard(tmp_path, port, timeout_s=120)
    assert res.returncode == 2, res.stderr
    lines = _reason_lines(res.stderr)
    assert len(lines) == 1, res.stderr
    assert "failed: not armed within" in lines[0], lines[0]
    assert "(autopilot: 'Arming denied: not in LAND')" in lines[0], lines[0]
    ev = _failure_event(log_path)
    assert ev["details"]["statustext"] == "Arming denied: not in LAND"
    assert "autopilot.arming" in ev["details"]["milestones"]


def test_an_existing_flight_log_is_never_overwritten_without_force(tmp_path):
    cfg = _solo_config(tmp_path, free_port(), duration_s=30.0)
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "solo.mcap").write_bytes(b"yesterday's flight")
    res = subprocess.run([sys.executable, "-m", "offboard.cli", "onboard", "--config", str(cfg),
                          "--run-dir", str(run_dir)], capture_output=True, text=True, cwd=REPO,
                         timeout=60)
    assert res.returncode == 2
    assert res.stderr.strip().splitlines() == [
        f"giveway onboard: {run_dir / 'solo.mcap'} exists (an earlier run); choose another "
        f"--run-dir or pass --force to overwrite it"]
    assert (run_dir / "solo.mcap").read_bytes() == b"yesterday's flight"


def test_check_warns_about_an_origin_50_m_from_the_start_point(tmp_path):
    # docs/deploy.md's give-way example, its home moved 50 m east of its start (0, 6.5).
    import tomllib

    from onboard.config import agent as agent_config
    from onboard.config.keys import generate_psk, write_psk

    doc = (REPO / "docs" / "deploy.md").read_text()
    data = tomllib.loads(doc.split("```toml\n", 1)[1].split("```", 1)[0])
    write_psk(tmp_path / "link.psk", generate_psk())
    data["radio"]["key_file"] = str(tmp_path / "link.psk")
    data["log_dir"] = str(tmp_path / "logs")

    def check(origin):
        data["autopilot"]["origin_enu_m"] = origin
        path = tmp_path / "agent.toml"
        path.write_text(agent_config.dump_agent_config(data))
        return subprocess.run([sys.executable, "-m", "offboard.cli", "onboard", "--config",
                               str(path), "--check"], capture_output=True, text=True,
                              cwd=REPO, timeout=120)

    res = check([50.0, 6.5, 0.0])
    assert res.returncode == 0 and "ok: role give_way" in res.stdout, res.stderr
    warning = [line for line in res.stderr.splitlines() if "warning" in line]
    assert len(warning) == 1, res.stderr
    assert "is 50.0 m (horizontally) from the give_way's start point (0, 6.5)" in warning[0]
    res = check([1.0, 6.0, 0.0])
    assert res.returncode == 0 and "warning" not in res.stderr, res.stderr


def test_control_taken_before_the_mission_is_one_line_and_an_event(tmp_path, capsys):
    # A ground station switches the vehicle to AUTO.LOITER while the agent is in OFFBOARD
    # taking off (t < 0): the core hands off; the shell's report is what the process prints
    # and logs.
    from pymavlink.dialects.v20 import common as mavlink
    from test_runtime import WireHarness, _solo_core

    from onboard.autopilot.supervisor import Phase
    from onboard.logs.flightlog import RunLogger
    from onboard.runtime.process import _exit_code, _report_stop
    from sim_bridge.px4.vehicle import Px4Vehicle

    core, params = _solo_core(t_start=-20.0, duration_s=8.0)
    vehicle = Px4Vehicle(1, params)
    harness = WireHarness(core, vehicle)
    harness.run(-12.0)
    assert core.sup.phase is Phase.OFFBOARD
    gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    cmd = mavlink.MAVLink_command_long_message(1, 1, 176, 0, 1, 4, 3, 0, 0, 0, 0)
    vehicle.receive(mavlink.MAVLink(None).parse_buffer(cmd.pack(gcs))[0], -12.0 - harness.t0)
    out = harness.run(-6.0)
    assert out.phase is Phase.CONTROL_TAKEN and harness.t < 0.0
    code = _exit_code(out.phase, 0, mission_started=False)
    logger = RunLogger(tmp_path, "solo")
    _report_stop("solo", core, harness.t, code, False, logger)
    logger.close()
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(
        "giveway onboard: solo: stopped in pre-flight: control_taken: mode changed to "), err
    assert err[0].endswith("; exit code 3"), err
    ev = _failure_event(tmp_path / "solo.mcap")
    assert ev["details"]["phase"] == "control_taken" and ev["details"]["exit_code"] == 3
