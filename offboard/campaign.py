"""Monte Carlo campaigns over seeds and a scenario's ``[campaign]`` ranges (``giveway campaign``).

Run ``i`` of a campaign is fully determined by ``(scenario, base_seed, i)``: its simulator
seed is ``base_seed + i`` and its parameter values are drawn from the scenario's ranges by
a generator seeded with ``SeedSequence([base_seed, i])``, so the results do not depend on
how many jobs run, in which order they finish, or on resuming. Each run is one call of the
lockstep simulator ``sim_bridge.lockstep.run(scenario, seed, out_dir=...) -> summary``.

Results are appended to ``OUT/results.jsonl`` as each run ends (one JSON object per line,
flushed); a rerun with the same campaign skips the indices already there (resumable; a
line cut by a kill is ignored and its run redone). ``OUT/campaign.json`` records the
configuration, and a rerun with a different one is refused. At the end, an aggregate
table (``aggregate.json``, ``aggregate.md``) and plots are written.

Faults (issue 12): with ``faults = {"kinds": [...], "t_window_s": [lo, hi]}`` each run also
flies one fault drawn by ``onboard.config.faults.sample_fault`` from its own generator
(``SeedSequence([base_seed, i, 1])``: the parameter draws stay those of a campaign without
faults); the run's record holds its spec and the aggregate counts s_min losses per kind.
``runner_kwargs = {"disable_monitors": [...]}`` flies the same campaign with monitors off.

Engines: ``local`` (a process pool; in-process for one job) and ``ray`` (imported only
when asked; joins the cluster of ``--address`` or ``RAY_ADDRESS``, or starts a local one of
``--jobs`` CPUs). Both feed the same loop here, so results, progress and resume are the
same whichever runs them (multi-node use: docs/campaigns.md).
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import os
import sys
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from concurrent.futures import BrokenExecutor, ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from offboard.analysis.metrics import PERIODIC_BASELINE_RATE_HZ
from onboard.logs.mcap_io import jsonable

__all__ = [
    "DEFAULT_RUNNER",
    "Aggregate",
    "CampaignConfig",
    "Recheck",
    "RunSpec",
    "add_cli",
    "aggregate",
    "largest_rel_diff",
    "plan_runs",
    "read_results",
    "recheck",
    "run",
    "run_campaign",
    "write_aggregate",
]

#: ``module:function`` of the simulator entry point; a string so workers import it.
DEFAULT_RUNNER = "sim_bridge.lockstep:run"
RESULTS_FILE = "results.jsonl"
CONFIG_FILE = "campaign.json"
ENGINES = ("local", "ray")
#: Below this relative difference a summary field differs by rounding alone: a double's last
#: few bits (2**-52 is 2.2e-16). Seen here: 1e-15 between an AVX2 and an AVX-512 machine on
#: the same code and packages (campaign_10k run 179's largest separation, 12.331311450489556
#: against ...544), and none with NPY_DISABLE_CPU_FEATURES=X86_V4 OPENBLAS_CORETYPE=Haswell.
ROUNDING_REL = 1e-12


@dataclass(frozen=True, slots=True)
class CampaignConfig:
    """What defines a campaign's runs (stored in ``campaign.json``; a resume must match).

    Attributes
    ----------
    scenario : str
        Scenario name or path, as given to ``onboard.config.scenarios.load_scenario``.
    base_seed : int
        Run ``i`` uses simulator seed ``base_seed + i``.
    ranges : dict
        ``{"dotted.path": [lo, hi]}`` sampled uniformly per run (the scenario's
        ``[campaign]`` table).
    keep_runs : bool
        Write each run's folder under ``OUT/runs/``.
    fixed : dict
        Overrides applied to every run (``{"duration_s": 20.0}``), before the sampled ones.
    runner_kwargs : dict
        Keyword arguments of the simulator (``{"vehicle_model": "kinematic"}``).
    faults : dict
        ``{"kinds": [...], "t_window_s": [lo, hi]}``: one sampled fault per run (empty:
        none).
    """

    scenario: str
    base_seed: int
    ranges: dict[str, list[float]]
    keep_runs: bool = False
    fixed: dict[str, Any] = field(default_factory=dict)
    runner_kwargs: dict[str, Any] = field(default_factory=dict)
    faults: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class RunSpec:
    """One run: index, simulator seed, parameter overrides, output folder (or None), the
    ``--fault`` specs it flies."""

    index: int
    seed: int
    overrides: dict[str, float]
    out_dir: str | None = None
    faults: tuple[str, ...] = ()


def plan_runs(config: CampaignConfig, n_runs: int, out: Path | None = None) -> list[RunSpec]:
    """The first ``n_runs`` runs of ``config`` (pure: same inputs, same specs)."""
    if not (isinstance(n_runs, int) and n_runs >= 1):
        raise ValueError(f"runs must be an integer >= 1, got {n_runs!r}")
    robots = ground_robots(_base_scenario(config)) if config.faults else ()
    specs = []
    for i in range(n_runs):
        rng = np.random.default_rng(np.random.SeedSequence([config.base_seed, i]))
        overrides = {k: float(rng.uniform(lo, hi)) for k, (lo, hi) in sorted(config.ranges.items())}
        run_dir = str(out / "runs" / f"run_{i:05d}") if (out and config.keep_runs) else None
        specs.append(RunSpec(i, config.base_seed + i, overrides, run_dir,
                             sampled_faults(config.faults, config.base_seed, i, robots)))
    return specs


def sampled_faults(faults: Mapping[str, Any], base_seed: int, index: int,
                   robots: Sequence[str] = ()) -> tuple[str, ...]:
    """The fault spec of run ``index`` (``()`` without ``faults``), from its own stream, on
    an agent its kind can act on (``robots``: the scenario's ground robots)."""
    if not faults:
        return ()
    from onboard.config.faults import sample_fault

    rng = np.random.default_rng(np.random.SeedSequence([base_seed, index, 1]))
    lo, hi = faults["t_window_s"]
    return (sample_fault(rng, list(faults["kinds"]), (float(lo), float(hi)), robots),)


def ground_robots(scen: Any) -> tuple[str, ...]:
    """The agents of ``scen`` that are ground robots (planar limits)."""
    return tuple(a for a, spec in (("stand_on", scen.standon), ("give_way", scen.giveway))
                 if spec.limits.planar)


def check_faults(faults: Mapping[str, Any], robots: Sequence[str] = ()) -> None:
    """Raise ``ValueError`` (one line) for a bad ``CampaignConfig.faults``, or a kind that
    acts on no agent of the scenario (``robots``: its ground robots)."""
    from onboard.config.faults import KINDS, fault_agents

    if not faults:
        return
    kinds = list(faults.get("kinds") or [])
    bad = [k for k in kinds if k not in KINDS]
    if not kinds or bad:
        raise ValueError(f"fault kinds must be some of {', '.join(KINDS)}, got {kinds}")
    idle = [k for k in kinds if not fault_agents(k, robots)]
    if idle:
        raise ValueError(f"fault kind {idle[0]} acts on no agent of this scenario (both are "
                         f"ground robots: a push is a force of the air on an aircraft); "
                         f"leave it out of --fault-kinds")
    window = faults.get("t_window_s")
    if not (isinstance(window, list | tuple) and len(window) == 2
            and 0.0 <= float(window[0]) < float(window[1])):
        raise ValueError(f"fault window must be [lo, hi] with 0 <= lo < hi [s], got {window!r}")


# --------------------------------------------------------------------------- one run

_SCENARIO_CACHE: dict[str, Any] = {}


def _base_scenario(config: CampaignConfig) -> Any:
    """The campaign's scenario file as loaded (once per process)."""
    from onboard.config.scenarios import load_scenario

    base = _SCENARIO_CACHE.get(config.scenario)
    if base is None:
        base = _SCENARIO_CACHE[config.scenario] = load_scenario(config.scenario)
    return base


def _resolve(ref: str) -> Callable[..., Any]:
    module, _, name = ref.partition(":")
    return getattr(importlib.import_module(module), name)


def execute(config: CampaignConfig, spec: RunSpec, runner: str = DEFAULT_RUNNER
            ) -> dict[str, Any]:
    """Run one spec in this process; returns its result record (never raises for a run).

    A run that raises is recorded with ``error`` (type and message) so the campaign goes
    on and the failure is counted; its index is redone on resume.
    """
    from onboard.config.scenarios import apply_overrides

    base = _base_scenario(config)
    wall0 = time.perf_counter()  # shell code: timing the run is the point here
    record: dict[str, Any] = {"index": spec.index, "seed": spec.seed, "overrides": spec.overrides}
    kwargs = dict(config.runner_kwargs)
    if spec.faults:
        from onboard.config.faults import parse_faults

        record["faults"] = list(spec.faults)
        kwargs["faults"] = parse_faults(spec.faults)
    try:
        scen = apply_overrides(base, {**config.fixed, **spec.overrides})
        summary = _resolve(runner)(scen, spec.seed, out_dir=spec.out_dir, **kwargs)
        record["summary"] = jsonable(dict(summary))
        record["error"] = None
    except Exception as exc:  # noqa: BLE001 - one failing run must not end the campaign
        record["summary"] = None
        record["error"] = f"{type(exc).__name__}: {exc}"
    record["wall_s"] = time.perf_counter() - wall0
    return record


def _execute_packed(args: tuple[CampaignConfig, RunSpec, str]) -> dict[str, Any]:
    return execute(*args)


def _local(config: CampaignConfig, specs: list[RunSpec], jobs: int, runner: str
           ) -> Iterator[dict]:
    if jobs == 1:
        for spec in specs:
            yield execute(config, spec, runner)
        return
    import multiprocessing

    # forkserver: workers fork from a clean server process (no inherited locks, RNG state
    # or file handles of the parent, unlike fork) that has imported the simulator once, so
    # a worker does not pay the seconds of imports that spawn would cost it.
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload([runner.partition(":")[0], "onboard.config.scenarios",
                                "offboard.campaign"])
    with ProcessPoolExecutor(max_workers=jobs, mp_context=ctx) as pool:
        futures = [pool.submit(_execute_packed, (config, s, runner)) for s in specs]
        for f in as_completed(futures):
            yield f.result()


def _ray(config: CampaignConfig, specs: list[RunSpec], jobs: int, runner: str,
         address: str | None = None) -> Iterator[dict]:
    """Runs as Ray tasks: on the cluster at ``address`` (or ``RAY_ADDRESS``), else on a
    local one of ``jobs`` CPUs. Workers import giveway themselves (it must be installed on
    every node, see docs/campaigns.md); only the config, the spec and the runner's name are
    shipped, and each record comes back here to be written."""
    try:
        import ray
    except ImportError:
        raise ValueError("engine 'ray' needs the optional dependency: pip install "
                         "'giveway[ray]'") from None
    started_here = not ray.is_initialized()
    if started_here:
        joining = address is not None or "RAY_ADDRESS" in os.environ
        ray.init(address=address, num_cpus=None if joining else jobs,
                 include_dashboard=False, log_to_driver=False)
    try:
        remote = ray.remote(_execute_packed)
        pending = [remote.remote((config, s, runner)) for s in specs]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            yield ray.get(done[0])
    finally:
        # A Ray this campaign started is its own to stop: a caller's later fork would
        # otherwise inherit Ray's threads (and maybe a held lock) with the process.
        if started_here:
            ray.shutdown()


# --------------------------------------------------------------------------- campaign


def read_results(out: Path) -> list[dict[str, Any]]:
    """Records of ``out/results.jsonl``; a line cut short by a kill is skipped."""
    path = Path(out) / RESULTS_FILE
    if not path.exists():
        return []
    records = []
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            rec = json.loads(line)
        except ValueError:
            continue
        if isinstance(rec, dict) and "index" in rec:
            records.append(rec)
    return records


def _check_config(out: Path, config: CampaignConfig) -> None:
    path = out / CONFIG_FILE
    mine = json.loads(json.dumps(asdict(config)))
    if not mine["faults"]:
        del mine["faults"]  # a campaign without faults reads as it did before they existed
    if path.exists():
        theirs = json.loads(path.read_text(encoding="utf-8"))
        if theirs != mine:
            raise ValueError(
                f"{out} holds a different campaign ({CONFIG_FILE}: {theirs}); use another --out "
                f"to run {mine}")
    else:
        out.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(mine, indent=2) + "\n", encoding="utf-8")


