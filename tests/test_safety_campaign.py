"""Safety campaign: s >= s_min in every run of random scenarios and channels (method.md 6.2).

Each run is the relay with the give-way's lane 3-4.5 m beside the stand-on's and a random
stand-on swerve into it (time, depth and speed), one sampled fault of issue 12 (every kind
of ``onboard.config.faults``, on either agent, in the swerve's first seconds), a random
channel (extra loss up to 50 % in bursts of 1-20 packets, extra delay up to 0.3 s, in half
the runs a blackout over the whole swerve) and the kinematic vehicle model (the reference
plus a seeded tracking error within the controller's bound), 10 s at 25 Hz so that a few
hundred runs fit CI. The full-physics model is exercised by tests/test_lockstep.py.

"""

from __future__ import annotations

import math
import os
import shutil

import numpy as np
import pytest
from _pools import worker_pool
from test_overtake import limit_violations

from offboard.campaign import sampled_faults
from onboard.config.faults import KINDS, parse_fault
from onboard.config.scenarios import ScenarioError, apply_overrides, load_scenario
from sim_bridge.lockstep import run

#: Runs in CI; GIVEWAY_CAMPAIGN_RUNS overrides (benchmarks/bench_lockstep.py runs 1,000).
N_RUNS = int(os.environ.get("GIVEWAY_CAMPAIGN_RUNS", "200"))
DURATION_S = 10.0
CONTROL_HZ = 25
MASTER_SEED = 20261213
#: The faults the campaign samples (offboard.campaign.sampled_faults): every kind, starting
#: within the swerve's first seconds (it starts at 0.5-1.5 s, the closest approach follows).
FAULTS = {"kinds": list(KINDS), "t_window_s": [0.5, 4.0]}


def fault_of(index: int) -> str:
    """The fault spec run ``index`` of the campaign flies."""
    return sampled_faults(FAULTS, MASTER_SEED, index)[0]


def x(t: float) -> float:
    """Along-track position [m] of the relay line at ``t`` (scenarios/relay.toml)."""
    return 0.0 if t <= 2 else 2.5 + 1.25 * (t - 6) if t >= 6 else 2.5 * (t - 2) / 4


def random_scenario(rng: np.random.Generator, base):
    """One random encounter: a swerve of the stand-on into the give-way's lane."""
    y_g = float(rng.uniform(3.0, 4.5))  # the give-way's lane (the stand-on's is y = 0)
    t_sw = float(rng.uniform(0.5, 1.5))  # from rest (the relay starts moving at 2 s)
    depth = y_g + float(rng.uniform(-1.5, 1.0))  # into (or past) the give-way's lane
    # Time to reach it [s]: 0.6-1 m/s sideways. (At 1-1.5 m/s the loader's limit check of
    # issue 11 refused 98 % of the draws, 300 loads and ~50 s per valid encounter: the
    # change's own hull bound exceeded the stand-on's 2.1-m/s cap.)
    ramp = depth / float(rng.uniform(0.6, 1.0))
    t_back = t_sw + 2 * ramp + 3.0
    rows = [[t_sw, x(t_sw), 0.0, 2.0], [t_sw + ramp, x(t_sw + ramp), depth, 2.0],
            [t_sw + ramp + 3.0, x(t_sw + ramp + 3.0), depth, 2.0], [t_back, x(t_back), 0.0, 2.0]]
    # Back on the relay line: its own waypoints (every 4 s) keep the segments short.
    rows += [[t, x(t), 0.0, 2.0] for t in range(10, 47, 4) if t > t_back + 2.0]
    rows += [[50.0, 55.0, 0.0, 2.0], [60.0, 55.0, 0.0, 2.0]]
    loss = float(rng.uniform(0.0, 0.5))
    over = {
        "duration_s": DURATION_S, "control_hz": CONTROL_HZ,
        "channel.loss": loss,
        "channel.burst_len_mean": float(rng.uniform(max(1.0, loss / (1 - loss)), 20.0)),
        "channel.extra_delay_s": float(rng.uniform(0.0, 0.3)),
        "standon.changes": [{"t_s": t_sw, "waypoints": rows}],
        "giveway.waypoints": [[r[0], r[1], y_g, r[3]] for r in base.raw["giveway"]["waypoints"]],
    }
    if rng.uniform() < 0.5:
        # The swerve starts inside a blackout: the give-way learns nothing of the new w_S
        # (not even the stand-on's push) and must rely on P_S and its contingency alone.
        t0 = max(t_sw - float(rng.uniform(0.1, 0.4)), 0.1)
        t1 = t_sw + ramp + float(rng.uniform(0.0, 2.0))  # until after the closest approach
        over["channel.outages"] = [{"t0_s": t0, "t1_s": t1, "loss": 1.0}]
    return apply_overrides(base, over)


def _kept_limits_ok(s) -> bool:
    from onboard.units.build import planning_limits
    from onboard.units.planning_unit import timed_trajectory

    try:
        timed_trajectory(s.standon.changes[0].path.times_s, s.standon.changes[0].path.points_m,
                         planning_limits(s.standon.limits))
    except ValueError:
        return False
    return True


def campaign(n_runs: int, master_seed: int):
    """``n_runs`` valid random encounters: list of (scenario, seed)."""
    base = load_scenario("relay")
    rng = np.random.default_rng(master_seed)
    out = []
    while len(out) < n_runs:
        try:
            scen = random_scenario(rng, base)
        except ScenarioError:
            # The loader refuses a stand-on change that cannot be joined within its limits
            # (issue 11): like a swerve beyond them, that is no encounter.
            continue
        if _kept_limits_ok(scen):  # a swerve beyond the stand-on's own limits is no encounter
            out.append((scen, int(rng.integers(0, 2**31))))
    return out


