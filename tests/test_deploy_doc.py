"""docs/deploy.md is executed: every command of its ```bash blocks, parsed out of the guide
so an edited guide is what runs, is run here, except those a marker in the guide declares
not runnable on one machine with the reason:

    <!-- not-runnable: COMMAND-PREFIX | REASON -->

The guide's absolute paths are moved into a temporary folder, the benches get free ports, a
15-s pre-flight and (relay) a shorter mission; :data:`SUBSTITUTIONS` lists each change,
and the guide's ``<!-- test-substitutes: ... -->`` markers say so next to the commands.
Config snippets parse.
"""

from __future__ import annotations

import configparser
import os
import re
import shutil
import struct
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from _ports import free_bench_base

from onboard.config import agent as agent_config

REPO = Path(__file__).resolve().parent.parent
DOC = REPO / "docs" / "deploy.md"
FENCE = re.compile(r"^```(\w+)\n(.*?)^```", re.S | re.M)
NOT_RUNNABLE = re.compile(r"<!--\s*not-runnable:\s*(.+?)\s*\|\s*(.+?)\s*-->", re.S)
SUBSTITUTES = re.compile(r"<!--\s*test-substitutes:\s*(.+?)\s*-->", re.S)


def blocks(lang):
    return [body for kind, body in FENCE.findall(DOC.read_text()) if kind == lang]


def commands():
    out = []
    for body in blocks("bash"):
        out += [line.strip() for line in body.splitlines() if line.strip()]
    return out


def not_runnable() -> dict[str, str]:
    """Command prefix -> reason, from the guide's markers."""
    return {prefix: " ".join(reason.split()) for prefix, reason in
            NOT_RUNNABLE.findall(DOC.read_text())}


def _reason(cmd: str) -> str | None:
    hits = [r for prefix, r in not_runnable().items() if cmd.startswith(prefix)]
    assert len(hits) <= 1, f"{cmd!r} matches several not-runnable markers"
    return hits[0] if hits else None


# (what the guide says, what runs here): applied to every runnable command; each must apply
# at least once, so a changed guide command is noticed rather than run unmoved.
SUBSTITUTIONS = (
    ("/opt/giveway/.venv", "{venv}"),
    ("/etc/giveway", "{root}/etc/giveway"),
    ('sudo install -d -m 700 -o "$USER"', "install -d -m 700"),
    ("giveway bench relay --out /tmp/bench-relay",
     "giveway bench relay --out {root}/bench-relay --duration 16 --preflight 15 --no-plots "
     "--mavlink-base-port {base} --radio-base-port {base2}"),
    ("/tmp/bench-relay", "{root}/bench-relay"),
    ("giveway bench acceptance --out /tmp/bench-acceptance",
     "giveway bench acceptance --out {root}/bench-acceptance --preflight 15 --no-plots "
     "--mavlink-base-port {base} --radio-base-port {base2}"),
    ("/tmp/bench-acceptance", "{root}/bench-acceptance"),
    ("giveway sim-bridge --sysid 1 &",
     "giveway sim-bridge --sysid 1 --mavlink udpout:127.0.0.1:{base} &"),
    ("configs/solo_sitl.toml", "{root}/solo_sitl.toml"),
)


def localise(cmd: str, root: Path, base: int = 0) -> tuple[str, set[int]]:
    """The command as run here, and which SUBSTITUTIONS applied."""
    used = set()
    values = {"venv": str(REPO / ".venv"), "root": str(root), "base": base,
              "base2": base + 2}
    for i, (old, new) in enumerate(SUBSTITUTIONS):
        if old in cmd:
            cmd = cmd.replace(old, new.format(**values))
            used.add(i)
    return cmd, used


def _prepare(root: Path, base: int) -> None:
    """Files the commands read: the guide's agent file, the solo example on a free port."""
    cfg_dir = root / "etc/giveway"
    cfg_dir.mkdir(parents=True, exist_ok=True)
    text, _ = localise(blocks("toml")[0], root)
    (cfg_dir / "agent.toml").write_text(
        text.replace("/var/lib/giveway/flight_logs", str(root / "logs")))
    solo = (REPO / "configs" / "solo_sitl.toml").read_text()
    solo = solo.replace('url = "udp://:14540"', f'url = "udp://:{base}"')
    solo = solo.replace('log_dir = "../flight_logs"', f'log_dir = "{root / "logs"}"')
    # the example flies the whole 60-s relay; 6 s show it connects, takes off and lands
    solo = solo.replace('loop_rate_hz = 100', 'loop_rate_hz = 100\nduration_s = 6.0\n'
                        'run_epoch_unix_s = 0.0')
    (root / "solo_sitl.toml").write_text(solo)


