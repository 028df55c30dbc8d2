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


def _acceptance_shadows(t0s):
    """The band projection of the acceptance mission's ``w_G,d`` around the stand-on's
    changed ``w_S`` (from 6 s), from each data time in ``t0s``."""
    scen = load_scenario("acceptance")
    units = build_units(scen, "event", load_channel(scen.channel.file), 0.2)
    gw, so = units["give_way"].cfg, units["stand_on"].cfg
    t_c, changed = so.changes[0]
    other = so.planner.rejoin(t_c, so.desired, changed)  # as the stand-on flies it
    e = gw.events.own_error_m + gw.standon_error_m + gw.proactive_margin_m
    lo, hi = gw.events.s_min_m + e, gw.events.s_max_m - e
    return [gw.planner.band_shadow(t0, gw.desired, other, lo, hi,
                                   min(gw.proactive_horizon_s, other.t1 - t0),
                                   gw.desired.eval(t0)) for t0 in t0s]


def test_a_band_projection_exists_whatever_the_data_time(monkeypatch):
    """Whether the 1-s samples of the projection give a path within the limits depends on
    where they fall (acceptance: from 6.048 s 2.131 m/s against the 2.1-m/s cap, from
    6.008 s within): on the bench a reply 40 ms later left the give-way with no proactive
    plan, chasing its ``t_k`` into an escape (0.243 m of tracking against 0.2). The coarser
    sampling, tried next, gives one from every data time; without it some have none."""
    import onboard.units.planning_unit as pu

    t0s = [6.0 + 0.02 * i for i in range(81)]
    assert all(s is not None for s in _acceptance_shadows(t0s))
    monkeypatch.setattr(pu, "SHADOW_COARSE_STEP_S", pu.SHADOW_STEP_S)
    assert any(s is None for s in _acceptance_shadows(t0s))
