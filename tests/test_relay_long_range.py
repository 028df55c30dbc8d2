"""``scenarios/relay_long_range.toml``: the relay drifting past the edge of a Wi-Fi air-to-air
link's range. The logged delay bound grows by more than 3x, radio (ARQ) attempts are lost,
the give-way asks earlier, and s_min holds (issue 15's done-when)."""

from __future__ import annotations

import math

import pytest

from onboard.logs.flightlog import read_agent_log
from sim_bridge.lockstep import run

pytestmark = pytest.mark.slow  # one 60-s kinematic run, ~30 s of wall time


@pytest.fixture(scope="module")
def flown(tmp_path_factory):
    out = tmp_path_factory.mktemp("long_range")
    summary = run("relay_long_range", out_dir=out, vehicle_model="kinematic")
    return summary, read_agent_log(out / "give_way.mcap"), read_agent_log(out / "stand_on.mcap")


def test_delay_bound_grows_with_the_distance(flown):
    _, gw, _ = flown
    delay = gw.topics["/delay"]
    tau = [math.inf if r["tau_max_s"] is None else r["tau_max_s"] for r in delay]
    assert max(tau) >= 3.0 * min(tau)
    # ... because the loss rose with the distance it was computed for.
    near = [r["p_loss"] for r in delay if r["distance_m"] < 20.0]
    far = [r["p_loss"] for r in delay if r["distance_m"] > 50.0]
    assert near and far and min(far) > 10.0 * max(near)


def test_radio_attempts_are_lost_far_out(flown):
    _, gw, so = flown
    # Every datagram is sent with the radio's ARQ (acknowledged attempts, up to M): far out
    # some attempts fail. (The stand-on's S_S follows the request within ~10 ms, inside the
    # same fade of the reciprocal channel, so in this seed its attempts all got through.)
    links = gw.topics["/link"] + so.topics["/link"]
    lost = [r for r in links if r["attempts"] > 1 or not r["delivered"]]
    assert lost and all(r["d_m"] > 40.0 for r in lost)


def test_the_give_way_requests_earlier_far_out(flown):
    _, gw, _ = flown
    req = [r for r in gw.topics["/events"] if r["type"] == "request"]
    near = [r["details"]["lead_s"] for r in req if r["t"] < 20.0]
    far = [r["details"]["lead_s"] for r in req if r["t"] > 30.0]
    # The request leads its event time by every try epsilon needs, each 2 tau + latency.
    assert near and far and min(far) > 2.0 * max(near)


def test_separation_holds(flown):
    summary, _, _ = flown
    assert summary["violations_min"] == 0 and summary["violations_max"] == 0
    assert summary["max_separation_m"] > 65.0  # it did fly out to the edge
