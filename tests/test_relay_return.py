"""The shipped relay keeps its band through both swerves (method-notes 10, 11).

At 30.79 s (seed 1) the give-way escapes (a verified contingency). Before the return into
the band (``KeepSeparation.enter_by_s``) no plan could start outside the band, and it drifted
beyond ``s_max`` for 2337 steps (kinematic; 2348 quadrotor), up to 20.8 m against 13 m.
The return left 252 steps (kinematic; 279 quadrotor) at the stand-on's second swerve, where
``w_S`` comes 13.0096 m from ``w_G,d`` itself: the band projection sat 3 m inside the upper
edge and no plan could rejoin from it. With at most ``UPPER_SHADOW_MARGIN_M`` off that
edge (tests/test_band_shadow.py) the relay stays in the band on both vehicle models.
"""

from __future__ import annotations

import pytest

from sim_bridge.lockstep import run


@pytest.mark.parametrize("vehicle_model", ["kinematic", "quadrotor"])
def test_relay_keeps_the_band_through_both_swerves(vehicle_model):
    s = run("relay", seed=1, vehicle_model=vehicle_model)
    assert s["events"].get("proactive_change", 0) >= 1  # the method acted, not w_G,d alone
    assert s["violations_min"] == 0 and s["unverified_contingencies"] == 0
    assert s["violations_max"] == 0, s["violations_max"]
    assert s["max_separation_m"] <= s["s_max_m"], s["max_separation_m"]
