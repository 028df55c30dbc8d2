"""The acceptance mission in the lockstep simulator (scenarios/acceptance.toml).

At t = 6 s the stand-on swerves onto the give-way's line; its new desired path alone comes
within ~1.1 m of the give-way's (below s_min), up to the end of the mission: the give-way
must see the conflict in the communicated w_S, change proactively, and keep the band.
"""

from __future__ import annotations

import pytest

from onboard.config.channels import load_channel
from onboard.config.scenarios import load_scenario
from onboard.control.controller import TRACKING_ERROR_BOUND_M
from onboard.trajectories.trajectory import distance_extrema
from onboard.units.build import build_units
from sim_bridge.lockstep import run

#: 10 Hz periodic baseline: one request and one answer per 0.1 s over the 22-s mission.
PERIODIC_MESSAGES_22S = 2 * 10 * 22
#: "Well below" the periodic baseline: at most a quarter of it (the event-based give-way
#: sends 56 messages today; the relay, 60 s long, sends 139).
MESSAGE_SHARE_MAX = 0.25


@pytest.fixture(scope="module")
def summary() -> dict:
    return run("acceptance", vehicle_model="quadrotor")


def test_scenario_is_non_trivial():
    scen = load_scenario("acceptance")
    units = build_units(scen, "event", load_channel(scen.channel.file),
                                 TRACKING_ERROR_BOUND_M, emit_prediction=False)
    t_change, w_s_new = units["stand_on"].cfg.changes[0]
    w_g_d = units["give_way"].cfg.desired
    d_min, _, _, _ = distance_extrema(w_s_new, w_g_d, t_change, scen.duration_s, 1e-3)
    assert d_min < scen.separation.s_min_m


def test_acceptance_keeps_the_band(summary):
    assert summary["violations_min"] == 0
    assert summary["violations_max"] == 0


def test_acceptance_changes_proactively(summary):
    assert summary["events"].get("proactive_change", 0) >= 1


def test_acceptance_messages_well_below_periodic(summary):
    assert summary["messages_total"] <= MESSAGE_SHARE_MAX * PERIODIC_MESSAGES_22S
