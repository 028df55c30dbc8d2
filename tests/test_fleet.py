"""``giveway fleet``: the fleet file and ``fleet check`` against real sim_bridge vehicles on
loopback, two checks at once as on two companions (docs/deploy.md section 10).

A healthy fleet passes; a wrong PSK on one companion, a clock 0.2 s off (``--clock-offset``)
and a wrong autopilot parameter are each caught, with a line that says which and exit 1.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from _ports import free_port

from offboard.fleet import FleetError, load_fleet, param_verdicts
from onboard.config.keys import write_fleet_keys
from sim_bridge.px4.params import DEPLOY_PARAMS
from sim_bridge.vehicle_launcher import start_vehicle

REPO = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.bench


def _fleet(tmp_path: Path, ap_ports: tuple[int, int], psk_b: Path | None = None) -> Path:
    keys = tmp_path / "keys"
    if not keys.exists():
        write_fleet_keys(keys, [1, 2])
    r = (free_port(), free_port())
    lines = ["format_version = 1", f'psk_file = "{keys / "link.psk"}"',
             "max_clock_offset_s = 0.05"]
    for i, (name, role) in enumerate((("stand_on", "stand_on"), ("give_way", "give_way"))):
        lines += [f"[agents.{name}]", f'role = "{role}"', f"sysid = {i + 1}",
                  f'autopilot_url = "udp://127.0.0.1:{ap_ports[i]}"',
                  f'signing_key_file = "{keys / f"mavlink_{i + 1}.key"}"',
                  f'radio_local = "127.0.0.1:{r[i]}"', f'radio_address = "127.0.0.1:{r[i]}"',
                  'channel = "wifi_a2a"']
        if i == 1 and psk_b is not None:
            lines.append(f'psk_file = "{psk_b}"')
    path = tmp_path / "fleet.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def _vehicle_args(tmp_path: Path, sysid: int, params: dict[str, float]) -> list[str]:
    """A bench vehicle as `giveway bench` starts it: signed, docs/deploy.md's parameters."""
    values = dict(DEPLOY_PARAMS) | params
    return ["--signing-key", str(tmp_path / "keys" / f"mavlink_{sysid}.key"),
            "--require-signing",
            *[a for name, v in values.items() for a in ("--param", f"{name}={v:g}")]]


