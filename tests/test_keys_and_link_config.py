"""`giveway keygen`, key-file permissions, and the config rules of issue 13: signing required
on network autopilot links unless `insecure`, `mission_id` and `max_clock_offset_s`."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from onboard.config import agent as cfgmod
from onboard.config.keys import KeyFileError, load_psk

REPO = Path(__file__).resolve().parent.parent


def giveway(*args: str, cwd: Path = REPO) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "offboard.cli", *args], capture_output=True,
                          text=True, cwd=cwd, timeout=60)


def test_keygen_writes_the_fleet_keys_mode_0600_and_never_overwrites(tmp_path):
    out = tmp_path / "fleet"
    res = giveway("keygen", str(out), "--sysids", "1,2")
    assert res.returncode == 0, res.stderr
    names = sorted(p.name for p in out.iterdir())
    assert names == ["link.psk", "mavlink_1.key", "mavlink_2.key"]
    assert out.stat().st_mode & 0o777 == 0o700
    keys = {load_psk(out / n) for n in names}  # each loads: the checks of the flight code
    assert len(keys) == 3  # independent keys
    assert all((out / n).stat().st_mode & 0o777 == 0o600 for n in names)
    before = (out / "link.psk").read_bytes()
    again = giveway("keygen", str(out))
    assert again.returncode == 2 and "never overwrites" in again.stderr
    assert "Traceback" not in again.stderr and len(again.stderr.strip().splitlines()) == 1
    assert (out / "link.psk").read_bytes() == before


@pytest.mark.parametrize("sysids", ["0,1", "1,1", "a", ""])
def test_keygen_refuses_bad_sysids_in_one_line(tmp_path, sysids):
    res = giveway("keygen", str(tmp_path / "k"), "--sysids", sysids)
    assert res.returncode == 2 and "--sysids" in res.stderr and "Traceback" not in res.stderr
    assert not (tmp_path / "k").exists()


def _config(tmp_path: Path, signing_key: Path, psk: Path) -> Path:
    path = tmp_path / "give_way.toml"
    path.write_text(cfgmod.dump_agent_config({
        "role": "give_way", "sysid": 2, "scenario": "relay", "vehicle": "crazyflie",
        "autopilot": {"url": "udp://127.0.0.1:14541", "signing_key_file": str(signing_key)},
        "radio": {"local": "127.0.0.1:15002", "peer": "127.0.0.1:15001", "peer_sysid": 1,
                  "key_file": str(psk)}}))
    return path


@pytest.mark.parametrize("which", ["mavlink_2.key", "link.psk"])
def test_a_key_file_others_can_read_stops_the_onboard_process_with_one_line(tmp_path, which):
    assert giveway("keygen", str(tmp_path / "k")).returncode == 0
    cfg = _config(tmp_path, tmp_path / "k" / "mavlink_2.key", tmp_path / "k" / "link.psk")
    assert giveway("onboard", "--config", str(cfg), "--check").returncode == 0
    os.chmod(tmp_path / "k" / which, 0o644)
    res = giveway("onboard", "--config", str(cfg), "--check")
    assert res.returncode == 2 and "Traceback" not in res.stderr
    line, = res.stderr.strip().splitlines()
    assert which in line and "chmod 600" in line
    with pytest.raises(KeyFileError, match="chmod 600"):
        load_psk(tmp_path / "k" / which)


BASE = {"role": "give_way", "sysid": 2, "scenario": "relay",
        "autopilot": {"url": "udp://:14541"},
        "radio": {"local": "127.0.0.1:15002", "peer": "127.0.0.1:15001", "peer_sysid": 1,
                  "key_file": "k.psk"}}


def _parse(tmp_path: Path, autopilot: dict | None = None, radio: dict | None = None,
           **top) -> cfgmod.AgentConfig:
    data = {**BASE, **top, "autopilot": {**BASE["autopilot"], **(autopilot or {})},
            "radio": {**BASE["radio"], **(radio or {})}}
    return cfgmod.parse_agent_config(data, tmp_path / "a.toml")


@pytest.mark.parametrize("url", ["udp://:14541", "udpin://0.0.0.0:14541",
                                 "udpout://10.0.0.2:14580"])
def test_network_autopilot_link_needs_a_signing_key_or_insecure(tmp_path, url):
    with pytest.raises(cfgmod.ConfigError, match=r"autopilot\.signing_key_file is required"):
        _parse(tmp_path, {"url": url})
    assert _parse(tmp_path, {"url": url, "insecure": True}).autopilot.insecure
    signed = _parse(tmp_path, {"url": url, "signing_key_file": "ap.key"})
    assert signed.autopilot.signing_key_file == tmp_path / "ap.key"


def test_serial_autopilot_link_stays_unsigned_by_choice(tmp_path):
    cfg = _parse(tmp_path, {"url": "serial:///dev/ttyAMA0:921600"})
    assert cfg.autopilot.signing_key_file is None and not cfg.autopilot.insecure


def test_insecure_must_be_a_bool(tmp_path):
    with pytest.raises(cfgmod.ConfigError, match=r"autopilot\.insecure"):
        _parse(tmp_path, {"insecure": "yes"})


def test_mission_id_and_max_clock_offset(tmp_path):
    ins = {"insecure": True}
    cfg = _parse(tmp_path, ins)
    assert cfg.mission_id == "relay" and cfg.radio.max_clock_offset_s is None
    assert _parse(tmp_path, ins, run_epoch_unix_s=1765630000.0).mission_id == \
        "relay@1765630000.0"
    cfg = _parse(tmp_path, ins, {"mission_id": "flight-42", "max_clock_offset_s": 2.5})
    assert cfg.mission_id == "flight-42" and cfg.radio.max_clock_offset_s == 2.5
    for bad in (-1.0, 7200.0, float("nan")):
        with pytest.raises(cfgmod.ConfigError, match=r"radio\.max_clock_offset_s"):
            _parse(tmp_path, ins, {"max_clock_offset_s": bad})
    with pytest.raises(cfgmod.ConfigError, match=r"radio\.mission_id"):
        _parse(tmp_path, ins, {"mission_id": "x" * 300})
