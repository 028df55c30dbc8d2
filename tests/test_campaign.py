"""Monte Carlo campaigns: deterministic plans, resumable results, jobs-independent outcomes."""

from __future__ import annotations

import argparse
import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from offboard import campaign
from offboard.campaign import CampaignConfig, aggregate, plan_runs, read_results, run_campaign
from onboard.config.scenarios import campaign_ranges, load_scenario


def _config(scenario: str = "relay", seed: int = 5) -> CampaignConfig:
    ranges = campaign_ranges(load_scenario(scenario))
    return CampaignConfig(scenario, seed, {k: list(v) for k, v in ranges.items()})


def test_plan_is_pure_and_within_ranges() -> None:
    cfg = _config()
    a, b = plan_runs(cfg, 20), plan_runs(cfg, 20)
    assert a == b
    assert plan_runs(cfg, 5) == a[:5]  # extending a campaign keeps its first runs
    assert [s.seed for s in a] == list(range(5, 25))
    for spec in a:
        for key, value in spec.overrides.items():
            lo, hi = cfg.ranges[key]
            assert lo <= value <= hi
    assert a[0].overrides != a[1].overrides
    assert plan_runs(_config(seed=6), 1)[0].overrides != a[0].overrides


@pytest.mark.parametrize("bad", [0, -1, 2.5])
def test_bad_run_counts_are_rejected(bad) -> None:
    with pytest.raises(ValueError, match="runs must be"):
        plan_runs(_config(), bad)


def test_bad_engine_and_jobs_are_rejected(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="engine"):
        run_campaign(_config(), 1, tmp_path, engine="slurm")
    with pytest.raises(ValueError, match="jobs"):
        run_campaign(_config(), 1, tmp_path, jobs=0)


def test_a_different_campaign_in_the_same_folder_is_refused(tmp_path: Path) -> None:
    campaign._check_config(tmp_path, _config(seed=1))
    campaign._check_config(tmp_path, _config(seed=1))  # same: fine (resume)
    with pytest.raises(ValueError, match="different campaign"):
        campaign._check_config(tmp_path, _config(seed=2))


def test_results_reader_skips_a_line_cut_by_a_kill(tmp_path: Path) -> None:
    good = {"index": 0, "seed": 1, "overrides": {}, "summary": {}, "error": None}
    (tmp_path / "results.jsonl").write_text(json.dumps(good) + "\n" + '{"index": 1, "se')
    assert read_results(tmp_path) == [good]


def test_aggregate_counts_and_bounds() -> None:
    """Aggregation on given records (no simulation): counts, quantiles, Clopper-Pearson."""
    recs = [{"index": i, "seed": i, "overrides": {"channel.loss": i / 10}, "wall_s": 1.0,
             "error": None,
             "summary": {"min_separation_m": 2.0 + i, "violations_min": int(i == 3),
                         "violations_max": 0, "duration_s": 60.0,
                         "messages": {"tx": {"request": 10, "stand_on_data": 9}},
                         "events": {"request": 10}}} for i in range(10)]
    recs.append({"index": 10, "seed": 10, "overrides": {}, "error": "RuntimeError: x",
                 "summary": None, "wall_s": 0.1})
    agg = aggregate(recs)
    assert (agg.runs, agg.failed, agg.runs_violating_min) == (10, 1, 1)
    assert agg.min_separation_m["min"] == 2.0 and agg.min_separation_m["max"] == 11.0
    assert agg.messages_per_run["p50"] == 19 and agg.baseline_messages_per_run == 600.0
    assert agg.events_per_run == {"request": 10.0}
    # Exact binomial: P(X <= 1 | n=10, p) = 0.05 at p = 0.3942 (scipy.stats.binom check).
    from scipy.stats import binom

    assert binom.cdf(1, 10, agg.failure_rate_upper_95) == pytest.approx(0.05, rel=1e-6)
    none_seen = aggregate([r for r in recs if r["index"] != 3 and r["error"] is None])
    assert none_seen.failure_rate_upper_95 == pytest.approx(1 - 0.05 ** (1 / 9))