def run_block(body: str, root: Path) -> tuple[subprocess.CompletedProcess, set[int], list]:
    """One ```bash block as one script (background jobs are stopped at its end)."""
    base = free_bench_base()
    _prepare(root, base)
    lines, used, skipped = [], set(), []
    for cmd in (ln.strip() for ln in body.splitlines() if ln.strip()):
        if _reason(cmd) is not None:
            skipped.append(cmd)
            continue
        local, u = localise(cmd, root, base)
        lines.append(local)
        used |= u
    script = "set -e\ntrap 'kill $(jobs -p) 2>/dev/null || true' EXIT\n" + "\n".join(lines)
    env = dict(os.environ, PYTHONPATH=str(REPO),
               PATH=f"{REPO / '.venv' / 'bin'}:{os.environ['PATH']}")
    res = subprocess.run(["bash", "-c", script], cwd=REPO, env=env, capture_output=True,
                         text=True, timeout=240)
    return res, used, lines


def _block_ids():
    return [f"block{i}" for i in range(len(blocks("bash")))]


def test_every_not_runnable_marker_names_a_command_and_a_reason():
    cmds = commands()
    for prefix, reason in not_runnable().items():
        assert [c for c in cmds if c.startswith(prefix)], f"marker for no command: {prefix!r}"
        assert len(reason) > 10, (prefix, reason)
    # the guide announces the substitutions next to the commands they change
    assert SUBSTITUTES.search(DOC.read_text())


@pytest.mark.slow
@pytest.mark.bench
def test_every_runnable_command_of_the_guide_runs(tmp_path):
    """Each ```bash block runs as a script, in the guide's order and in one folder (a later
    step uses what an earlier one made, e.g. the key); all substitutions were used."""
    used_all: set[int] = set()
    ran = 0
    root = tmp_path
    for i, body in enumerate(blocks("bash")):
        res, used, lines = run_block(body, root)
        assert res.returncode == 0, f"block {i}: {lines}\n{res.stdout[-3000:]}\n{res.stderr}"
        used_all |= used
        ran += len(lines)
        text = " ".join(lines)
        if "load_psk" in text:
            assert "key ok" in res.stdout
            assert (root / "etc/giveway/link.psk").stat().st_mode & 0o077 == 0
        if "--check" in text:
            assert "ok: role give_way" in res.stdout
        if "bench relay" in text:
            assert "violations_min: 0" in res.stdout and (root / "bench-relay/summary.json"
                                                          ).exists()
        if "solo_sitl" in text:
            assert list((root / "logs").rglob("*.mcap")), res.stdout
    assert used_all == set(range(len(SUBSTITUTIONS))), (
        f"substitutions that matched no command of the guide: "
        f"{[SUBSTITUTIONS[i][0] for i in set(range(len(SUBSTITUTIONS))) - used_all]}")
    assert ran == len([c for c in commands() if _reason(c) is None]) > 0


def test_key_generation_refuses_to_overwrite(tmp_path):
    gen = next(c for c in commands() if "giveway keygen" in c)
    mk = next(c for c in commands() if c.startswith("sudo install"))
    env = dict(os.environ, PYTHONPATH=str(REPO))

    def sh(cmd):
        return subprocess.run(localise(cmd, tmp_path)[0], shell=True, cwd=REPO, env=env,
                              capture_output=True, text=True, timeout=120)
    assert sh(mk).returncode == 0
    assert sh(gen).returncode == 0
    assert sh(gen).returncode != 0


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
    check = next(c for c in commands() if c.endswith("--check"))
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


# ArduCopter parameters section 9 sets that the bench vehicle does not model (serial ports
# and the RC failsafe belong to the hardware); all others must exist on it.
ARDUPILOT_HARDWARE_PARAMS = {"SERIAL2_PROTOCOL", "SERIAL2_BAUD", "FS_THR_ENABLE"}


def test_ardupilot_parameters_take_effect_on_the_sim_arducopter_c_cast():
    """Section 9's ``param set`` lines, sent as PARAM_SET with the value cast to float (as
    ArduPilot wants), are echoed with the value by sim_bridge's ArduCopter; GUID_OPTIONS 8
    makes its attitude thrust a thrust."""
    from pymavlink.dialects.v20 import common as mavlink

    from onboard.config.vehicles import load_vehicle
    from sim_bridge.ardupilot.vehicle import CopterVehicle

    vehicle = CopterVehicle(1, load_vehicle("crazyflie"))
    gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    lines = [line.split() for body in blocks("ardupilot") for line in body.splitlines()
             if line.strip()]
    assert lines
    checked = 0
    for words in lines:
        assert words[:2] == ["param", "set"] and len(words) == 4, words
        name, value = words[2], float(words[3])
        if name in ARDUPILOT_HARDWARE_PARAMS:
            continue
        ptype = vehicle.store.defs[vehicle.store.index(name)].param_type
        msg = mavlink.MAVLink_param_set_message(1, 1, name.encode(), value, ptype)
        parsed = mavlink.MAVLink(None).parse_buffer(msg.pack(gcs))[0]
        echo = [r for r in vehicle.receive(parsed, 1.0) if r.get_type() == "PARAM_VALUE"]
        assert echo and echo[0].param_value == pytest.approx(value, rel=1e-6), name
        checked += 1
    assert checked >= 6 and vehicle.thrust_is_thrust
