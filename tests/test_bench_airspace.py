"""An obstacle scenario through the MAVLink bench (issue 19, item 5): each vehicle's
geofence is the flight volume, and the flown positions keep clear of walls and volume."""

from __future__ import annotations

import pytest
from test_bench import _applied_vehicles, _run

from onboard.config.scenarios import load_scenario
from onboard.logs.flightlog import read_run

pytestmark = [pytest.mark.slow, pytest.mark.bench]

#: corridor: the stand-on's swerve starts at 14 s, the give-way's plan along the wall
#: follows at ~17 s in the lockstep; 22 s fly both. On a loaded bench (beside CI) the answer
#: to the request before the plan's own t_k came late and the give-way escaped, unverified,
#: at 15.05 s: only what holds either way is asserted (walls, volume, s_min).
CORRIDOR_S = 22.0


def test_corridor_on_the_bench_keeps_walls_volume_and_s_min(tmp_path):
    summary, _ = _run(tmp_path, "corridor", duration_s=CORRIDOR_S)
    run_dir = tmp_path / "run"
    assert summary["obstacle_violations"] == 0 and summary["volume_violations"] == 0
    assert summary["violations_min"] == 0 and summary["min_separation_m"] >= 1.5
    space = load_scenario("corridor").airspace
    for role, applied in _applied_vehicles(run_dir).items():
        box = applied["geofence_box_enu_m"]
        assert box[1] == list(space.volume_max_m), role  # the fence is the volume
    # Boxed in from the start (no escape verifies in the corridor), and said so.
    events = [e["type"] for lg in read_run(run_dir).agents.values()
              if lg.has("/events") for e in lg.records("/events")]
    assert "boxed_in" in events