# ------------------------------------------------------------------ with the simulator


# Campaign machinery, not flight quality, is under test: 10-s relays with the kinematic
# vehicle (about 0.5 cpu-s a run) and the ranges that act within 10 s (channel, wind).
FAST = {"fixed": {"duration_s": 10.0}, "runner_kwargs": {"vehicle_model": "kinematic"}}


def _fast_ranges() -> dict[str, list[float]]:
    return {k: v for k, v in _config().ranges.items() if k.split(".")[0] in ("channel", "wind")}


@pytest.fixture(scope="module")
def short_relay() -> str:
    return "relay"


def _strip_wall(records: list[dict]) -> list[dict]:
    out = []
    for r in records:
        r = dict(r)
        r.pop("wall_s")
        if r["summary"]:
            r["summary"] = {k: v for k, v in r["summary"].items() if k != "wall_s"}
        out.append(r)
    return out


@pytest.mark.slow
def test_same_results_whatever_the_jobs_count_and_resume(short_relay: str, tmp_path: Path):
    cfg = CampaignConfig(short_relay, 11, _fast_ranges(), **FAST)
    one = run_campaign(cfg, 2, tmp_path / "j1", jobs=1, progress=False)
    two = run_campaign(cfg, 2, tmp_path / "j2", jobs=2, progress=False)
    assert all(r["error"] is None for r in one), [r["error"] for r in one]
    assert [r["index"] for r in two] == [0, 1]
    assert _strip_wall(one) == _strip_wall(two)
    assert len({json.dumps(r["summary"]["messages"]) for r in one}) > 1  # runs do differ
    # Resume: a larger campaign in the same folder runs only the new index.
    lines_before = len(read_results(tmp_path / "j1"))
    more = run_campaign(cfg, 3, tmp_path / "j1", jobs=1, progress=False)
    assert len(read_results(tmp_path / "j1")) == lines_before + 1
    assert _strip_wall(more[:2]) == _strip_wall(one)


def test_cli_runs_and_aggregates(short_relay: str, tmp_path: Path, capsys) -> None:
    parser = argparse.ArgumentParser()
    campaign.add_cli(parser.add_subparsers())
    args = parser.parse_args(["campaign", short_relay, "--runs", "2", "--out",
                              str(tmp_path), "--no-progress", "--set", "duration_s=10",
                              "--vehicle-model", "kinematic"])
    assert args.func(args) == 0
    assert "runs (failed) | 2 (0)" in capsys.readouterr().out
    assert (tmp_path / "aggregate.json").exists()
    assert (tmp_path / "min_separation_hist.png").exists()


def test_ray_engine_gives_the_same_results(tmp_path: Path) -> None:
    """``giveway campaign --engine ray`` on a local Ray cluster (``ray.init(num_cpus=2)``:
    ``--jobs 2``) gives the local engine's records, through the command line a user runs:
    full physics (the compiled kernels in Ray's workers), the scenario's own ranges (wind
    on), the same progress bar, and a resume across engines (Ray extends a local campaign
    by its new index only).

    Each engine runs in its own process: Ray leaves threads in the process that started it,
    and a later ``fork`` of that process (the campaign's and the tests' worker pools) can
    inherit one of their locks held and hang.
    """
    import ray  # noqa: F401 (in the test extra: a missing install fails, it is not skipped)

    def campaign_cli(engine: str, out: Path, runs: int) -> tuple[list[dict], str]:
        res = subprocess.run(
            [sys.executable, "-m", "offboard.cli", "campaign", "relay", "--runs", str(runs),
             "--jobs", "2", "--engine", engine, "--seed", "11", "--out", str(out),
             "--set", "duration_s=6", "--vehicle-model", "quadrotor", "--no-plots"],
            capture_output=True, text=True, timeout=600)
        assert res.returncode == 0, res.stdout + res.stderr
        return sorted(read_results(out), key=lambda r: r["index"]), res.stderr

    local, local_err = campaign_cli("local", tmp_path / "l", 3)
    assert [r["error"] for r in local] == [None] * 3
    assert all(r["overrides"]["wind.mean_mps.0"] != 0.0 for r in local)  # wind on
    # Resume across engines: Ray takes over a campaign whose first run the local engine
    # did, and runs the other two only (one Ray start: it is the slow part of this test).
    (tmp_path / "r").mkdir()
    shutil.copy(tmp_path / "l" / "campaign.json", tmp_path / "r")
    first = (tmp_path / "l" / "results.jsonl").read_text().splitlines()
    first = next(line for line in first if json.loads(line)["index"] == 0)
    (tmp_path / "r" / "results.jsonl").write_text(first + "\n")
    ray_, ray_err = campaign_cli("ray", tmp_path / "r", 3)
    assert len(read_results(tmp_path / "r")) == 3
    assert _strip_wall(local) == _strip_wall(ray_)
    # The same progress bar: the resumed one starts at the run already done.
    assert "campaign relay: 100%" in local_err and "3/3" in local_err, local_err
    assert "campaign relay: 100%" in ray_err and "3/3" in ray_err, ray_err
    assert "campaign relay:  33%" in ray_err, ray_err