def run_campaign(
    config: CampaignConfig,
    n_runs: int,
    out: str | Path,
    *,
    jobs: int = 1,
    engine: str = "local",
    runner: str = DEFAULT_RUNNER,
    progress: bool = True,
    address: str | None = None,
) -> list[dict[str, Any]]:
    """Run (or resume) a campaign; returns every record of runs ``0 .. n_runs-1`` by index.

    Parameters
    ----------
    config : CampaignConfig
    n_runs : int
        Number of runs (indices ``0 .. n_runs-1``); raising it later extends the campaign.
    out : path
        Campaign folder (``results.jsonl``, ``campaign.json``, aggregate outputs).
    jobs : int
        Parallel workers, >= 1.
    engine : {"local", "ray"}
    runner : str
        ``module:function`` with the lockstep signature (default the simulator).
    progress : bool
        Show a tqdm progress bar with ETA on stderr.
    address : str, optional
        ``HOST:PORT`` of a running Ray cluster (engine ``ray`` only).
    """
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {ENGINES}, got {engine!r}")
    if not (isinstance(jobs, int) and jobs >= 1):
        raise ValueError(f"jobs must be an integer >= 1, got {jobs!r}")
    if address is not None and engine != "ray":
        raise ValueError(f"--address is the Ray cluster to join: it needs --engine ray "
                         f"(got --engine {engine})")
    out = Path(out)
    _check_config(out, config)
    done = {r["index"]: r for r in read_results(out) if r.get("error") is None}
    specs = [s for s in plan_runs(config, n_runs, out) if s.index not in done]
    from tqdm import tqdm

    bar = tqdm(total=n_runs, initial=n_runs - len(specs), unit="run", disable=not progress,
               desc=f"campaign {Path(config.scenario).stem}", file=sys.stderr)
    source = _local(config, specs, jobs, runner) if engine == "local" else _ray(
        config, specs, jobs, runner, address)
    with open(out / RESULTS_FILE, "a", encoding="utf-8") as f, bar:
        for rec in source:
            f.write(json.dumps(rec, allow_nan=False) + "\n")
            f.flush()  # a killed campaign keeps every finished run
            done[rec["index"]] = rec
            bar.update(1)
            if rec["error"]:
                bar.write(f"run {rec['index']} (seed {rec['seed']}) failed: {rec['error']}")
    return [done[i] for i in sorted(done) if i < n_runs]