#: Lowest altitude [m] a vehicle may reach in a run (they fly at 2 m): below it, a vehicle
#: was falling, as the bench's stand-on did on extrapolated telemetry (issue 12).
AIRBORNE_MIN_M = 1.0


def _one(job):
    """``(scen, seed, spec or None, monitors off, model, run folder or None)`` -> the run's
    figures; with a folder, also the limits its adopted trajectories exceed (the folder is
    removed after the check)."""
    scen, seed, spec, off, model, out_dir = job
    s = run(scen, seed, out_dir, vehicle_model=model,
            faults=[parse_fault(spec)] if spec else [], disable_monitors=off)
    over = None
    if out_dir is not None:
        over = [] if "mission_refused" in s else limit_violations(out_dir, scen)
        shutil.rmtree(out_dir)
    return (seed, scen.channel.loss, s["violations_min"], s["min_separation_m"],
            s["unverified_contingencies"], spec, s.get("min_altitude_m", math.inf),
            s.get("mission_refused"), over)


def _fly(jobs, indices=None, off=(), model="kinematic", logs=None):
    """Runs ``indices`` (default all) of ``jobs`` with their sampled faults; ``logs``: a
    folder for their run folders (each checked for its trajectories' limits)."""
    indices = range(len(jobs)) if indices is None else indices
    # Two worker processes (the CI machine has two cores); each run is seeded on its own,
    # so the outcome does not depend on the split.
    with worker_pool() as pool:
        return list(pool.map(_one, [(*jobs[i], fault_of(i), off, model,
                                     None if logs is None else logs / f"run{i}")
                                    for i in indices], chunksize=4))


def _failures(results):
    """What fails the campaign: a loss of s_min, a moment without a verified contingency
    (s_min held by construction, not by luck), a vehicle brought down."""
    return {"s_min": [r for r in results if r[2] != 0],
            "unverified": [r for r in results if r[4] != 0],
            "airborne": [r for r in results if r[6] < AIRBORNE_MIN_M]}


#: Largest share of the campaign's missions the start gate may refuse: a refusal is safe,
#: but a gate that refused most encounters would make the campaign say little (it refuses
#: 21 of 200 here, all with the stand-on's start time known to +-0.17..0.30 s only).
REFUSED_SHARE_MAX = 0.2


@pytest.fixture(scope="module")
def flown(tmp_path_factory):
    """The campaign, flown once for the tests of this module that need all of it, each run
    logged and its adopted trajectories checked against the limits."""
    jobs = campaign(N_RUNS, MASTER_SEED)
    return jobs, _fly(jobs, logs=tmp_path_factory.mktemp("campaign"))


@pytest.mark.slow
def test_s_min_kept_in_every_random_run(flown):
    jobs, results = flown
    failures = _failures(results)
    assert failures["s_min"] == [] and failures["airborne"] == [], failures
    s_min = jobs[0][0].separation.s_min_m
    assert min(r[3] for r in results) >= s_min
    # The campaign must actually have covered the heavy-loss corner it claims to, and
    # every fault kind, in missions that flew.
    started = [r for r in results if r[7] is None]
    assert max(r[1] for r in started) > 0.45
    if N_RUNS >= 100:
        assert {r[5].split(":")[0] for r in started} == set(KINDS)


@pytest.mark.slow
def test_no_adopted_trajectory_exceeds_its_limits_in_any_random_run(flown):
    """The independent check of tests/test_overtake.py (the logged ``/trajectory`` Bézier
    segments' hodographs, evaluated densely where each was in force) on every run."""
    _, results = flown
    assert all(r[8] is not None for r in results)
    bad = [(r[0], r[5], r[8]) for r in results if r[8]]
    assert not bad, bad


@pytest.mark.slow
def test_no_unverified_contingency_in_any_random_run(flown):
    """0 unverified contingencies in the missions that started; the start gate refused the
    rest (``mission_refused``, nothing flown), few of them, and each of those would have
    flown an unverified escape at t = 0 without the gate."""
    jobs, results = flown
    started = [r for r in results if r[7] is None]
    refused = [i for i, r in enumerate(results) if r[7] is not None]
    assert _failures(started)["unverified"] == []
    assert len(refused) <= REFUSED_SHARE_MAX * len(results), (len(refused), len(results))
    assert all("no verified contingency" in results[i][7] for i in refused)
    if refused:
        ungated = _fly(jobs, refused, off=("start_gate",))
        assert all(r[7] is None and r[4] > 0 for r in ungated), ungated


#: Telemetry freezes among the campaign's first 30 runs that start (fault_of(14), fault_of(28);
#: the start gate refuses run 11).
FREEZE_RUNS = (14, 28)


@pytest.mark.slow
def test_with_the_stale_telemetry_monitor_off_the_same_campaign_fails():
    """The campaign's own telemetry-freeze runs on the full quadrotor: kept with the stale
    monitor, failed without it (the freeze extrapolated, thrust cut, the vehicle falls).
    No single monitor off lost s_min in these encounters (the margins of P_S are metres
    here); what fails is the vehicle, as on the bench in issue 12."""
    jobs = campaign(max(FREEZE_RUNS) + 1, MASTER_SEED)
    assert all(fault_of(i).startswith("telemetry_freeze:") for i in FREEZE_RUNS)
    on = _fly(jobs, FREEZE_RUNS, model="quadrotor")
    off = _fly(jobs, FREEZE_RUNS, off=("stale_telemetry",), model="quadrotor")
    assert [r[7] for r in on + off] == [None] * 4  # all flew
    assert _failures(on)["s_min"] == [] and _failures(on)["airborne"] == [], on
    assert _failures(off)["airborne"], off