def test_address_needs_the_ray_engine(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="--engine ray"):
        run_campaign(_config(), 1, tmp_path, address="127.0.0.1:6379")


def test_recheck_flies_finished_runs_again_and_names_those_that_differ(tmp_path: Path):
    """A folder resumed by other code: its finished runs, flown again, must match; a
    summary this code does not reproduce is named (here one edited by hand)."""
    cfg = CampaignConfig("relay", 11, _fast_ranges(), **FAST)
    out = tmp_path / "c"
    run_campaign(cfg, 3, out, jobs=1, progress=False)
    assert campaign.recheck(cfg, out, 3) == (3, [], 0.0)
    lines = (out / campaign.RESULTS_FILE).read_text().splitlines()
    rec = json.loads(lines[1])
    sep = rec["summary"]["min_separation_m"]

    def edited(value) -> campaign.Recheck:
        rec["summary"]["min_separation_m"] = value
        lines[1] = json.dumps(rec)
        (out / campaign.RESULTS_FILE).write_text("\n".join(lines) + "\n")
        return campaign.recheck(cfg, out, 3)

    # A last bit, as another CPU's vector loops round: still refused, but said to be rounding.
    last_bit = edited(float(np.nextafter(sep, np.inf)))
    assert last_bit[:2] == (3, [rec["index"]]) and last_bit.rounding_only
    assert 0 < last_bit.largest_rel_diff <= 2 * np.finfo(float).eps
    wrong = edited(sep + 1e-6)
    assert wrong[:2] == (3, [rec["index"]]) and not wrong.rounding_only
    assert wrong.largest_rel_diff == pytest.approx(1e-6 / (sep + 1e-6))
    assert campaign.recheck(cfg, out, 1, seed=4)[0] == 1
    with pytest.raises(ValueError):
        campaign.recheck(_config(), out, 1)  # another campaign's folder


@pytest.mark.parametrize(("a", "b", "rel"), [
    ({"x": 2.0, "n": [1, 4.0]}, {"x": 2.0, "n": [1, 4.0]}, 0.0),
    ({"x": 2.0, "n": [1, 4.0]}, {"x": 2.0, "n": [1, 5.0]}, 0.2),
    ({"x": 2.0}, {"x": 2.0, "y": 1.0}, math.inf),
    ({"x": [1.0]}, {"x": [1.0, 2.0]}, math.inf),
    ({"x": "a"}, {"x": "b"}, math.inf),
    ({"x": None}, {"x": 0.0}, math.inf),
    ({"x": math.nan}, {"x": 1.0}, math.inf),
])
def test_largest_rel_diff_is_relative_for_numbers_and_infinite_for_anything_else(a, b, rel):
    assert campaign.largest_rel_diff(a, b) == pytest.approx(rel)
    assert campaign.largest_rel_diff(b, a) == pytest.approx(rel)
