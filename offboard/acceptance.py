"""The acceptance mission's pass criterion, read from a run folder alone.

One mission (``scenarios/acceptance.toml``: the stand-on swerves onto the give-way's line)
and one criterion, applied to whatever shell flew it: the lockstep simulator, the MAVLink
bench, or a pair of real aircraft whose two onboard run folders were gathered into one.
Because the criterion only reads ``summary.json`` and the MCAP logs (through
:func:`offboard.analysis.metrics.analyze`, which recomputes every figure from the logs), a pass on
the bench and a pass in flight mean the same thing.

The criterion (each item a :class:`Criterion` in the report):

1. ``logs_complete`` -- both agents' logs read to the end (no lost chunk) and cover the
   span flown (``Metrics.coverage``: a process killed early fails it);
2. ``summary_consistent`` -- the summary the shell wrote agrees with the logs;
3. ``s_min_kept`` -- ``s(t) >= s_min`` at every logged step (thesis (1.1), never relaxed);
4. ``s_max_kept`` -- ``s(t) <= s_max`` at every logged step ((1.2): the mission is built so
   that it is physically possible); for a formation ``phase_kept`` instead -- the phase
   difference stays within ``180 +- gamma`` at every logged step ((1.3));
5. ``method_exercised`` -- the give-way changed its trajectory at least once (proactive or
   reactive): a run where nothing had to happen proves nothing;
6. ``few_messages`` -- the give-way's requests are at most ``max_request_share`` of what a
   10 Hz periodic scheme would send over the mission (constraint (C2));
7. ``tracking_within_bound`` -- each agent's tracking error stays below the bound the
   margins assumed for it: its vehicle's declared ``tracking_bound_m`` (docs/vehicle.md),
   which the shell records in the agent log's format metadata; for a log without it, the
   vehicles of ``scenario`` (or the scenario's ``tracking_error_m`` override).

``giveway accept RUN_DIR`` prints the table and exits 0 on a pass, 1 on a fail.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

PERIODIC_RATE_HZ = 10.0
"""The periodic baseline of issue 5 (requests at 10 Hz)."""

MAX_REQUEST_SHARE = 0.25
"""Requests allowed, as a share of the periodic baseline's count. The 60-s relay measured
7.5 % (benchmarks/bench_lockstep.py); the acceptance mission packs its conflict into 22 s,
so it gets headroom, while a scheme that asked at every control step would fail by 40x."""

CHANGE_EVENTS = ("proactive_change", "reactive_change")


@dataclass(frozen=True, slots=True)
class Criterion:
    """One line of the verdict: ``value`` against ``limit`` (units in ``name``/``detail``)."""

    name: str
    ok: bool
    value: float | int | str
    limit: float | int | str
    detail: str = ""


@dataclass(frozen=True, slots=True)
class AcceptanceReport:
    run_dir: str
    criteria: tuple[Criterion, ...]

    @property
    def passed(self) -> bool:
        return all(c.ok for c in self.criteria)

    def table(self) -> str:
        rows = [f"{'criterion':<24} {'ok':<4} {'value':>14}  limit"]
        for c in self.criteria:
            value = f"{c.value:.4g}" if isinstance(c.value, float) else str(c.value)
            rows.append(f"{c.name:<24} {'yes' if c.ok else 'NO':<4} {value:>14}  {c.limit}"
                        + (f"  ({c.detail})" if c.detail else ""))
        rows.append(f"verdict: {'PASS' if self.passed else 'FAIL'}")
        return "\n".join(rows)


def check_run(run_dir: str | Path, *, scenario: str | None = None,
              tracking_bound_m: float | None = None,
              max_request_share: float = MAX_REQUEST_SHARE) -> AcceptanceReport:
    """Apply the acceptance criterion to a run folder.

    Parameters
    ----------
    run_dir : path
        A run folder (``summary.json``, ``stand_on.mcap``, ``give_way.mcap``). A folder
        gathered after a real flight has the two MCAP files but no ``summary.json``: then
        ``scenario`` must give the band, and there is no shell summary to cross-check.
    scenario : str, optional
        Scenario name or path whose ``[separation]`` band judges the logged separation;
        required when the folder has no ``summary.json``, and it must agree with one.
    tracking_bound_m : float, optional
        Largest tracking error accepted for either agent [m]; default: each agent's declared
        bound (log metadata, else ``scenario``'s vehicles).
    max_request_share : float
        Largest ratio of the give-way's requests to the periodic baseline's count.

    Raises
    ------
    FileNotFoundError, ValueError
        The folder is not a run folder (named in the message).
    """
    from offboard.analysis.metrics import analyze

    metrics = analyze(run_dir)
    crit: list[Criterion] = []
    incomplete = [name for name, loss in metrics.losses.items() if not loss.get("complete")]
    short = [a for a, c in (metrics.coverage or {}).get("agents", {}).items()
             if a not in incomplete and not metrics.complete and c["share"] < 1.0]
    detail = "; ".join(x for x in ("lost: " + ", ".join(incomplete) if incomplete else "",
                                   "short of the flown span: " + ", ".join(short)
                                   if short else "") if x)
    ok = not incomplete and metrics.complete and len(metrics.losses) == 2
    crit.append(Criterion("logs_complete", ok,
                          len(metrics.losses) - len(set(incomplete) | set(short)), 2, detail))
    has_summary = (Path(run_dir) / "summary.json").exists()
    bad = [c.name for c in metrics.checks if not c.ok]
    if has_summary:
        crit.append(Criterion("summary_consistent", metrics.summary_consistent and bool(
            metrics.checks), len(metrics.checks) - len(bad), len(metrics.checks),
            ", ".join(bad)))
    else:
        crit.append(Criterion("summary_consistent", True, "absent", "-",
                              "flight folder: no shell summary to cross-check"))
    sep = metrics.separation
    band = _band(sep, scenario)
    if sep is None or band is None:
        why = "; ".join(metrics.notes) if sep is None else (
            "band unknown: no summary.json and no --scenario")
        crit.append(Criterion("s_min_kept", False, "missing", "-", why))
        crit.append(Criterion("s_max_kept", False, "missing", "-", why))
    else:
        s_min, s_max = band
        series = np.asarray(sep["series"]["separation_m"], dtype=float)
        n_min, n_max = int(np.sum(series < s_min)), int(np.sum(series > s_max))
        crit.append(Criterion("s_min_kept", n_min == 0, n_min, 0,
                              f"steps below; min separation {series.min():.3f} m, "
                              f"s_min {s_min} m"))
        if "violations_phase" in sep:
            # A formation's upper constraint is the phase (1.3); its s_max (the distance at
            # exact opposition plus both tracking bounds, docs/scenarios.md) is implied.
            n_phase = int(sep["violations_phase"])
            crit.append(Criterion("phase_kept", n_phase == 0, n_phase, 0,
                                  f"steps outside 180 +- {sep['gamma_deg']:g} deg; largest "
                                  f"|phase - 180| {sep['max_phase_error_deg']:.2f} deg"))
        else:
            crit.append(Criterion("s_max_kept", n_max == 0, n_max, 0,
                                  f"steps above; max separation {series.max():.3f} m, "
                                  f"s_max {s_max} m"))
    by_type = (metrics.events or {}).get("by_type", {})
    changes = sum(int(by_type.get(k, 0)) for k in CHANGE_EVENTS)
    crit.append(Criterion("method_exercised", changes >= 1, changes, ">= 1",
                          "proactive + reactive trajectory changes"))
    msgs = metrics.messages or {}
    requests = int(msgs.get("by_direction_kind", {}).get("tx", {}).get("request", 0))
    duration = _duration(metrics)
    allowed = max_request_share * PERIODIC_RATE_HZ * duration
    crit.append(Criterion("few_messages", requests <= allowed, requests, round(allowed, 1),
                          f"give-way requests vs {max_request_share:.0%} of "
                          f"{PERIODIC_RATE_HZ:g} Hz over {duration:.1f} s"))
    crit.append(_tracking_criterion(metrics.tracking or {}, tracking_bound_m, scenario))
    return AcceptanceReport(str(run_dir), tuple(crit))


def _tracking_criterion(tracking: dict, bound_m: float | None,
                        scenario: str | None) -> Criterion:
    """Each agent's largest error against its own declared bound; the worst ratio is shown."""
    declared: dict[str, float] = {}
    if scenario is not None:
        from onboard.config.scenarios import load_scenario
        from onboard.config.vehicles import declared_tracking_bounds_m

        declared = dict(zip(("stand_on", "give_way"),
                            declared_tracking_bounds_m(load_scenario(scenario)), strict=True))
    rows, missing = [], []
    for role in ("stand_on", "give_way"):
        entry = tracking.get(role)
        bound = bound_m if bound_m is not None else (
            (entry or {}).get("bound_m") or declared.get(role))
        if entry is None or bound is None:
            missing.append(role if entry is None else f"{role} (no declared bound: "
                           "pass --scenario)")
            continue
        rows.append((entry["max_m"] / bound, role, entry["max_m"], bound))
    if missing or not rows:
        return Criterion("tracking_within_bound", False, "missing", "-",
                         "no tracking error for " + ", ".join(missing))
    ratio, role, worst, bound = max(rows)
    return Criterion("tracking_within_bound", ratio <= 1.0, float(worst), bound,
                     f"m, {role}'s declared tracking_bound_m (worst of "
                     + ", ".join(f"{r} {e:.3f}/{b:.3f}" for _, r, e, b in rows) + ")")


def _band(sep: dict | None, scenario: str | None) -> tuple[float, float] | None:
    """``(s_min, s_max)`` [m] from the summary, or from the scenario; they must agree."""
    logged = None
    if sep is not None and sep.get("s_min_m") is not None and sep.get("s_max_m") is not None:
        logged = (float(sep["s_min_m"]), float(sep["s_max_m"]))
    if scenario is None:
        return logged
    from onboard.config.scenarios import load_scenario

    band = load_scenario(scenario).separation
    given = (band.s_min_m, band.s_max_m)
    if logged is not None and not np.allclose(logged, given):
        raise ValueError(f"scenario {scenario!r} has the band {given} m but the run's "
                         f"summary.json says {logged} m: a different mission")
    return given


def _duration(metrics) -> float:
    """Mission span covered by the separation series [s]."""
    sep = metrics.separation or {}
    t = sep.get("series", {}).get("t_s")
    return float(t[-1] - t[0]) if t is not None and len(t) else 0.0


def add_cli(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("accept", help="apply the acceptance mission's pass criterion to a run")
    p.add_argument("run_dir", type=Path, metavar="RUN_DIR")
    p.add_argument("--scenario", default=None, metavar="NAME_OR_PATH",
                   help="the mission's scenario (needed for a flight folder without "
                        "summary.json; default: the band in summary.json)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        report = check_run(args.run_dir, scenario=args.scenario)
    except (FileNotFoundError, ValueError) as exc:
        print(f"giveway accept: {exc}", file=sys.stderr)
        return 2
    print(report.table())
    return 0 if report.passed else 1