class Recheck(NamedTuple):
    """What :func:`recheck` found: runs flown, indices whose summary differs, and the
    largest relative difference of a numeric field among them (``inf`` where a field that
    is not a number differs, or a run failed; 0 when none differs)."""

    flown: int
    differ: list[int]
    largest_rel_diff: float

    @property
    def rounding_only(self) -> bool:
        """Runs differ, each field by no more than rounding (:data:`ROUNDING_REL`)."""
        return bool(self.differ) and self.largest_rel_diff < ROUNDING_REL


def largest_rel_diff(a: Any, b: Any) -> float:
    """The largest ``|a - b| / max(|a|, |b|)`` over the numbers of two JSON values of the
    same shape; ``inf`` where they differ in anything but a number's value."""
    if isinstance(a, bool) or isinstance(b, bool) or not (
            isinstance(a, (int, float)) and isinstance(b, (int, float))):
        if isinstance(a, Mapping) and isinstance(b, Mapping):
            if a.keys() != b.keys():
                return math.inf
            return max((largest_rel_diff(a[k], b[k]) for k in a), default=0.0)
        if isinstance(a, list) and isinstance(b, list):
            if len(a) != len(b):
                return math.inf
            return max((largest_rel_diff(x, y) for x, y in zip(a, b, strict=True)), default=0.0)
        return 0.0 if a == b else math.inf
    if a == b:
        return 0.0
    if not (math.isfinite(a) and math.isfinite(b)):
        return math.inf
    return abs(a - b) / max(abs(a), abs(b))