def _check_both(tmp_path: Path, *, params_b: dict[str, float] | None = None,
                psk_b: Path | None = None, offset_b: float = 0.0, timeout_s: float = 20.0
                ) -> dict[str, tuple]:
    """Two vehicles and both agents' checks at once; (exit code, stdout) per agent."""
    ports = (free_port(), free_port())
    fleet = _fleet(tmp_path, ports, psk_b)
    with start_vehicle(1, ports[0], extra_args=_vehicle_args(tmp_path, 1, {})), \
            start_vehicle(2, ports[1], extra_args=_vehicle_args(tmp_path, 2, params_b or {})):
        procs = {name: subprocess.Popen(
            # python -m offboard.fleet is `giveway fleet` without importing every other
            # subcommand (10 s less per start on a loaded machine).
            [sys.executable, "-m", "offboard.fleet", "check", str(fleet), "--agent",
             name, "--timeout", repr(timeout_s),
             *(["--clock-offset", repr(offset_b)] if name == "give_way" and offset_b else [])],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
            for name in ("stand_on", "give_way")}
        out = {}
        for name, p in procs.items():
            stdout, stderr = p.communicate(timeout=90)
            out[name] = (p.returncode, stdout + stderr)
    return out


def _fails(text: str) -> list[str]:
    return [ln for ln in text.splitlines() if ln.startswith("FAIL")]


def test_a_healthy_fleet_passes_every_check(tmp_path):
    out = _check_both(tmp_path)
    for name, (code, text) in out.items():
        assert code == 0, text
        assert f"fleet check {name}: PASS" in text
        assert "ok: " + name + ": radio: " in text and " answers, round trip p50 " in text
        assert "ok: " + name + ": clock: " in text
        assert "parameter COM_OF_LOSS_T = 0.5" in text and "signed" in text


def test_fleet_check_catches_a_wrong_key(tmp_path):
    other = tmp_path / "other"
    write_fleet_keys(other, [9])  # another fleet's link.psk on the give-way's companion
    out = _check_both(tmp_path, psk_b=other / "link.psk", timeout_s=10.0)
    for code, text in out.values():
        assert code == 1, text
        fails = _fails(text)
        assert len(fails) == 1, text
        assert "radio: no answer from" in fails[0] and "the PSKs differ" in fails[0], fails


def test_fleet_check_catches_a_clock_offset(tmp_path):
    out = _check_both(tmp_path, offset_b=0.2)
    for name, sign in (("stand_on", "+"), ("give_way", "-")):
        code, text = out[name]
        assert code == 1, text
        fails = _fails(text)
        assert len(fails) == 1 and ": clock: " in fails[0], text
        # The peer's clock minus this one's: +200 ms seen from the stand-on.
        ms = float(fails[0].split("clock is ")[1].split(" +- ")[0])
        assert ms == pytest.approx(float(f"{sign}200"), abs=20.0), fails[0]
        assert "synchronise the clocks" in fails[0]


def test_fleet_check_catches_a_wrong_parameter(tmp_path):
    out = _check_both(tmp_path, params_b={"COM_OF_LOSS_T": 2.0})
    assert out["stand_on"][0] == 0, out["stand_on"][1]
    code, text = out["give_way"]
    assert code == 1, text
    assert _fails(text) == ["FAIL: give_way: parameter COM_OF_LOSS_T = 2, required 0.5 "
                            "(offboard loss after 0.5 s)"], text


def test_the_fleet_file_is_checked_field_by_field(tmp_path):
    good = _fleet(tmp_path, (14540, 14541))
    assert [a.name for a in load_fleet(good).agents] == ["stand_on", "give_way"]
    text = good.read_text()
    for old, new, field in (
            ('sysid = 2', 'sysid = 1', "agents.give_way.sysid: both agents have sysid 1"),
            ('channel = "wifi_a2a"\n', 'channel = "nosuch"\n', "agents.stand_on.channel"),
            ("format_version = 1", "format_version = 7", "format_version must be 1"),
            ('role = "give_way"', 'role = "stand_on"', "one role must be stand_on"),
            ("radio_local = \"127.0.0.1:", "radio_local = \"127.0.0.1", "radio_local")):
        bad = tmp_path / "bad.toml"
        bad.write_text(text.replace(old, new, 1))
        with pytest.raises(FleetError, match=field) as exc:
            load_fleet(bad)
        assert str(bad) in str(exc.value) and "\n" not in str(exc.value)
    res = subprocess.run([sys.executable, "-m", "offboard.cli", "fleet", "check", str(bad),
                          "--agent", "stand_on"], capture_output=True, text=True, cwd=REPO)
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1, res.stderr


def test_param_table_verdicts_decode_each_firmware():
    ok = param_verdicts("ardupilot", 2, {"SYSID_THISMAV": 2.0, "GUID_TIMEOUT": 0.5})
    assert all(v for v, _ in ok)
    bad = param_verdicts("px4", 1, {"MAV_SYS_ID": 2.0, "COM_OF_LOSS_T": 0.5,
                                    "COM_OBL_RC_ACT": 5.0, "COM_DISARM_PRFLT": 10.0})
    assert [line for v, line in bad if not v] == [
        "parameter MAV_SYS_ID = 2, required 1 (the agent's sysid)",
        "parameter NAV_DLL_ACT: no answer to PARAM_REQUEST_READ (required 0: no GCS "
        "data-link failsafe on a companion-flown vehicle)"]


def test_fleet_keygen_writes_the_keys_of_the_fleet_file(tmp_path):
    fleet = _fleet(tmp_path, (14540, 14541))
    res = subprocess.run([sys.executable, "-m", "offboard.cli", "fleet", "keygen",
                          str(tmp_path / "k"), "--fleet", str(fleet)], capture_output=True,
                         text=True, cwd=REPO)
    assert res.returncode == 0, res.stderr
    assert sorted(p.name for p in (tmp_path / "k").iterdir()) == [
        "link.psk", "mavlink_1.key", "mavlink_2.key"]
    again = subprocess.run([sys.executable, "-m", "offboard.cli", "fleet", "keygen",
                            str(tmp_path / "k"), "--fleet", str(fleet)], capture_output=True,
                           text=True, cwd=REPO)
    assert again.returncode == 2 and "never overwrites" in again.stderr
