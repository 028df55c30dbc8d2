"""docs/deploy.md: every fenced command is run here, checked here, or named with the test
that exercises it (or the reason it cannot run on a CI machine); config snippets parse.

The table below is exhaustive on purpose: a command added to the guide without an entry
fails ``test_every_command_is_accounted_for``.
"""

from __future__ import annotations

import configparser
import os
import re
import shlex
import shutil
import struct
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from onboard.config import agent as agent_config

REPO = Path(__file__).resolve().parent.parent
DOC = REPO / "docs" / "deploy.md"
FENCE = re.compile(r"^```(\w+)\n(.*?)^```", re.S | re.M)


def blocks(lang):
    return [body for kind, body in FENCE.findall(DOC.read_text()) if kind == lang]


def commands():
    out = []
    for body in blocks("bash"):
        out += [line.strip() for line in body.splitlines() if line.strip()]
    return out


# How each command of the guide is exercised. "run": executed below (paths moved into a
# temporary folder); "test:<file>:<code>": a test file that runs the same command, with the
# code fragment that does it; "skip:<reason>".
COMMANDS = {
    "python3 -m venv /opt/giveway/.venv": "skip: .ci/run creates the venv the same way",
    "/opt/giveway/.venv/bin/pip install /path/to/giveway": "skip: .ci/run installs it",
    "/opt/giveway/.venv/bin/giveway onboard --help": "run",
    'sudo install -d -m 700 -o "$USER" /etc/giveway': "run",
    "/opt/giveway/.venv/bin/giveway keygen /etc/giveway --sysids 1,2": "run",
    "/opt/giveway/.venv/bin/python -c \"from onboard.config.keys import load_psk; "
    "load_psk('/etc/giveway/link.psk'); print('key ok')\"": "run",
    "scp -p /etc/giveway/link.psk /etc/giveway/mavlink_2.key pi@10.42.0.2:/etc/giveway/":
        "skip: needs the second companion computer",
    "/opt/giveway/.venv/bin/giveway onboard --config /etc/giveway/agent.toml --check": "run",
    "giveway bench relay --out /tmp/bench-relay": 'test:tests/test_bench.py:"bench", "relay"',
    "giveway analyze /tmp/bench-relay": 'test:tests/test_bench.py:"analyze", str(run_dir)',
    "giveway bench acceptance --out /tmp/bench-acceptance":
        'test:tests/test_acceptance.py:"bench", "acceptance"',
    "giveway accept /tmp/bench-acceptance": 'test:tests/test_acceptance.py:"accept", str(run_dir)',
    "giveway sim-bridge --sysid 1 &": 'test:tests/test_runtime.py:"sim-bridge", "--sysid", "1"',
    "giveway onboard --config configs/solo_sitl.toml":
        'test:tests/test_runtime.py:"configs" / "solo_sitl.toml"',
    "sudo systemctl daemon-reload": "skip: needs root and systemd",
    "sudo systemctl start giveway-onboard": "skip: needs root and systemd",
    "journalctl -u giveway-onboard -f": "skip: needs systemd",
}


def test_every_command_is_accounted_for():
    documented = commands()
    assert set(documented) == set(COMMANDS), (
        f"not in the table: {sorted(set(documented) - set(COMMANDS))}; "
        f"gone from the guide: {sorted(set(COMMANDS) - set(documented))}")


@pytest.mark.parametrize("cmd", [c for c, how in COMMANDS.items() if how.startswith("test:")])
def test_commands_exercised_elsewhere_really_are(cmd):
    _, path, fragment = COMMANDS[cmd].split(":", 2)
    text = (REPO / path).read_text()
    assert fragment in text, f"{path} does not contain {fragment!r}"
    sub = shlex.split(cmd.rstrip("&"))[1]  # the giveway subcommand
    assert f'"{sub}"' in text, f"{path} does not run `giveway {sub}`"


@pytest.fixture
def root(tmp_path):
    """The guide's absolute paths mapped into a temporary tree."""
    return tmp_path


def localise(cmd, root):
    venv = REPO / ".venv"
    cmd = cmd.replace("/opt/giveway/.venv", str(venv)).replace("/etc/giveway",
                                                                  str(root / "etc/giveway"))
    cmd = cmd.replace('sudo install -d -m 700 -o "$USER"', "install -d -m 700")
    return cmd


def run(cmd, root):
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.run(localise(cmd, root), shell=True, cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=120)


def test_key_provisioning_and_config_check_run_as_written(root):
    ran = []
    config_toml = blocks("toml")[0]
    for cmd, how in COMMANDS.items():
        if how != "run":
            continue
        if "--check" in cmd:
            # The guide's agent file, with its key path moved like the commands'.
            cfg = root / "etc/giveway/agent.toml"
            cfg.write_text(localise(config_toml, root).replace(
                "/var/lib/giveway/flight_logs", str(root / "logs")))
        res = run(cmd, root)
        assert res.returncode == 0, f"{cmd}\n{res.stdout}\n{res.stderr}"
        ran.append(cmd)
        if "load_psk" in cmd:
            assert "key ok" in res.stdout
        if "--check" in cmd:
            assert "ok: role give_way" in res.stdout
            assert "warning" not in res.stderr, res.stderr  # the example's origin is right
    assert (root / "etc/giveway/link.psk").stat().st_mode & 0o077 == 0
    for name in ("link.psk", "mavlink_1.key", "mavlink_2.key"):  # giveway keygen's fleet
        assert (root / "etc/giveway" / name).stat().st_mode & 0o077 == 0
    assert len(ran) == sum(how == "run" for how in COMMANDS.values())


