"""Compute delay is measured (issue 12, item 5): the p99 of the measured step time enters the
latency of the give-way's request timing, in the onboard runtime and in the lockstep, which
can inject it (``compute_delay`` faults)."""

from __future__ import annotations

import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from onboard.config.channels import load_channel
from onboard.config.faults import parse_fault
from onboard.config.scenarios import apply_overrides, load_scenario
from onboard.runtime.guidance import (
    LocalState,
    SlowGuidance,
    SoloGuidance,
    StepTimes,
    ThreadedGuidance,
)
from onboard.trajectories.trajectory import Trajectory
from onboard.units.build import build_units
from onboard.units.interfaces import LocalState as UnitLocal
from sim_bridge.lockstep import run


def _first_schedule(compute_delay_s: float):
    scen = load_scenario("relay")
    gw = build_units(scen, "event", load_channel(scen.channel.file), 0.2)["give_way"]
    p0 = np.asarray(gw.cfg.desired.eval(0.0), dtype=float)
    gw.step(0.0, UnitLocal(p0, np.zeros(3), compute_delay_s=compute_delay_s), [])
    return gw.state.schedule


def test_the_measured_compute_delay_moves_the_request_earlier():
    base, slow = _first_schedule(0.0), _first_schedule(0.1)
    assert slow.t_event_s == pytest.approx(base.t_event_s)  # t_k is where the sets say
    # The request leaves 0.1 s late and its answer is acted on 0.1 s late: 0.2 s earlier
    # (1e-9: the two schedules are computed with the same floats but for the latency).
    assert base.t_request_s - slow.t_request_s == pytest.approx(0.2, abs=1e-9)
    assert slow.t_request_s > 0.0  # not clamped to "now": the lead is what moved it


def test_step_times_p99_follows_a_slow_spell_within_three_steps():
    steps = StepTimes(window=256)
    for _ in range(200):
        steps.add(0.001)
    assert steps.p99_s() == pytest.approx(0.001)
    for _ in range(3):
        steps.add(0.08)
    assert steps.p99_s() > 0.05  # 3 of 203 samples: above the 99th percentile's rank


@settings(max_examples=200, deadline=None)
@given(window=st.sampled_from([1, 2, 7, 256]),
       times=st.lists(st.one_of(st.just(0.0), st.floats(0.0, 0.5)), min_size=1, max_size=600))
def test_step_times_p99_is_numpys_percentile_to_the_bit(window, times):
    """The sorted window must give np.percentile's value exactly: the golden summaries and
    the request times of the compute_delay faults depend on it."""
    steps, recent = StepTimes(window=window), []
    for v in times:
        steps.add(v)
        recent = (recent + [v])[-window:]
        assert steps.p99_s() == float(np.percentile(recent, 99))


class _Recording(SoloGuidance):
    """The solo guidance, keeping the compute delay each step was given."""

    def __init__(self, traj):
        super().__init__(traj)
        self.seen: list[float] = []

    def step(self, t, local, inbox):
        self.seen.append(local.compute_delay_s)
        return super().step(t, local, inbox)


def test_threaded_guidance_measures_its_steps_and_hands_the_p99_on():
    inner = _Recording(Trajectory.hover(np.zeros(3), 0.0, 10.0))
    # A compute_delay fault of 30 ms from t = 0.05 s (the bench's injection).
    fault = parse_fault("compute_delay:give_way@0.05:10:0.03")
    g = ThreadedGuidance(SlowGuidance(inner, lambda t: fault.amount if fault.active(
        "compute_delay", "give_way", t) else 0.0), budget_s=1.0)
    local = LocalState(0.0, np.zeros(3), np.zeros(3), np.zeros(3), np.array([1.0, 0, 0, 0]))
    for k in range(8):
        g.step(0.01 * k * 10, local, [])
    time.sleep(0.05)
    assert inner.seen[0] == 0.0  # nothing measured before the first step
    # From the fourth slow step on the p99 is the slow step time (sleep >= 30 ms).
    assert inner.seen[-1] >= 0.03
    assert g.step_times.p99_s() >= 0.03


def _short():
    return apply_overrides(load_scenario("acceptance"), {"duration_s": 14.0, "control_hz": 50})


def _answer_bounds(summary_dir):
    from onboard.logs.flightlog import read_run

    gw = read_run(summary_dir).agents["give_way"]
    return [(r["t"], r["details"]["answer_s"]) for r in gw.records("/events")
            if r["type"] == "request"]


def test_lockstep_injects_compute_delay_and_the_request_moves_earlier(tmp_path):
    """100-ms steps from t = 4 s: once the p99 of the last 256 step times has seen them (4
    slow steps, 0.4 s; a request at 4.34 s still left on the bare bound), every request of
    the spell carries twice the step on its answer bound; with the monitor off (the
    mechanism reverted) the first request after that point carries the bare bound."""
    fault = parse_fault("compute_delay:give_way@4:8:0.1")
    run(_short(), 1, tmp_path / "ok", vehicle_model="kinematic")
    for name, off in (("on", ()), ("off", ("compute_delay",))):
        run(_short(), 1, tmp_path / name, vehicle_model="kinematic", faults=[fault],
            disable_monitors=off)
    base = max(a for _, a in _answer_bounds(tmp_path / "ok"))
    # The p99 of 256 step times (virtual index 252.45) is the full step once four slow
    # steps are in the window: three give most of it (a request of the article's flow at
    # 4.46 s carried 2 x 0.098 s), four all of it.
    seen_s = 4.0 + 4 * 0.1 + 0.1  # four slow steps measured, and the step they delay
    on = [(t, a) for t, a in _answer_bounds(tmp_path / "on") if t >= seen_s]
    off = [(t, a) for t, a in _answer_bounds(tmp_path / "off") if t >= seen_s]
    # Twice the 0.1-s step on top of the model's bound (1e-9: float sums of the same terms).
    assert on and all(a >= base + 0.2 - 1e-9 for t, a in on if t < 12.0)
    assert off[0][1] == pytest.approx(base)
