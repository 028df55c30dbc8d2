"""What a run would only find out in flight is refused when the scenario file is loaded.

Each bad file is the shipped relay with one edit; every one of them loaded on the code
before these checks (and failed later, or never).
"""

from __future__ import annotations

import dataclasses
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from onboard.config.scenarios import SCENARIO_DIR, ScenarioError, load_scenario

REPO = Path(__file__).resolve().parent.parent
RELAY = (SCENARIO_DIR / "relay.toml").read_text()
STANDON_LIMITS = "limits = { v_max_mps = 2.1, a_h_max_mps2 = 2.0"
GIVEWAY_LIMITS = "limits = { v_max_mps = 3.15, a_h_max_mps2 = 6.0"
STANDON_START = "waypoints = [[0.0, 0.00, 0.00, 2.00], [2.0, 0.00, 0.00, 2.00], [6.0,"


def relay_with(tmp_path: Path, old: str, new: str, name: str = "bad.toml") -> Path:
    """The shipped relay with ``old`` (which must occur exactly once) replaced by ``new``."""
    assert RELAY.count(old) == 1, old
    path = tmp_path / name
    path.write_text(RELAY.replace(old, new))
    return path


# (edit old -> new, field named, text of the reason)
BAD_FILES = {
    "waypoint_speed": (STANDON_LIMITS, "limits = { v_max_mps = 1.0, a_h_max_mps2 = 2.0",
                       "standon.waypoints", "speed bound"),
    "unknown_override": ('file = "default"\n', 'file = "default"\noverrides = { tx_pwr = 3 }\n',
                         "channel.overrides.tx_pwr", "not a channel parameter"),
    "start_below_s_min": ("s_min_m = 1.5", "s_min_m = 7.0", "giveway.waypoints",
                          "closer than separation s_min_m = 7.0"),
    "giveway_not_faster": (GIVEWAY_LIMITS, "limits = { v_max_mps = 2.1, a_h_max_mps2 = 6.0",
                           "giveway.limits.v_max_mps", "Assumption 1.2"),
    "starts_in_motion": (STANDON_START, "waypoints = [[0.0, 0.00, 0.00, 2.00], [6.0,",
                         "standon.waypoints", "starts in motion"),
    "unjoinable_change": ("t_s = 14.0", "t_s = 10.0", "standon.changes.1",
                          "cannot be joined"),
}


@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_bad_scenario_file_is_refused_at_load_naming_file_and_field(case, tmp_path):
    old, new, field, reason = BAD_FILES[case]
    path = relay_with(tmp_path, old, new)
    with pytest.raises(ScenarioError) as e:
        load_scenario(path)
    assert e.value.field == field, str(e.value)
    assert reason in str(e.value) and str(path) in str(e.value), str(e.value)


def test_shipped_relay_campaign_no_longer_samples_an_unjoinable_first_swerve():
    # With the first swerve at 10 s the second (34 s) cannot be joined: the stand-on flew
    # straight on and the give-way spent 9228 steps beyond s_max. The range starts at 12 s.
    lo, _ = load_scenario("relay").campaign["standon.changes.0.t_s"]
    assert lo >= 12.0


def test_sim_reports_a_bad_scenario_in_one_line_and_exits_2(tmp_path):
    path = relay_with(tmp_path, *BAD_FILES["unknown_override"][:2])
    res = subprocess.run([sys.executable, "-m", "offboard.cli", "sim", str(path), "--out",
                          str(tmp_path / "run"), "--vehicle-model", "kinematic"],
                         capture_output=True, text=True, cwd=REPO, timeout=120)
    assert res.returncode == 2, res.stdout + res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in res.stderr, res.stderr
    assert lines[0].startswith("giveway sim: channel.overrides.tx_pwr:")
    assert str(path) in lines[0]
    assert not (tmp_path / "run").exists()


def test_limit_message_never_prints_two_equal_numbers():
    # A waypoint speed equal to the cap puts the Bezier hull a hair above it: the message
    # used to read "speed bound 2.100 m/s exceeds cap 2.100 m/s".
    from onboard.planning.limits import Limits, check_limits
    from onboard.units.planning_unit import timed_trajectory

    loose = Limits(v_max_mps=10.0, tilt_max_deg=45.0, thrust_min_mps2=1.0,
                   thrust_max_mps2=30.0)
    traj = timed_trajectory([0.0, 2.0, 6.0, 8.0], np.array(
        [[0, 0, 2], [0, 0, 2], [4.2, 0, 2], [4.2, 0, 2]], dtype=float), loose)
    speed = check_limits(traj, loose).speed_max_mps
    tight = dataclasses.replace(loose, v_max_mps=speed - 2e-5)
    rep = check_limits(traj, tight)
    assert not rep.ok
    shown = re.findall(r"(\d+\.\d+) m/s", rep.reason)
    assert len(shown) >= 2 and shown[0] != shown[1], rep.reason


def test_a_change_the_stand_on_cannot_join_is_a_logged_event():
    # Past the load-time check (e.g. a unit built from a Scenario object), the unit must
    # still say so instead of skipping the change.
    from onboard.config.channels import load_channel
    from onboard.units.build import build_units
    from onboard.units.interfaces import LocalState

    scen = load_scenario("relay")
    c0 = dataclasses.replace(scen.standon.changes[0], t_s=10.0)
    standon = dataclasses.replace(scen.standon, changes=(c0,) + scen.standon.changes[1:])
    units = build_units(dataclasses.replace(scen, standon=standon), "event", load_channel(),
                        0.2)
    here = LocalState(np.zeros(3), np.zeros(3))
    types = []
    for t in (0.0, 10.0, 34.0):
        types += [(e.type, e.details.get("t_change_s")) for e in
                  units["stand_on"].step(t, here, []).events]
    assert ("desired_change", 10.0) in types
    assert ("desired_change_refused", 34.0) in types, types
