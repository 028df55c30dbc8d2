"""Scenario files: shipped files load, every bad field is rejected by name, overrides work."""

from __future__ import annotations

import math

import pytest

from onboard.config.scenarios import (
    ScenarioError,
    apply_overrides,
    campaign_ranges,
    formation_separation,
    load_scenario,
    scenario_from_dict,
    shipped_scenarios,
)

SHIPPED = ["acceptance", "formation", "relay", "study_delay", "study_infeasible", "study_loss"]


def test_all_shipped_scenarios_load_and_their_campaign_ends_are_valid():
    # Other slices may ship scenarios too (e.g. the bench's acceptance mission): all load.
    assert set(SHIPPED) <= set(shipped_scenarios())
    for name in shipped_scenarios():
        s = load_scenario(name)
        assert s.name == name
        assert s.separation.s_min_m < s.separation.s_max_m
        for key, (lo, hi) in campaign_ranges(s).items():
            for x in (lo, 0.5 * (lo + hi), hi):
                assert apply_overrides(s, {key: x}) is not None


def test_load_by_path_equals_load_by_name(tmp_path):
    from onboard.config.scenarios import SCENARIO_DIR

    a = load_scenario("relay")
    b = load_scenario(SCENARIO_DIR / "relay.toml")
    assert a.raw == b.raw


def test_unknown_name_lists_shipped():
    with pytest.raises(FileNotFoundError, match="relay"):
        load_scenario("no_such_scenario")


def test_formation_band_matches_chord_geometry_less_the_tracking_bounds():
    from onboard.config.vehicles import declared_tracking_bounds_m

    s = load_scenario("formation")
    f = s.formation
    e_s, e_g = declared_tracking_bounds_m(s)
    # Closed form: two points opposite within gamma on a circle of radius r are at least
    # 2 r cos(gamma/2) apart (same height); gamma = 30 deg, r = 2 m. The agents fly within
    # their tracking bounds of such points.
    assert e_s > 0.0 and e_g > 0.0
    assert math.isclose(s.separation.s_min_m, 4.0 * math.cos(math.radians(15.0)) - e_s - e_g,
                        rel_tol=1e-12)
    assert math.isclose(s.separation.s_max_m,
                        math.hypot(4.0, f.z_h_m - f.z_l_m) + e_s + e_g, rel_tol=1e-12)
    assert formation_separation(f, (e_s, e_g)) == s.separation


def test_two_robots_in_formation_keep_the_band_their_phase_implies():
    """formation_robots (one height, 0.05-m bounds): the kinematic run's distance dipped
    to 1.148 m under the bare chord 2 r cos(gamma/2) = 1.159 m with the phase 7 degrees
    off at most, and `giveway accept` said FAIL: s_min_kept. Less both bounds, the band
    holds: what the phase guarantees for positions within their bounds."""
    from sim_bridge.lockstep import run

    s = run("formation_robots", None, vehicle_model="kinematic")
    assert s["violations_phase"] == 0
    assert s["violations_min"] == 0 and s["min_separation_m"] >= s["s_min_m"]


def test_overrides_reach_nested_lists_and_revalidate():
    s = load_scenario("relay")
    s2 = apply_overrides(s, {"wind.mean_mps.0": 0.5, "standon.changes.1.t_s": 35.0})
    assert s2.wind.mean_mps[0] == 0.5
    assert s2.standon.changes[1].t_s == 35.0
    assert s.wind.mean_mps[0] == 0.0  # the original is untouched (frozen)
    with pytest.raises(ScenarioError) as e:
        apply_overrides(s, {"standon.changes.5.t_s": 1.0})
    assert e.value.field == "standon.changes.5.t_s"
    with pytest.raises(ScenarioError, match="no such field"):
        apply_overrides(s, {"nosuch.table.x": 1.0})


