"""The bench rehearses flight (issue 13, item 5): its vehicles fly docs/deploy.md's PX4
parameters and sign; the GCS-heartbeat failsafe trigger behaves as PX4's."""

from __future__ import annotations

import math
import re
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from _ports import free_port
from pymavlink.dialects.v20 import common as _M

from offboard import bench
from onboard.config.keys import generate_psk, load_psk, write_psk
from onboard.config.scenarios import load_scenario
from onboard.config.vehicles import load_vehicle
from sim_bridge.px4 import modes as pm
from sim_bridge.px4.params import DEPLOY_PARAMS, unpack_param
from sim_bridge.px4.vehicle import Px4Vehicle
from sim_bridge.vehicle import LinkSpec, MavlinkShell

REPO = Path(__file__).resolve().parent.parent


def test_deploy_params_are_the_deploy_guides():
    # Sections 2-9 are the multicopter's; from section 10 on (fleet, radios, SITL, mocap,
    # rovers) each has its own values.
    text = (REPO / "docs" / "deploy.md").read_text().split("\n## 10. ")[0]
    guide = {m.group(1): float(m.group(2))
             for m in re.finditer(r"^param set (\w+) ([\d.]+)$", text, re.M)}
    assert dict(DEPLOY_PARAMS) == {k: guide[k] for k, _ in DEPLOY_PARAMS}
    assert guide["COM_OF_LOSS_T"] == 0.5 and guide["COM_OBL_RC_ACT"] == 4  # 0.5 s, LAND


def test_bench_vehicle_takes_the_deploy_params_and_signs(tmp_path):
    """The very command line the bench starts: ask the vehicle its parameters over signed
    MAVLink, as a ground station would."""
    key_path = tmp_path / "mavlink.key"
    write_psk(key_path, generate_psk())
    port = free_port()
    ports = bench.BenchPorts((port, free_port()), (0, 0), (0, 0), free_port())
    scenario = load_scenario("relay")
    argv = bench.bench_vehicle_argv(scenario, 1, scenario.standon, ports, 0, key_path)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", port))
    sock.settimeout(0.2)
    gcs = _M.MAVLink(None, srcSystem=200, srcComponent=191)
    gcs.signing.secret_key = load_psk(key_path)
    gcs.signing.sign_outgoing = True
    gcs.signing.timestamp = int((time.time() - 1420070400) * 1e5)
    parser = _M.MAVLink(None)
    proc = subprocess.Popen(argv, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
    try:
        values, end, vehicle_addr = {}, time.monotonic() + 20.0, None
        while len(values) < len(DEPLOY_PARAMS) and time.monotonic() < end:
            if vehicle_addr is not None:
                for name, _ in DEPLOY_PARAMS:
                    frame = _M.MAVLink_param_request_read_message(1, 1, name.encode(), -1)
                    sock.sendto(frame.pack(gcs), vehicle_addr)
            try:
                data, vehicle_addr = sock.recvfrom(65535)
            except TimeoutError:
                continue
            for msg in parser.parse_buffer(data) or []:
                if msg.get_type() == "PARAM_VALUE":
                    values[msg.param_id] = unpack_param(msg.param_value, msg.param_type)
        assert {k: values.get(k) for k, _ in DEPLOY_PARAMS} == dict(DEPLOY_PARAMS)
    finally:
        proc.terminate()
        proc.wait(timeout=10)
        sock.close()


def test_a_bad_param_on_the_vehicle_command_line_is_one_line():
    for arg, what in (("NOPE=1", "NOPE"), ("COM_OF_LOSS_T=99", "COM_OF_LOSS_T"),
                      ("COM_OF_LOSS_T", "NAME=NUMBER")):
        res = subprocess.run([sys.executable, "-m", "offboard.cli", "sim-bridge", "--sysid",
                              "1", "--mavlink", f"udpout:127.0.0.1:{free_port()}",
                              "--param", arg], capture_output=True, text=True, cwd=REPO,
                             timeout=60)
        assert res.returncode == 2 and what in res.stderr and "Traceback" not in res.stderr


def _gcs_heartbeat_frame() -> bytes:
    mav = _M.MAVLink(None, srcSystem=255, srcComponent=190)  # a stranger's GCS, no key
    return _M.MAVLink_heartbeat_message(_M.MAV_TYPE_GCS, 8, 0, 0, 4, 3).pack(mav)


def test_an_unsigned_gcs_heartbeat_arms_the_datalink_trigger_as_in_px4():
    """PX4 accepts HEARTBEAT unsigned even with signing required, and its data-link-loss
    failsafe arms on the first GCS heartbeat: so does the bench vehicle. With the deploy
    guide's parameters (NAV_DLL_ACT 0, PX4's default) the trigger leads nowhere."""
    v = Px4Vehicle(1, load_vehicle("crazyflie"))
    for name, value in DEPLOY_PARAMS:
        v.set_param(name, value)
    shell = MavlinkShell(v, LinkSpec("udpout", "127.0.0.1", 9), bytes(range(32)), True)
    shell.handle_datagram(_gcs_heartbeat_frame(), ("127.0.0.1", 5))
    assert math.isfinite(v.commander.t_gcs_heartbeat_s)  # taken, unsigned, as PX4 does
    assert v.config.datalink_loss_action == 0 and v.config.offboard_loss_timeout_s == 0.5
    armed = pm.transition(v.commander, pm.ArmCommand(True), 0.0, v.config).state
    state, texts = armed, []
    for i in range(int(20.0 / 0.004)):  # 20 s flying after the heartbeat, no GCS again
        tr = pm.transition(state, pm.Tick((0.0, 0.0, 1.0), False), i * 0.004, v.config)
        state, texts = tr.state, texts + [x.text for x in tr.texts]
    assert not state.datalink_lost and not any("Data link" in t for t in texts)
    # A vehicle with NAV_DLL_ACT set (here 3, land) lands COM_DL_LOSS_T after it: PX4 too.
    v.set_param("NAV_DLL_ACT", 3)
    state = armed
    for i in range(int(11.0 / 0.004)):
        state = pm.transition(state, pm.Tick((0.0, 0.0, 1.0), False), i * 0.004, v.config).state
    assert state.datalink_lost and state.mode is pm.FlightMode.LAND


@pytest.mark.parametrize("role", ["stand_on", "give_way"])
def test_bench_configs_sign_with_per_run_keys(tmp_path, role):
    scenario = load_scenario("relay")
    ports = bench.BenchPorts.from_bases(14540, 15100)
    paths = bench.write_configs(tmp_path, "relay", scenario, ports, 1.8e9, 100.0, 5.0)
    text = paths[role].read_text()
    assert f'signing_key_file = "{paths[f"mavlink_{role}"]}"' in text
    assert "insecure" not in text
    other = tmp_path / "again"
    again = bench.write_configs(other, "relay", scenario, ports, 1.8e9, 100.0, 5.0)
    assert load_psk(again[f"mavlink_{role}"]) != load_psk(paths[f"mavlink_{role}"])
