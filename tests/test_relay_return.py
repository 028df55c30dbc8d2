"""The shipped relay scenario returns into the band after its escape (method-notes 10, 11).

At 30.79 s (seed 1) the give-way escapes (a verified contingency). Before the return into
the band (``KeepSeparation.enter_by_s``) no plan could start outside the band, and it drifted
beyond ``s_max`` for 2337 steps (kinematic; 2348 quadrotor), up to 20.8 m against 13 m.

What remains (252 steps kinematic, 279 quadrotor, at most 0.112 m, 41.2-43.0 s) is not the
escape: at the stand-on's second swerve ``w_S`` comes 13.0096 m from ``w_G,d`` itself and
``KeepSeparation`` finds no plan from the give-way's state on its way back (the known
study_delay limit of method-notes section 10). The bound below is that, with a margin: at
most 300 steps (1.2 s at 250 Hz) and 0.15 m beyond ``s_max``, an eighth of before.
"""

from __future__ import annotations

import pytest

from sim_bridge.lockstep import run

MAX_STEPS_BEYOND_S_MAX = 300
MAX_EXCESS_M = 0.15


@pytest.mark.parametrize("vehicle_model", ["kinematic", "quadrotor"])
def test_relay_returns_into_the_band_after_its_escape(vehicle_model):
    s = run("relay", seed=1, vehicle_model=vehicle_model)
    assert s["events"].get("reactive_change", 0) >= 1  # the escape this test is about
    assert s["violations_min"] == 0 and s["unverified_contingencies"] == 0
    assert s["violations_max"] <= MAX_STEPS_BEYOND_S_MAX, s["violations_max"]
    assert s["max_separation_m"] <= s["s_max_m"] + MAX_EXCESS_M, s["max_separation_m"]