# (dotted field, bad value, text the message must contain: the allowed range or rule)
BAD_FIELDS = [
    ("duration_s", -1.0, "(0.0, 3600.0]"),
    ("duration_s", "long", "number"),
    ("control_hz", 300, "divide"),
    ("physics_hz", 50, "[100"),
    ("separation.s_min_m", 0.0, "(0.0"),
    ("separation.s_max_m", 1.0, "(1.5"),
    ("kind", "swarm", "relay"),
    ("seed", -3, "[0"),
    ("standon.limits.v_max_mps", 0.0, "(0.0, 30.0]"),
    ("standon.limits.tilt_max_deg", 75.0, "(0.0, 60.0]"),
    ("standon.limits.a_z_min_mps2", 1.0, "[-9.80665, 0.0]"),
    ("giveway.limits.v_max_mps", 1.0, "standon.limits.v_max_mps"),
    ("standon.waypoints", [[0.0, 0, 0, 2], [0.0, 1, 0, 2]], "strictly increasing"),
    ("standon.waypoints", [[0.0, 0, 0, 2]], ">= 2 rows"),
    ("giveway.waypoints", [[0.0, 0, 0, -1], [5.0, 0, 0, 2]], "z_m"),
    ("standon.waypoints", [[0.0, 0, 0, 2], [4000.0, 0, 0, 2]], "[0.0, 3600.0]"),
    ("standon.changes.0.t_s", 4000.0, "3600.0"),
    ("standon.changes.1.t_s", 5.0, "(14.0"),
    ("channel.loss", 0.99, "[0.0, 0.95]"),
    ("channel.burst_len_mean", 0.5, "[1.0"),
    ("channel.extra_delay_s", 3.0, "[0.0, 2.0]"),
    ("wind.mean_mps", [0.0, 0.0], "3 finite"),
    ("wind.gust_std_mps", -1.0, "[0.0, 10.0]"),
    ("sensors.position_std_m", 2.0, "[0.0, 1.0]"),
    ("tracking_error_m", 11.0, "[0.0, 10.0]"),
    ("campaign.channel.loss", [0.6, 0.1], "lo <= hi"),
    ("campaign.channel.loss", [0.0, 0.99], "invalid scenario"),
    ("bogus_top", 1, "unknown field"),
]


@pytest.mark.parametrize(("field", "value", "text"), BAD_FIELDS)
def test_bad_field_rejected_with_name_and_range(field, value, text):
    s = load_scenario("relay")
    if field.startswith("campaign."):
        raw = dict(s.raw)
        raw["campaign"] = {field.removeprefix("campaign."): value}
        with pytest.raises(ScenarioError) as e:
            scenario_from_dict(raw)
        assert e.value.field == field
    else:
        with pytest.raises(ScenarioError) as e:
            apply_overrides(s, {field: value})
        assert e.value.field.startswith(field.rsplit(".", 1)[0]), (e.value.field, field)
    assert text in str(e.value), str(e.value)


BAD_FORMATION = [
    ("formation.gamma_deg", 0.0, "(0.0, 90.0]"),
    ("formation.z_h_m", 0.5, "(1.0"),
    ("formation.direction", 0, "+1 or -1"),
    ("formation.radius_m", -2.0, "(0.0"),
    ("standon.circle.z_m", 1.3, "z_l_m"),
    ("standon.circle.speed_mps", 1.2, "v_min_mps, v_max_mps"),
    ("standon.changes.0.speed_mps", 2.0, "[0.3, 1.0]"),
    ("standon.changes.1.z_m", 1.2, "z_l_m"),
]


@pytest.mark.parametrize(("field", "value", "text"), BAD_FORMATION)
def test_bad_formation_field_rejected(field, value, text):
    s = load_scenario("formation")
    with pytest.raises(ScenarioError) as e:
        apply_overrides(s, {field: value})
    assert field.rsplit(".", 1)[0] in e.value.field
    assert text in str(e.value), str(e.value)


def test_separation_table_not_allowed_in_formation():
    raw = dict(load_scenario("formation").raw)
    raw["separation"] = {"s_min_m": 1.0, "s_max_m": 2.0}
    with pytest.raises(ScenarioError) as e:
        scenario_from_dict(raw)
    assert e.value.field == "separation"


def test_bad_toml_file_is_reported(tmp_path):
    p = tmp_path / "broken.toml"
    p.write_text("name = \n")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(p)
    p.write_text('name = "x"\nkind = "relay"\n')
    with pytest.raises(ScenarioError, match="duration_s"):
        load_scenario(p)
