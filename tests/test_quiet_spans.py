"""Quiet spans (``sim_bridge.quiet_spans``): the lockstep flown span by span equals the
lockstep flown step by step, bit for bit, and the quiet times the spans rest on are sound.

Every shipped scenario is flown both ways (so a new scenario is covered without editing
this file), with wind and gusts, with clock offsets and under both baselines; then, step by
step, every step a unit's or a radio's ``quiet_until`` calls quiet is checked to be so.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from _same import same

import onboard.units.giveway as gw
import sim_bridge.quiet_spans as qs
from onboard.config.scenarios import apply_overrides, load_scenario
from onboard.link.messages import Request
from onboard.runtime.radio import RadioCore
from onboard.units.giveway import GiveWayUnit
from onboard.units.interfaces import LocalState, tracking_error_m
from onboard.units.standon import StandOnUnit
from sim_bridge.lockstep import NoiseStream, run

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = sorted(p.stem for p in (ROOT / "scenarios").glob("*.toml"))


@pytest.fixture
def spans_seen(monkeypatch):
    """The steps flown in spans by the runs of a test."""
    seen = {"steps": 0}
    fly = qs.QuietSpans.fly

    def counting(self, *args):
        done = fly(self, *args)
        seen["steps"] += done
        return done

    monkeypatch.setattr(qs.QuietSpans, "fly", counting)
    return seen


def _both_ways(monkeypatch, *args, **kwargs) -> tuple[dict, dict]:
    with_spans = run(*args, **kwargs)
    with monkeypatch.context() as m:
        m.setattr(qs, "MIN_SPAN_STEPS", 10**9)  # every step the long way
        step_by_step = run(*args, **kwargs)
    for s in (with_spans, step_by_step):
        s.pop("wall_s")
    return with_spans, step_by_step


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_spans_equal_steps_on_every_scenario(scenario, monkeypatch, spans_seen):
    a, b = _both_ways(monkeypatch, scenario, 1)
    assert a == b
    scen = load_scenario(scenario)
    if scen.formation is None and not (scen.standon.limits.planar
                                       or scen.giveway.limits.planar):
        assert spans_seen["steps"] > 0.5 * a["steps"]  # most steps are quiet


def _windy(gust_std_mps: float):
    scen = load_scenario("relay")
    wind = dataclasses.replace(scen.wind, mean_mps=(0.8, -0.5, 0.0),
                               gust_std_mps=gust_std_mps)
    return dataclasses.replace(scen, wind=wind, duration_s=30.0)


@pytest.mark.parametrize("gust_std_mps", [0.0, 0.6])
def test_spans_equal_steps_in_wind(gust_std_mps, monkeypatch, spans_seen):
    a, b = _both_ways(monkeypatch, _windy(gust_std_mps), 4)
    assert a == b
    assert spans_seen["steps"] > 0


@pytest.mark.parametrize("kwargs", [
    {"clock_offsets_s": {"stand_on": 0.0371, "give_way": -0.0123}},
    {"baseline": "periodic"},
    {"baseline": "ideal"},
])
def test_spans_equal_steps_with_offsets_and_baselines(kwargs, monkeypatch):
    scen = dataclasses.replace(load_scenario("relay"), duration_s=30.0)
    a, b = _both_ways(monkeypatch, scen, 2, **kwargs)
    assert a == b


def test_no_spans_with_a_run_folder_or_faults(tmp_path, spans_seen):
    """The logs are per step and faults act per step: those runs take every step."""
    from onboard.config.faults import parse_faults

    scen = dataclasses.replace(load_scenario("relay"), duration_s=5.0)
    run(scen, 1, out_dir=tmp_path / "run")
    run(scen, 1, faults=parse_faults(["radio_blackout:give_way@1:1"]))
    assert spans_seen["steps"] == 0


def _slow_link():
    """The relay on a link slower than its model (the campaign's extra delay and loss):
    scheduled S_S come late or are lost."""
    return apply_overrides(load_scenario("relay"), {"channel.extra_delay_s": 0.18,
                                                     "channel.loss": 0.25})


def test_quiet_until_is_sound(monkeypatch):
    """Flown step by step: each step that a unit's quiet_until (from its state after the
    step before) calls quiet, given its empty inbox and tracking within the bound, is
    quiet: the give-way's quiet step takes it, the stand-on's state and output say nothing
    new, and skip_quiet leaves the state that step left (in an excursion too: the gusts
    push the errors past the bound); and a radio's due() sends nothing and changes nothing
    before its quiet_until."""
    monkeypatch.setattr(qs, "MIN_SPAN_STEPS", 10**9)
    checked = {"give_way": 0, "stand_on": 0, "radio": 0, "excursion": 0}
    # The give-way's quiet steps of two kinds the thresholds must get exactly right: a
    # request due but held back while the scheduled S_S may still come, and an excursion
    # whose largest error has left the window without lowering the margin.
    held = {"request_held": 0, "margin_kept": 0}
    gw_step, so_step, due = GiveWayUnit.step, StandOnUnit.step, RadioCore.due

    def skipped(unit, before, t, local):
        """The state skip_quiet makes of this one step (what a span would leave)."""
        after = unit.state
        unit.state = before
        unit.skip_quiet([t], np.array([local.p_m]), np.array(
            [before.trajectory.flat_outputs(t)[0]]))
        unit.state, state = after, unit.state
        return state

    def gw_checked(self, t, local, inbox):
        until, bound = self.quiet_until()
        before = self.state
        err = tracking_error_m(local, before.trajectory, t)
        quiet = t < until and not inbox and err <= bound and local.compute_delay_s == 0.0
        if quiet:
            assert gw._quiet_step(self.cfg, before, t, local, inbox) is not None, t
        out = gw_step(self, t, local, inbox)
        if quiet:
            assert same(skipped(self, before, t, local), self.state), t
            checked["give_way"] += 1
            checked["excursion"] += bool(before.track_window)
            held["request_held"] += gw._request_due(
                self.cfg, t, before.schedule, before.requests, before.outstanding,
                gw._tau(before.delay), gw._answer_bound(self.cfg, before.delay, before.rtts_s))
            held["margin_kept"] += bool(before.track_window) and (
                t >= before.track_window[0][0] + gw.TRACK_WINDOW_S)
        return out

    def so_checked(self, t, local, inbox):
        until, bound = self.quiet_until()
        before = self.state
        err = tracking_error_m(local, before.trajectory, t)
        out = so_step(self, t, local, inbox)
        if t < until and not inbox and err <= bound:
            assert not out.outbox and not out.events and not out.trajectory_changed, t
            assert same(skipped(self, before, t, local), self.state), t
            checked["stand_on"] += 1
        return out

    def due_checked(self, t):
        quiet = t < self.quiet_until() - qs.QUIET_MARGIN_S
        n = dict(self._n)
        out = due(self, t)
        if quiet:
            assert out == [] and dict(self._n) == n, t
            checked["radio"] += 1
        return out

    monkeypatch.setattr(GiveWayUnit, "step", gw_checked)
    monkeypatch.setattr(StandOnUnit, "step", so_checked)
    monkeypatch.setattr(RadioCore, "due", due_checked)
    run("relay", 5)
    run(_windy(0.6), 6)
    # Scheduled S_S late or lost: the request held back while each may still come.
    run(_slow_link(), 2)
    assert min(checked.values()) > 1000
    assert min(held.values()) > 100, held


def test_noise_stream_is_the_vehicles_own_draws():
    """Blocks hold the numbers one draw of six per step gives, in order, however they are
    read (peeked, taken one by one or many at once)."""
    want = np.random.default_rng(7)
    stream = NoiseStream(np.random.default_rng(7))
    got = [stream.take(1)[0].copy() for _ in range(3)]
    peeked = stream.peek(700).copy()
    got += list(stream.take(700))
    got += [stream.take(1)[0].copy() for _ in range(5)]
    assert np.array_equal(peeked, np.array(got[3:703]))
    assert np.array_equal(np.array(got), np.array([want.standard_normal(6)
                                                   for _ in range(708)]))


def test_span_kernel_stops_at_the_bound():
    """A span whose first step's tracking error is beyond the bound flies nothing and leaves
    both vehicles as they were (the loop then takes the step)."""
    from onboard.trajectories.trajectory import Trajectory
    from sim_bridge.lockstep import QuadrotorVehicle
    from sim_bridge.physics import closed_loop as cl

    scen = load_scenario("relay")
    hover = Trajectory.hover((0.0, 0.0, 2.0), 0.0, 10.0)
    c = [QuadrotorVehicle("px4_sih_quad", hover, scen, 30.0, np.random.default_rng(i), 0)
         .span_consts() for i in range(2)]
    ref = np.zeros((4, 2, 5, 3))
    ref[:, :, 0] = (0.0, 0.0, 2.5)  # 0.5 m from the estimate
    keep = [x.buffer.copy() for x in c]
    n, dt = c[0].physics
    done = cl.span_kernel(c[0].buffer, c[1].buffer, np.zeros((4, 2, 6)), np.arange(4) * 0.004,
                          ref, np.zeros((4, 2, n, 3)), np.zeros(2, dtype=np.int64), n, dt,
                          *(np.stack([getattr(x, f) for x in c]) for f in ("kc",)),
                          np.array([x.sigma for x in c]),
                          *(np.stack([getattr(x, f) for x in c]) for f in ("cs", "vc", "qc")),
                          np.array([0.2, math.inf]), np.empty((4, 2, 3)),
                          np.empty((4, 2, 3)), np.empty((2, cl.BUFFER_SIZE)))
    assert done == 0
    assert all(np.array_equal(x.buffer, k, equal_nan=True) for x, k in zip(c, keep, strict=True))
    ref[:, :, 0] = (0.0, 0.0, 2.0)  # on the estimate: all four steps flown
    assert cl.span_kernel(c[0].buffer, c[1].buffer, np.zeros((4, 2, 6)),
                          np.arange(4) * 0.004, ref, np.zeros((4, 2, n, 3)),
                          np.zeros(2, dtype=np.int64), n, dt,
                          np.stack([x.kc for x in c]), np.array([x.sigma for x in c]),
                          np.stack([x.cs for x in c]), np.stack([x.vc for x in c]),
                          np.stack([x.qc for x in c]), np.array([0.2, 0.2]),
                          np.empty((4, 2, 3)), np.empty((4, 2, 3)),
                          np.empty((2, cl.BUFFER_SIZE))) == 4


def test_held_request_is_quiet_until_the_scheduled_data_is_overdue(monkeypatch):
    """A request due while the scheduled S_S may still come is held back, quietly, until
    that S_S is overdue: from held steps of a slow link's run, with the S_S then never
    coming (empty inboxes, tracking on the plan), every step before quiet_until is quiet,
    the first from it on is not (quiet_until is neither late nor a step early), and the
    request goes out."""
    captured = []
    step = GiveWayUnit.step

    def held(unit: GiveWayUnit, t: float) -> bool:
        b = unit.state
        args = (unit.cfg, t, b.schedule, b.requests, b.outstanding, gw._tau(b.delay),
                gw._answer_bound(unit.cfg, b.delay, b.rtts_s))
        return (b.schedule is not None and gw._request_due(*args)
                and not gw._request_sent(*args, b.armed, b.sample)[0])

    def capture(self, t, local, inbox):
        if len(captured) < 3 and not inbox and held(self, t):
            captured.append((self.cfg, self.state, self._speed_bound))
        return step(self, t, local, inbox)

    monkeypatch.setattr(GiveWayUnit, "step", capture)
    scen = _slow_link()
    run(scen, 2)
    monkeypatch.setattr(GiveWayUnit, "step", step)
    assert len(captured) == 3
    dt = 1.0 / scen.control_hz
    requested = []
    for cfg, state, _ in captured:
        unit = GiveWayUnit(cfg)
        unit.state = state
        until, _ = unit.quiet_until()
        assert until > state.t_step_s + dt  # the hold is quiet, where it was not before
        t = state.t_step_s
        while True:
            t += dt
            traj = unit.state.trajectory
            local = LocalState(traj.flat_outputs(t)[0].copy(), traj.eval(t, 1))
            quiet = gw._quiet_step(cfg, unit.state, t, local, ()) is not None
            out = unit.step(t, local, ())
            if t < until:
                assert quiet and not out.outbox, t
            else:
                assert not quiet, (t, until)
                requested.append(any(isinstance(m, Request) for m in out.outbox))
                break
    assert any(requested)  # the held request went out, the scheduled S_S being overdue


def _campaign_runs():
    """One sampled run of every shipped scenario's own campaign (a new scenario with
    ``[campaign]`` ranges is covered without editing this file), and the relay campaign's
    run 1188, whose spans once skipped the radios' retry-spacing refresh."""
    from onboard.config.scenarios import campaign_ranges

    for name in SCENARIOS:
        ranges = campaign_ranges(load_scenario(name))
        if ranges:
            yield name, 1
    yield "relay", 1188


@pytest.mark.parametrize(("scenario", "index"), list(_campaign_runs()))
def test_spans_equal_steps_on_campaign_runs(scenario, index, monkeypatch):
    """A campaign's runs (sampled loss, bursts, delay, wind, swerve times, path loss)
    flown span by span and step by step give the same summary."""
    from offboard.campaign import CampaignConfig, execute, plan_runs
    from onboard.config.scenarios import campaign_ranges

    scen = load_scenario(scenario)
    config = CampaignConfig(scenario, scen.seed,
                            {k: list(v) for k, v in campaign_ranges(scen).items()},
                            runner_kwargs={"vehicle_model": "quadrotor"})
    spec = plan_runs(config, index + 1)[index]
    with_spans = execute(config, spec)["summary"]
    with monkeypatch.context() as m:
        m.setattr(qs, "MIN_SPAN_STEPS", 10**9)
        step_by_step = execute(config, spec)["summary"]
    for s in (with_spans, step_by_step):
        s.pop("wall_s")
    assert with_spans == step_by_step
