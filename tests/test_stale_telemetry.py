"""Stale telemetry (issue 12, item 3): the onboard loop against the software PX4 with the
vehicle's LOCAL_POSITION_NED withheld for a while (the vehicle flies on).

While the last position is older than ``CoreParams.stale_after_s`` the loop flies level at
hover thrust instead of tracking an extrapolated state, says so with a ``telemetry_stale``
event, and resumes tracking (``telemetry_fresh``) when positions come again.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from test_runtime import HOVER_TOL_M, WireHarness, _solo_core

from onboard.runtime.guidance import SoloGuidance
from onboard.runtime.loop import CoreParams, rest_to_rest
from onboard.trajectories.trajectory import Trajectory

FREEZE_S = (3.95, 4.55)  # 0.6 s (the bench criterion's freeze), at the climb's peak acceleration
CLIMB_S = (3.5, 5.0)  # 2 m -> 3.5 m, rest to rest


class FreezingHarness(WireHarness):
    """Drops the vehicle's LOCAL_POSITION_NED on its way to the core during ``FREEZE_S``."""

    def _through(self, msg, tx, rx):
        if (tx is self.to_core and FREEZE_S[0] <= self.t < FREEZE_S[1]
                and msg.get_type() == "LOCAL_POSITION_NED"):
            return []
        return super()._through(msg, tx, rx)


def _fly(stale_after_s: float):
    from sim_bridge.px4.vehicle import Px4Vehicle

    core, params = _solo_core(t_start=-12.0, duration_s=10.0)
    core.params = dataclasses.replace(core.params, stale_after_s=stale_after_s)
    # The freeze comes while the vehicle accelerates upwards (the estimator's acceleration
    # is large: what the bench's stall extrapolated).
    lo, hi = np.array([0.0, 0.0, 2.0]), np.array([0.0, 0.0, 3.5])
    core.guidance = SoloGuidance(Trajectory(
        list(Trajectory.hover(lo, 0.0, CLIMB_S[0]).segments)
        + list(rest_to_rest(lo, hi, *CLIMB_S).segments)
        + list(Trajectory.hover(hi, CLIMB_S[1], 10.0).segments)))
    vehicle = Px4Vehicle(1, params)
    harness = FreezingHarness(core, vehicle)
    alt = []
    harness.run(8.0, on_step=lambda t, out: alt.append((t, vehicle.local_p_m()[2])))
    return harness, core, np.array(alt)


def test_a_telemetry_freeze_is_flown_level_at_hover_thrust_and_recovered():
    harness, core, alt = _fly(CoreParams.__dataclass_fields__["stale_after_s"].default)
    records = [r for _, o in harness.outputs for r in o.records]
    events = [(r.t, r.fields["type"], r.fields["details"]) for r in records
              if r.topic == "/events"]
    stale = [e for e in events if "stale" in e[1]]
    fresh = [e for e in events if e[1] == "telemetry_fresh"]
    assert len(stale) == 1 and len(fresh) == 1
    t_stale, t_fresh = stale[0][0], fresh[0][0]
    # Noticed at the first 10-ms step past the bound after the last fix (before the
    # freeze), recovered with the first new fix.
    assert 0.1 < stale[0][2]["age_s"] <= 0.1 + 0.01 + 1e-9
    assert FREEZE_S[0] < t_stale <= FREEZE_S[0] + 0.1 + 0.01
    assert FREEZE_S[1] <= t_fresh <= FREEZE_S[1] + 0.05
    # Meanwhile: level at hover thrust, and the logged /state is the frozen fix.
    during = [r.fields for r in records if r.topic == "/setpoint" and t_stale <= r.t < t_fresh]
    assert during
    hover = core.tracker.hover_thrust_norm
    assert all(f["thrust_norm"] == pytest.approx(hover) and f["tilt_deg"] == 0.0
               for f in during)
    frozen = [r.fields["p"] for r in records if r.topic == "/state" and t_stale <= r.t < t_fresh]
    assert np.ptp(np.array(frozen), axis=0).max() == 0.0
    # The vehicle stays airborne and is back on its hover point after the freeze.
    assert alt[:, 1][alt[:, 0] > 2.0].min() > 1.5
    late = alt[alt[:, 0] > CLIMB_S[1] + 2.0]
    assert np.abs(late[:, 1] - 3.5).max() < HOVER_TOL_M


def test_without_the_stale_bound_the_freeze_is_extrapolated():
    """The same freeze with the bound switched off (the mechanism reverted): the estimate
    runs away from the frozen fix and the controller cuts the thrust, as on the bench."""
    harness, core, alt = _fly(1e9)
    records = [r for _, o in harness.outputs for r in o.records]
    assert not [r for r in records if r.topic == "/events" and "stale" in r.fields["type"]]
    frz = [r.fields for r in records if FREEZE_S[0] + 0.1 < r.t < FREEZE_S[1]]
    v_est = max(abs(f["v_est"][2]) for f in frz if "v_est" in f)
    thrust = min(f["thrust_norm"] for f in frz if "thrust_norm" in f)
    # The climb peaks at 2.46 m/s (rest-to-rest, 1.5 m in 1.5 s); the bench saw 2.4 m/s
    # extrapolated and thrust cut from 0.76 to 0.06.
    assert v_est > 3.0
    assert thrust < 0.25 * core.tracker.hover_thrust_norm
