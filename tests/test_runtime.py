"""Tests of the onboard runtime: the agent config, the pure loop core on a simulated
clock, and the real process against sim_bridge vehicles on loopback."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from onboard import agent_config as cfgmod
from onboard import runtime

REPO = Path(__file__).resolve().parent.parent


# ------------------------------------------------------------------------ agent config

@pytest.mark.parametrize("name", ["give_way.toml", "stand_on.toml", "solo_sitl.toml"])
def test_example_configs_load(name):
    cfg = cfgmod.load_agent_config(REPO / "configs" / name)
    assert cfg.role in cfgmod.ROLES and 1 <= cfg.sysid <= 254
    assert (cfg.radio is None) == (cfg.role == "solo")


BASE = {"role": "give_way", "sysid": 2, "scenario": "relay",
        "autopilot": {"url": "udp://:14541"},
        "radio": {"local": "127.0.0.1:15002", "peer": "127.0.0.1:15001", "peer_sysid": 1,
                  "key_file": "k.psk"}}


def _with(path, value):
    data = {k: (dict(v) if isinstance(v, dict) else v) for k, v in BASE.items()}
    *head, last = path.split(".")
    table = data
    for h in head:
        table = table[h]
    if value is None:
        del table[last]
    else:
        table[last] = value
    return data


@pytest.mark.parametrize(("path", "value", "field"), [
    ("role", "leader", "role"),
    ("sysid", 0, "sysid"),
    ("sysid", 255, "sysid"),
    ("sysid", True, "sysid"),
    ("loop_rate_hz", 1000, "loop_rate_hz"),
    ("loop_rate_hz", 10, "loop_rate_hz"),
    ("autopilot.url", "tcp://x:1", "autopilot.url"),
    ("autopilot.origin_enu_m", [0, 0], "autopilot.origin_enu_m"),
    ("autopilot.heartbeat_timeout_s", 0.1, "autopilot.heartbeat_timeout_s"),
    ("radio.peer_sysid", 2, "radio.peer_sysid"),
    ("radio.local", "nohost", "radio.local"),
    ("radio.peer", "h:70000", "radio.peer"),
    ("radio.key_file", None, "radio.key_file"),
    ("scenario", None, "scenario"),
    ("run_epoch_unix_s", 12.0, "run_epoch_unix_s"),
    ("typo_field", 1, "typo_field"),
])
def test_bad_fields_are_named(path, value, field, tmp_path):
    with pytest.raises(cfgmod.ConfigError, match=field.replace(".", r"\.")):
        cfgmod.parse_agent_config(_with(path, value), tmp_path / "a.toml")


def test_relative_paths_resolve_next_to_the_file(tmp_path):
    cfg = cfgmod.parse_agent_config(_with("log_dir", "logs"), tmp_path / "a.toml")
    assert cfg.log_dir == tmp_path / "logs" and cfg.radio.key_file == tmp_path / "k.psk"


def test_dump_round_trips(tmp_path):
    data = _with("autopilot.origin_enu_m", [1.5, -2.0, 0.0])
    path = tmp_path / "a.toml"
    path.write_text(cfgmod.dump_agent_config(data))
    cfg = cfgmod.load_agent_config(path)
    np.testing.assert_array_equal(cfg.autopilot.origin_enu_m, [1.5, -2.0, 0.0])
    assert cfg.radio.peer == ("127.0.0.1", 15001)


def test_solo_must_not_have_a_radio(tmp_path):
    with pytest.raises(cfgmod.ConfigError, match="radio"):
        cfgmod.parse_agent_config(_with("role", "solo"), tmp_path / "a.toml")


def test_syntax_error_names_the_file(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("role = \n")
    with pytest.raises(cfgmod.ConfigError, match="bad.toml"):
        cfgmod.load_agent_config(path)


# ------------------------------------------------------------------------ take-off


def test_takeoff_segment_respects_its_caps():
    p0, p1 = np.zeros(3), np.array([3.0, 4.0, 12.0])
    dur = runtime.takeoff_duration_s(float(np.linalg.norm(p1 - p0)))
    traj = runtime.rest_to_rest(p0, p1, 0.0, dur)
    t = np.linspace(0.0, dur, 2001)
    v = np.linalg.norm(traj.eval(t, 1), axis=1)
    a = np.linalg.norm(traj.eval(t, 2), axis=1)
    # Dense sampling (2001 points) of a smooth degree-9 polynomial: 1e-3 relative margin.
    assert v.max() <= runtime.TAKEOFF_V_MAX_MPS * (1 + 1e-3)
    assert a.max() <= runtime.TAKEOFF_A_MAX_MPS2 * (1 + 1e-3)
    # One of the two caps is active (the duration is the shortest allowed).
    assert max(v.max() / runtime.TAKEOFF_V_MAX_MPS, a.max() / runtime.TAKEOFF_A_MAX_MPS2) > 0.99
    flat = traj.flat_outputs(dur)
    np.testing.assert_allclose(flat[0], p1, atol=1e-9)
    np.testing.assert_allclose(flat[1:], 0.0, atol=1e-9)