def recheck(config: CampaignConfig, out: str | Path, n_runs: int, *, seed: int = 0,
            runner: str = DEFAULT_RUNNER) -> Recheck:
    """Fly again, in this process, ``n_runs`` finished runs of the campaign folder ``out``
    drawn at random (``seed``), and compare their summaries field for field, the wall clock
    aside (:class:`Recheck`).

    A campaign folder may be resumed by other code than the one that began it (another
    sitting, machine or commit): its results still count only if that code flies them the
    same, to the bit. The largest relative difference tells a behaviour change (large) from
    the same code rounding otherwise on another CPU (numpy's and OpenBLAS's SIMD paths are
    chosen per CPU: about 1e-15; docs/campaigns.md says how to resume bit for bit).
    """
    import random

    out = Path(out)
    _check_config(out, config)
    done = [r for r in read_results(out) if r.get("error") is None]
    pick = random.Random(seed).sample(done, min(n_runs, len(done)))
    if not pick:
        return Recheck(0, [], 0.0)
    specs = {s.index: s for s in plan_runs(config, max(r["index"] for r in pick) + 1)}

    def comparable(summary: Mapping[str, Any]) -> dict[str, Any]:
        return {k: v for k, v in jsonable(dict(summary)).items() if k != "wall_s"}

    differ, largest = [], 0.0
    for r in pick:
        got = execute(config, specs[r["index"]], runner)["summary"]
        got = None if got is None else json.loads(json.dumps(comparable(got)))
        was = comparable(r["summary"])
        if got != was:
            differ.append(r["index"])
            largest = max(largest, math.inf if got is None else largest_rel_diff(got, was))
    return Recheck(len(pick), sorted(differ), largest)


