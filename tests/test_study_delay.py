"""``scenarios/study_delay.toml``: Chapter 11's delays against distance with the estimator
in the loop (issue 15, replacing a fixed +0.2 s outside the channel model). The logged delay
bound follows the distance, the give-way asks earlier where it is long, s_min holds."""

from __future__ import annotations

import math

import pytest

from onboard.logs.flightlog import read_agent_log
from sim_bridge.lockstep import run

pytestmark = pytest.mark.slow  # one 60-s kinematic run


@pytest.fixture(scope="module")
def flown(tmp_path_factory):
    out = tmp_path_factory.mktemp("study_delay")
    summary = run("study_delay", out_dir=out, vehicle_model="kinematic")
    return summary, read_agent_log(out / "give_way.mcap")


def test_no_delay_is_added_outside_the_channel_model():
    from onboard.config.scenarios import load_scenario

    ch = load_scenario("study_delay").channel
    assert ch.extra_delay_s == 0.0 and ch.overrides["path_loss_excess_db"] > 0.0


def test_the_logged_bound_follows_the_distance(flown):
    _, gw = flown
    delay = gw.topics["/delay"]
    tau = [math.inf if r["tau_max_s"] is None else r["tau_max_s"] for r in delay]
    assert max(tau) >= 3.0 * min(tau)
    near = [t for t, r in zip(tau, delay, strict=True) if r["distance_m"] < 7.0]
    far = [t for t, r in zip(tau, delay, strict=True) if r["distance_m"] > 10.0]
    assert near and far and min(far) > max(near)


def test_the_give_way_requests_earlier_where_the_bound_is_long(flown):
    summary, gw = flown
    req = [r for r in gw.topics["/events"] if r["type"] == "request"]
    leads = sorted(r["details"]["lead_s"] for r in req)
    assert leads and leads[-1] > 2.0 * leads[0]
    assert summary["violations_min"] == 0