def test_key_generation_refuses_to_overwrite(root):
    gen = next(c for c in COMMANDS if "keygen" in c)
    run(next(c for c in COMMANDS if c.startswith("sudo install")), root)
    assert run(gen, root).returncode == 0
    assert run(gen, root).returncode != 0


def test_agent_config_snippet_is_a_valid_config(tmp_path):
    data = tomllib.loads(blocks("toml")[0])
    cfg = agent_config.parse_agent_config(data, tmp_path / "agent.toml")
    assert cfg.role == "give_way" and cfg.radio.peer_sysid == 1
    assert cfg.autopilot.url.startswith("serial://")


# PX4 parameters the guide sets, with the allowed values from the PX4 parameter reference
# (docs.px4.io, "Parameter Reference"; MAV_1_CONFIG 102 = TELEM 2, MAV_1_MODE 2 = Onboard).
PX4_PARAMS = {
    "MAV_1_CONFIG": {0, 101, 102, 103, 104, 201, 202, 203, 300, 301},
    "MAV_1_MODE": set(range(0, 14)),
    "SER_TEL2_BAUD": {0, 50, 75, 110, 134, 150, 200, 300, 600, 1200, 1800, 2400, 4800,
                      9600, 19200, 38400, 57600, 115200, 230400, 460800, 500000, 921600,
                      1000000, 1500000, 2000000, 3000000},
    "COM_OBL_RC_ACT": set(range(0, 8)),
}


def px4_lines():
    return [line.split() for body in blocks("px4") for line in body.splitlines()
            if line.strip()]


def test_px4_console_lines_set_known_parameters_to_allowed_values():
    for words in px4_lines():
        if words == ["reboot"]:
            continue
        assert words[:2] == ["param", "set"] and len(words) == 4, words
        name, value = words[2], float(words[3])
        if name in PX4_PARAMS:
            assert value in PX4_PARAMS[name], f"{name} {value}"
        else:
            assert name in ("COM_OF_LOSS_T", "COM_DISARM_PRFLT") and 0 < value <= 60


def test_failsafe_parameters_take_effect_on_the_sim_vehicle():
    """The offboard-loss parameters the guide sets, sent as PARAM_SET to sim_bridge's
    PX4-like vehicle, are echoed back with the value (the MAVLink parameter protocol)."""
    from pymavlink.dialects.v20 import common as mavlink

    from onboard.config.vehicles import load_vehicle
    from sim_bridge.px4.vehicle import Px4Vehicle

    vehicle = Px4Vehicle(1, load_vehicle("crazyflie"))
    gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    checked = 0
    for words in px4_lines():
        if len(words) != 4 or words[2] not in ("COM_OF_LOSS_T", "COM_OBL_RC_ACT"):
            continue
        name, value = words[2], float(words[3])
        ptype = (mavlink.MAV_PARAM_TYPE_REAL32 if name == "COM_OF_LOSS_T"
                 else mavlink.MAV_PARAM_TYPE_INT32)
        if ptype == mavlink.MAV_PARAM_TYPE_INT32:
            # PX4 packs int32 parameters bytewise into the float field.
            wire = struct.unpack("<f", struct.pack("<i", int(value)))[0]
        else:
            wire = value
        msg = mavlink.MAVLink_param_set_message(1, 1, name.encode(), wire, ptype)
        parsed = mavlink.MAVLink(None).parse_buffer(msg.pack(gcs))[0]
        replies = vehicle.receive(parsed, 1.0)
        echo = [r for r in replies if r.get_type() == "PARAM_VALUE"]
        assert echo and echo[0].param_id.rstrip("\x00") == name
        got = echo[0].param_value
        if ptype == mavlink.MAV_PARAM_TYPE_INT32:
            got = struct.unpack("<i", struct.pack("<f", got))[0]
        assert got == pytest.approx(value, rel=1e-6)
        checked += 1
    assert checked == 2


def test_systemd_unit_is_well_formed_and_runs_the_documented_command():
    unit = configparser.ConfigParser(strict=True, interpolation=None)
    unit.optionxform = str
    unit.read_string(blocks("ini")[0])
    assert set(unit.sections()) == {"Unit", "Service", "Install"}
    # The service runs the config that the guide's --check command validated.
    check = next(c for c in COMMANDS if c.endswith("--check"))
    assert unit["Service"]["ExecStart"] + " --check" == check
    assert unit["Service"]["KillSignal"] == "SIGINT"  # the runtime lands on SIGINT
    if shutil.which("systemd-analyze"):
        path = Path("/tmp") / f"giveway-onboard-{os.getpid()}.service"
        path.write_text(blocks("ini")[0].replace(
            "/opt/giveway/.venv/bin/giveway", sys.executable))
        try:
            res = subprocess.run(["systemd-analyze", "verify", str(path)],
                                 capture_output=True, text=True, timeout=60)
            assert "Unknown" not in res.stderr and "Invalid" not in res.stderr, res.stderr
        finally:
            path.unlink()
