"""The shadow of ``w_G,d`` keeps at most ``UPPER_SHADOW_MARGIN_M`` off the band's upper edge.

The shipped relay's second swerve (from 34 s) takes ``w_S`` 13.0096 m from ``w_G,d`` at
42 s, against ``s_max`` = 13 m. With 30 % of the 10-m band kept off the upper edge the
shadow sat 3 m inside it, and the rejoin (one via step) could not fly those 3 m back
sideways: no ``KeepSeparation`` plan passed, and the give-way flew ``w_G,d`` through the
swerve, 194-252 steps beyond ``s_max`` (issue 11). These tests fail with the full share.
"""

from __future__ import annotations

import math

import pytest

import onboard.planning.planner as planner
from onboard.config.channels import load_channel
from onboard.config.scenarios import load_scenario
from onboard.planning.planner import KeepSeparation, plan, shadow_distance_m
from onboard.trajectories.trajectory import distance_extrema
from onboard.units.build import build_units

#: The give-way's state at the first reply after the swerve began (relay, seed 1): on w_G,d.
T0_S = 38.2


def _relay_task():
    scen = load_scenario("relay")
    units = build_units(scen, "event", load_channel(scen.channel.file), 0.2)
    gw, so = units["give_way"].cfg, units["stand_on"].cfg
    other = so.changes[1][1]  # the second swerve's w_S,d, as the stand-on flies it from 38 s
    e = gw.events.own_error_m + gw.standon_error_m + gw.proactive_margin_m
    lo, hi = gw.events.s_min_m + e, gw.events.s_max_m - e
    return gw, other, lo, hi


def test_desired_leaves_the_band_in_the_second_swerve():
    gw, other, lo, hi = _relay_task()
    _, _, d_max, t_max = distance_extrema(gw.desired, other, T0_S, 50.0, 1e-3)
    assert d_max > gw.events.s_max_m and 41.0 < t_max < 43.0  # the conflict these tests are about


def test_keep_separation_finds_a_plan_through_the_second_swerve():
    gw, other, lo, hi = _relay_task()
    traj = gw.planner.keep_separation(T0_S, gw.desired, gw.desired, other, lo, hi, 21.8)
    assert traj is not None
    d_min, _, d_max, _ = distance_extrema(traj, other, T0_S, 60.0, 1e-3)
    assert lo <= d_min and d_max <= hi


def test_the_full_share_off_the_upper_edge_finds_none(monkeypatch):
    gw, other, lo, hi = _relay_task()
    monkeypatch.setattr(planner, "UPPER_SHADOW_MARGIN_M", math.inf)
    res = plan(KeepSeparation(gw.desired.flat_outputs(T0_S), T0_S, gw.desired, other, lo, hi,
                              21.8), gw.planner.limits)
    assert not res.feasible


@pytest.mark.parametrize("dist, want", [(0.0, 2.0 + 3.0), (5.0, 5.0), (20.0, 12.0 - 1.0)])
def test_shadow_distance_margins(dist, want):
    # Band [2, 12]: 30 % (3 m) off the lower edge, at most 1 m off the upper one.
    assert shadow_distance_m(dist, 2.0, 12.0, 0.3) == pytest.approx(want)