# --------------------------------------------------------------------------- aggregate


def _q(x: Iterable[float], qs=(0.0, 0.01, 0.05, 0.5, 0.95, 1.0)) -> dict[str, float] | None:
    a = np.array([v for v in x if v is not None and math.isfinite(v)], float)
    if len(a) == 0:
        return None
    return {("min" if q == 0 else "max" if q == 1 else f"p{round(q * 100)}"):
            float(np.quantile(a, q)) for q in qs}


def _tx_total(summary: Mapping[str, Any]) -> int | None:
    msgs = summary.get("messages")
    if not isinstance(msgs, dict):
        return None
    if "tx" in msgs and isinstance(msgs["tx"], dict):
        return int(sum(msgs["tx"].values()))
    return int(sum(v.get("tx", 0) for v in msgs.values() if isinstance(v, dict)))


@dataclass(frozen=True, slots=True)
class Aggregate:
    """Campaign totals (see ``aggregate``); ``table`` rows are (quantity, value) strings."""

    runs: int
    failed: int
    runs_violating_min: int
    runs_violating_max: int
    runs_violating_phase: int | None
    """Formation campaigns: runs with the phase outside ``180 +- gamma`` (1.3), the
    formation's upper constraint (its geometric s_max is exceeded by any tracking error);
    None when no run is a formation."""
    failure_rate_upper_95: float | None
    min_separation_m: dict[str, float] | None
    messages_per_run: dict[str, float] | None
    baseline_messages_per_run: float | None
    events_per_run: dict[str, float]
    wall_s: dict[str, float] | None
    rows: list[dict[str, Any]] = field(default_factory=list)
    answers_by_distance: dict[str, Any] | None = None
    """Request-answer exchanges and late ones per distance band, summed over the runs and
    set against epsilon (``offboard.analysis.late_share.merge_bands``); None when no run's
    summary has them."""
    by_fault_kind: dict[str, dict[str, Any]] = field(default_factory=dict)
    """Fault campaigns: per kind, runs, runs with s < s_min and the Clopper-Pearson bound."""


def clopper_pearson_upper(k: int, n: int, confidence: float = 0.95) -> float | None:
    """Exact one-sided upper bound on a rate seen ``k`` times in ``n`` runs (None if n = 0);
    ``1 - (1 - confidence)^(1/n)`` for ``k = 0`` (the "3/N" rule)."""
    from scipy.stats import beta

    if n == 0:
        return None
    return 1.0 if k >= n else float(beta.ppf(confidence, k + 1, n - k))


def fault_kind_table(records: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per fault kind (of each record's ``faults``): runs, s_min losses, their 95 % bound."""
    table: dict[str, list[int]] = {}
    for r in records:
        if r.get("error") is not None or not r.get("summary"):
            continue
        lost = int((r["summary"].get("violations_min") or 0) > 0)
        for spec in r.get("faults") or []:
            n_k = table.setdefault(spec.split(":", 1)[0], [0, 0])
            n_k[0] += 1
            n_k[1] += lost
    return {k: {"runs": n, "runs_violating_min": v,
                "failure_rate_upper_95": clopper_pearson_upper(v, n)}
            for k, (n, v) in sorted(table.items())}


def aggregate(records: list[dict[str, Any]]) -> Aggregate:
    """Violations, minimum-separation quantiles, messages against the baseline, events, wall.

    ``failure_rate_upper_95`` is the exact one-sided 95 % Clopper-Pearson bound on the rate
    of runs with ``s < s_min`` (``1 - 0.05^(1/N)`` when none is seen: the "3/N" rule).
    """
    ok = [r for r in records if r.get("error") is None and r.get("summary")]
    sums = [r["summary"] for r in ok]
    n = len(ok)
    v_min = sum(1 for s in sums if (s.get("violations_min") or 0) > 0)
    v_max = sum(1 for s in sums if (s.get("violations_max") or 0) > 0)
    phase = [s["violations_phase"] for s in sums if s.get("violations_phase") is not None]
    v_phase = sum(1 for v in phase if v > 0) if phase else None
    upper = clopper_pearson_upper(v_min, n)
    events: dict[str, list[int]] = {}
    for s in sums:
        for k, v in (s.get("events") or {}).items():
            events.setdefault(k, []).append(int(v))
    durations = [s.get("duration_s") for s in sums if s.get("duration_s")]
    rows = [{"index": r["index"], "seed": r["seed"], **r["overrides"],
             "violations_min": r["summary"].get("violations_min"),
             "violations_max": r["summary"].get("violations_max"),
             "min_separation_m": r["summary"].get("min_separation_m"),
             "messages_tx": _tx_total(r["summary"]), "wall_s": r.get("wall_s")} for r in ok]
    return Aggregate(
        runs=n,
        failed=len(records) - n,
        runs_violating_min=v_min,
        runs_violating_max=v_max,
        runs_violating_phase=v_phase,
        failure_rate_upper_95=upper,
        min_separation_m=_q(s.get("min_separation_m") for s in sums),
        messages_per_run=_q(_tx_total(s) for s in sums),
        baseline_messages_per_run=(PERIODIC_BASELINE_RATE_HZ * float(np.mean(durations))
                                   if durations else None),
        events_per_run={k: float(np.sum(v)) / n for k, v in sorted(events.items())} if n else {},
        wall_s=_q(r.get("wall_s") for r in ok),
        rows=rows,
        answers_by_distance=_answers_by_distance(sums),
        by_fault_kind=fault_kind_table(records),
    )


def _answers_by_distance(sums: list[dict[str, Any]]) -> dict[str, Any] | None:
    from offboard.analysis.late_share import merge_bands

    with_bands = [s for s in sums if s.get("answers_by_distance") is not None]
    if not with_bands:
        return None
    return merge_bands((s["answers_by_distance"] for s in with_bands),
                       with_bands[0].get("epsilon"))


def _late_rows(late: dict[str, Any] | None) -> list[str]:
    if not late:
        return []
    return [f"| late answers, {b['band_lo_m']:g}-{b['band_hi_m']:g} m | {b['late']} of "
            f"{b['exchanges']} ({b['share_late']:.3g}; epsilon {late['epsilon']}) |"
            for b in late["bands"]]


def write_aggregate(agg: Aggregate, out: Path, *, plots: bool = True) -> Path:
    """``aggregate.json``, ``aggregate.md`` and (if ``plots``) histograms; returns the .md."""
    data = jsonable(asdict(agg))
    (out / "aggregate.json").write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")

    def f(d: Mapping[str, float] | None) -> str:
        return ", ".join(f"{k} {v:.4g}" for k, v in d.items()) if d else "n/a"

    lines = ["# Campaign aggregate", "", "| quantity | value |", "|---|---|",
             f"| runs (failed) | {agg.runs} ({agg.failed}) |",
             f"| runs with s < s_min | {agg.runs_violating_min} |",
             f"| runs with s > s_max | {agg.runs_violating_max} |",
             *([f"| runs with the phase outside 180 ± gamma | {agg.runs_violating_phase} |"]
               if agg.runs_violating_phase is not None else []),
             f"| 95 % upper bound, rate of s < s_min | {agg.failure_rate_upper_95} |",
             f"| min separation [m] | {f(agg.min_separation_m)} |",
             f"| messages sent per run | {f(agg.messages_per_run)} |",
             f"| periodic 10 Hz baseline per run | {agg.baseline_messages_per_run} |",
             f"| events per run | {f(agg.events_per_run)} |",
             f"| wall time per run [s] | {f(agg.wall_s)} |",
             *_late_rows(agg.answers_by_distance),
             *[f"| fault {k}: runs, with s < s_min, 95 % upper bound | {v['runs']}, "
               f"{v['runs_violating_min']}, {v['failure_rate_upper_95']:.4g} |"
               for k, v in agg.by_fault_kind.items()], ""]
    if plots and agg.rows:
        lines += [f"![{p.stem}]({p.name})" for p in _plots(agg, out)]
    path = out / "aggregate.md"
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def _plots(agg: Aggregate, out: Path) -> list[Path]:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    paths = []
    seps = [r["min_separation_m"] for r in agg.rows if r["min_separation_m"] is not None]
    fig = Figure(figsize=(6, 3.5))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    ax.hist(seps, bins=30, color="tab:blue")
    ax.set(xlabel="minimum separation [m]", ylabel="runs", title="Minimum separation per run")
    fig.savefig(out / "min_separation_hist.png", dpi=110, bbox_inches="tight")
    paths.append(out / "min_separation_hist.png")
    loss_key = next((k for k in agg.rows[0] if k.endswith("loss")), None)
    if loss_key is not None:
        fig = Figure(figsize=(6, 3.5))
        FigureCanvasAgg(fig)
        ax = fig.add_subplot()
        x = [r[loss_key] for r in agg.rows]
        ax.plot(x, [r["violations_min"] for r in agg.rows], "o", ms=3, label="steps s < s_min")
        ax.plot(x, [r["violations_max"] for r in agg.rows], "x", ms=3, label="steps s > s_max")
        ax.set(xlabel=loss_key, ylabel="violating control steps", title="Loss rate vs violations")
        ax.legend(fontsize=7)
        fig.savefig(out / "loss_vs_violations.png", dpi=110, bbox_inches="tight")
        paths.append(out / "loss_vs_violations.png")
    return paths


# --------------------------------------------------------------------------- CLI


def add_cli(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("campaign", help="Monte Carlo runs over seeds and the scenario's ranges")
    p.add_argument("scenario", metavar="SCENARIO", help="scenario name or TOML path")
    p.add_argument("--runs", type=int, required=True, help="number of runs (>= 1)")
    p.add_argument("--jobs", type=int, default=1, help="parallel workers (default 1)")
    p.add_argument("--engine", choices=ENGINES, default="local")
    p.add_argument("--address", default=None, metavar="HOST:PORT",
                   help="Ray cluster to join (--engine ray; default RAY_ADDRESS, else a local "
                        "cluster of --jobs CPUs); see docs/campaigns.md")
    p.add_argument("--seed", type=int, default=None,
                   help="base seed (default the scenario's seed); run i uses seed + i")
    p.add_argument("--out", type=Path, default=None,
                   help="campaign folder (default flight_logs/campaign_<scenario>)")
    p.add_argument("--keep-runs", action="store_true", help="write every run's folder")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="override a scenario field in every run (repeatable; VALUE as JSON)")
    p.add_argument("--vehicle-model", default=None, help="simulator vehicle model")
    p.add_argument("--baseline", default=None, help="give-way policy (event|periodic|ideal)")
    p.add_argument("--fault-kinds", default=None, metavar="KIND,...",
                   help="fly one sampled fault per run, of these kinds (docs/faults.md)")
    p.add_argument("--fault-window", default="0,10", metavar="T0,T1",
                   help="mission-time window [s] of the sampled faults' start (default 0,10)")
    p.add_argument("--disable-monitor", action="append", default=[], metavar="NAME",
                   help="switch a run-time monitor off in every run (campaigns and tests "
                        "only: shows what the monitor does); docs/faults.md")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--no-plots", action="store_true")
    p.set_defaults(func=run)


def _parse_sets(items: list[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--set needs FIELD=VALUE, got {item!r}")
        try:
            out[key] = json.loads(value)
        except ValueError:
            out[key] = value
    return out


def run(args: argparse.Namespace) -> int:
    from onboard.config.scenarios import campaign_ranges, load_scenario

    try:
        scen = load_scenario(args.scenario)
        base_seed = args.seed if args.seed is not None else int(getattr(scen, "seed", 0))
        runner_kwargs = {k: v for k, v in (("vehicle_model", args.vehicle_model),
                                           ("baseline", args.baseline)) if v is not None}
        if args.disable_monitor:
            from onboard.config.faults import MONITORS

            bad = [m for m in args.disable_monitor if m not in MONITORS]
            if bad:
                raise ValueError(f"--disable-monitor {bad[0]!r}: not one of "
                                 f"{', '.join(MONITORS)}")
            runner_kwargs["disable_monitors"] = sorted(set(args.disable_monitor))
        faults: dict[str, Any] = {}
        if args.fault_kinds:
            try:
                lo, hi = (float(x) for x in args.fault_window.split(","))
            except ValueError:
                raise ValueError(f"--fault-window needs T0,T1 [s], got "
                                 f"{args.fault_window!r}") from None
            faults = {"kinds": args.fault_kinds.split(","), "t_window_s": [lo, hi]}
            check_faults(faults, ground_robots(scen))
        config = CampaignConfig(
            scenario=str(args.scenario), base_seed=base_seed,
            ranges={k: [float(lo), float(hi)] for k, (lo, hi) in campaign_ranges(scen).items()},
            keep_runs=bool(args.keep_runs), fixed=_parse_sets(args.set),
            runner_kwargs=runner_kwargs, faults=faults)
        out = args.out or Path("flight_logs") / f"campaign_{Path(args.scenario).stem}"
        records = run_campaign(config, args.runs, out, jobs=args.jobs, engine=args.engine,
                               progress=not args.no_progress, address=args.address)
    except (FileNotFoundError, ValueError) as exc:
        print(f"giveway campaign: {exc}", file=sys.stderr)
        return 2
    except BrokenExecutor as exc:
        print(f"giveway campaign: a worker process died ({exc}); the finished runs are in "
              f"{RESULTS_FILE}: run the same command again to resume", file=sys.stderr)
        return 3
    agg = aggregate(records)
    report = write_aggregate(agg, out, plots=not args.no_plots)
    print(report.read_text(encoding="utf-8").split("\n\n![")[0])
    return 1 if agg.failed else 0
