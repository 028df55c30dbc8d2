"""A vehicle's declared tracking bound from run folders (``giveway calibrate tracking``).

The tracking error is ``||p - p_ref||``, the logged position against the trajectory in force,
computed exactly as ``giveway analyze`` and ``giveway accept`` compute it
(:func:`offboard.analysis.metrics.analyze`), so a lockstep, bench or real-flight run folder
(docs/run-folder.md) is read the same way.

Samples. Errors one control step apart are strongly correlated, so single steps are not
independent draws. Each agent log is cut into windows of ``window_s`` (default 5 s, many
times the position loop's ~0.3-s time constant, docs/vehicle.md) and each window's largest
error is one sample; windows are taken as independent draws of one distribution (a
stated assumption: runs of the same vehicle in the same conditions).

Domain. By default every window counts, as ``giveway accept`` judges every step. With
``--exclude-flagged`` a window in which the controller flagged any step of its ``/setpoint``
infeasible or saturated is left out and counted: it measures a reference the vehicle cannot
fly (docs/vehicle.md), not the vehicle. Logs without those fields (the kinematic lockstep)
count as unflagged.

Bound. The fitted bound is a distribution-free upper confidence bound on the ``quantile``
``q`` of the window maxima: the order statistic ``x_(k)`` with the smallest ``k`` such that
``P(Binomial(n, q) <= k - 1) >= confidence``; then ``P(x_(k) >= x_q) >= confidence`` for any
continuous distribution. It reads: "a window of ``window_s`` of flight exceeds the bound with
probability at most ``1 - q``, stated with ``confidence``". Too few windows for the asked
``q`` and confidence is an error saying how many are needed.

Bound on the maximum (``--fit max``). ``giveway accept`` judges the largest error of a whole
mission, so a bound the margins rest on must hold for every window of a mission, not for a
share of them. A mission of ``mission_s`` holds ``m = ceil(mission_s / window_s)`` windows.
Distribution-free part: if the ``n`` sampled windows and the mission's ``m`` are exchangeable,
a given one of the mission's windows is the largest of ``n + 1`` with probability
``1 / (n + 1)``, so the mission exceeds the sample's largest window maximum with probability
at most ``m / (n + 1)`` (union bound). The fit needs ``n >= m / (1 - confidence) - 1``
windows for that to be at most ``1 - confidence``. Extrapolation part: a Gumbel law fitted to
the window maxima (maximum likelihood; the limit law of maxima of light-tailed errors) gives
the ``confidence`` quantile of the largest of ``m`` windows, ``mu + beta (ln m - ln(-ln
confidence))``. The bound is the larger of ``margin`` x the sample maximum and that quantile:
"a mission of ``mission_s`` stays within the bound with probability at least ``confidence``"
(exactly so for the first part; the second guards a sample whose tail the largest value
under-represents).
"""

from __future__ import annotations

import argparse
import math
import re
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.stats import binom, gumbel_r

from onboard.config.vehicles import load_vehicle

__all__ = ["TrackingFit", "MaxFit", "fit_tracking_bound", "fit_max_bound", "window_maxima",
           "write_bound", "add_cli"]

ROLES = ("stand_on", "give_way")


@dataclass(frozen=True, slots=True)
class TrackingFit:
    """The fitted bound and what it rests on.

    Attributes
    ----------
    bound_m : float
        Upper confidence bound on the ``quantile`` of the window maxima [m].
    quantile, confidence : float
    window_s : float
        Window length [s].
    n_windows : int
        Samples used.
    order : int
        Rank ``k`` (1-based, ascending) of the order statistic taken.
    max_m, median_m : float
        Largest and median window maximum [m] (for the report).
    """

    bound_m: float
    quantile: float
    confidence: float
    window_s: float
    n_windows: int
    order: int
    max_m: float
    median_m: float


@dataclass(frozen=True, slots=True)
class MaxFit:
    """A bound on the largest error of a whole mission (``--fit max``).

    Attributes
    ----------
    bound_m : float
        ``max(margin * max_m, gumbel_m)`` [m].
    confidence : float
        Stated probability that a mission of ``mission_s`` stays within ``bound_m``.
    window_s, mission_s : float
        Window and mission length [s].
    n_windows : int
        Samples used.
    windows_per_mission : int
        ``m = ceil(mission_s / window_s)``.
    max_m, median_m : float
        Largest and median window maximum [m].
    margin : float
        Factor on the sample maximum.
    gumbel_m : float
        Gumbel fit's ``confidence`` quantile of the largest of ``m`` windows [m].
    """

    bound_m: float
    confidence: float
    window_s: float
    mission_s: float
    n_windows: int
    windows_per_mission: int
    max_m: float
    median_m: float
    margin: float
    gumbel_m: float


def window_maxima(t_s: np.ndarray, error_m: np.ndarray, window_s: float,
                  flagged_t_s: np.ndarray | None = None) -> tuple[np.ndarray, int]:
    """Largest error of each complete window of ``window_s`` from the first sample on, and
    how many windows were left out for holding one of ``flagged_t_s``."""
    t = np.asarray(t_s, dtype=float)
    e = np.asarray(error_m, dtype=float)
    ok = np.isfinite(t) & np.isfinite(e)
    t, e = t[ok], e[ok]
    if t.size == 0:
        return np.empty(0), 0
    idx = np.floor((t - t[0]) / window_s).astype(int)
    n_full = int(math.floor((t[-1] - t[0]) / window_s))  # the last, partial window is dropped
    bad: set[int] = set()
    if flagged_t_s is not None and len(flagged_t_s):
        bad = set(np.floor((np.asarray(flagged_t_s, dtype=float) - t[0]) / window_s)
                  .astype(int).tolist())
    keep = [i for i in range(n_full) if np.any(idx == i) and i not in bad]
    return np.array([e[idx == i].max() for i in keep]), len(bad & set(range(n_full)))


def min_windows(quantile: float, confidence: float) -> int:
    """Fewest samples for which the largest one bounds ``quantile`` with ``confidence``."""
    return int(math.ceil(math.log(1.0 - confidence) / math.log(quantile)))


def fit_tracking_bound(samples: Sequence[float], quantile: float = 0.95,
                       confidence: float = 0.95, window_s: float = 5.0) -> TrackingFit:
    """Order-statistic upper confidence bound on the ``quantile`` of ``samples``.

    Raises
    ------
    ValueError
        ``quantile`` or ``confidence`` outside (0, 1), or too few samples (the message
        says how many the pair needs).
    """
    for name, v in (("quantile", quantile), ("confidence", confidence)):
        if not 0.0 < v < 1.0:
            raise ValueError(f"{name} must be in (0, 1), got {v!r}")
    x = np.sort(np.asarray(samples, dtype=float))
    n = x.size
    need = min_windows(quantile, confidence)
    if n < need:
        raise ValueError(f"{n} windows of {window_s:g} s; the {quantile:g} quantile at "
                         f"{confidence:g} confidence needs at least {need} (more runs, "
                         f"shorter --window-s, or a lower --quantile/--confidence)")
    # smallest k with P(Bin(n, q) <= k - 1) >= confidence
    ks = np.arange(1, n + 1)
    k = int(ks[binom.cdf(ks - 1, n, quantile) >= confidence][0])
    return TrackingFit(float(x[k - 1]), quantile, confidence, window_s, n, k,
                       float(x[-1]), float(np.median(x)))


def min_windows_for_max(windows_per_mission: int, confidence: float) -> int:
    """Fewest windows ``n`` with ``m / (n + 1) <= 1 - confidence``."""
    return int(math.ceil(windows_per_mission / (1.0 - confidence) - 1.0 - 1e-9))


def fit_max_bound(samples: Sequence[float], confidence: float = 0.9, window_s: float = 5.0,
                  mission_s: float = 60.0, margin: float = 1.25) -> MaxFit:
    """Bound on a whole mission's largest error from window maxima (module docstring).

    Raises
    ------
    ValueError
        ``confidence`` outside (0, 1), ``mission_s`` or ``margin`` not positive (``margin``
        below 1), or too few samples (the message says how many are needed).
    """
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence!r}")
    if not (math.isfinite(mission_s) and mission_s > 0.0):
        raise ValueError(f"--mission-s must be > 0 s, got {mission_s!r}")
    if not (math.isfinite(margin) and margin >= 1.0):
        raise ValueError(f"--margin must be >= 1, got {margin!r}")
    x = np.sort(np.asarray(samples, dtype=float))
    n, m = x.size, int(math.ceil(mission_s / window_s - 1e-9))
    need = min_windows_for_max(m, confidence)
    if n < need:
        raise ValueError(f"{n} windows of {window_s:g} s; a bound on the maximum of a "
                         f"{mission_s:g}-s mission ({m} windows) at {confidence:g} confidence "
                         f"needs at least {need} (more runs or a lower --confidence)")
    mu, beta = gumbel_r.fit(x)
    gumbel = float(mu + beta * (math.log(m) - math.log(-math.log(confidence))))
    return MaxFit(max(margin * float(x[-1]), gumbel), confidence, window_s, float(mission_s),
                  n, m, float(x[-1]), float(np.median(x)), float(margin), gumbel)


def _flagged_times(log, exclude_flagged: bool) -> np.ndarray | None:
    """Times of ``/setpoint`` steps the controller flagged infeasible or saturated."""
    if not exclude_flagged or not log.has("/setpoint"):
        return None
    recs = log.records("/setpoint")
    return np.array([r["t"] for r in recs
                     if r.get("feasible") is False or r.get("saturated") is True])


def run_samples(run_dir: Path, agent: str | None, window_s: float,
                exclude_flagged: bool = False) -> tuple[np.ndarray, int]:
    """Window maxima of the run folder's agents (or one agent), and the windows left out."""
    from offboard.analysis.metrics import analyze
    from onboard.logs.flightlog import read_run

    tracking = analyze(run_dir).tracking or {}
    logs = {a.agent: a for a in read_run(run_dir).agents.values()}
    roles = [agent] if agent is not None else [r for r in ROLES if r in tracking]
    out, dropped = [], 0
    for role in roles:
        if role not in tracking:
            raise ValueError(f"{run_dir}: no tracking error for {role} (no /state with "
                             f"/setpoint p_ref or /trajectory)")
        series = tracking[role]["series"]
        flagged = _flagged_times(logs[role], exclude_flagged) if role in logs else None
        x, n = window_maxima(series["t_s"], series["error_m"], window_s, flagged)
        out.append(x)
        dropped += n
    if not out:
        raise ValueError(f"{run_dir}: no agent log with a tracking error")
    return np.concatenate(out), dropped


_LINE = re.compile(r"^tracking_bound_m\s*=.*$", re.MULTILINE)


def write_bound(vehicle: str | Path, fit: TrackingFit | MaxFit, source: str) -> Path:
    """Set ``tracking_bound_m`` in a vehicle file (name or path), rounded up to the cm, with
    the fit as its comment; the file is checked by loading it."""
    path = Path(vehicle)
    if not path.suffix and not path.exists():
        from onboard.config.vehicles import VEHICLE_DIR

        path = VEHICLE_DIR / f"{path.name}.toml"
    text = path.read_text(encoding="utf-8")
    value = math.ceil(fit.bound_m * 100.0 - 1e-9) / 100.0
    line = (f"tracking_bound_m = {value:.2f}  # giveway calibrate tracking: {describe(fit)} "
            f"of {source}")
    if _LINE.search(text):
        text = _LINE.sub(lambda _m: line, text, count=1)
    else:
        text = text.rstrip("\n") + "\n" + line + "\n"
    path.write_text(text, encoding="utf-8")
    load_vehicle(path)  # what we write must load
    return path


def describe(fit: TrackingFit | MaxFit) -> str:
    """One line of what the fit states and rests on."""
    if isinstance(fit, MaxFit):
        return (f"maximum of a {fit.mission_s:g}-s mission at {fit.confidence:g} confidence "
                f"(max({fit.margin:g} x largest {fit.max_m:.3f} m, Gumbel {fit.gumbel_m:.3f} m) "
                f"of {fit.n_windows} {fit.window_s:g}-s windows, median {fit.median_m:.3f} m)")
    return (f"q{fit.quantile:g} of {fit.window_s:g}-s window maxima at {fit.confidence:g} "
            f"confidence, {fit.n_windows} windows (max {fit.max_m:.3f} m)")


# --------------------------------------------------------------------------- CLI


def add_cli(kinds: argparse._SubParsersAction) -> None:
    p = kinds.add_parser("tracking", help="a vehicle's declared tracking bound from run folders")
    p.add_argument("runs", nargs="+", type=Path, metavar="RUN_DIR",
                   help="run folders (lockstep, bench or flight; docs/run-folder.md)")
    p.add_argument("--agent", choices=ROLES, default=None,
                   help="only this agent's log (default both)")
    p.add_argument("--fit", choices=("quantile", "max"), default="quantile",
                   help="quantile: bound a quantile of the window maxima (default); max: bound "
                        "the largest error of a whole mission of --mission-s")
    p.add_argument("--quantile", type=float, default=0.95,
                   help="quantile of the window maxima to bound (--fit quantile, default 0.95)")
    p.add_argument("--mission-s", type=float, default=60.0,
                   help="mission length [s] whose maximum --fit max bounds (default 60)")
    p.add_argument("--margin", type=float, default=1.25,
                   help="factor >= 1 on the largest sampled window (--fit max, default 1.25)")
    p.add_argument("--confidence", type=float, default=0.95,
                   help="confidence of the bound (default 0.95)")
    p.add_argument("--window-s", type=float, default=5.0,
                   help="window length [s] of one sample (default 5)")
    p.add_argument("--exclude-flagged", action="store_true",
                   help="leave out (and count) windows where the controller flagged the "
                        "reference infeasible or saturated (default: every window counts)")
    p.add_argument("--write", default=None, metavar="VEHICLE",
                   help="vehicle file (name or path) whose tracking_bound_m to set")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        if not (math.isfinite(args.window_s) and args.window_s > 0.0):
            raise ValueError(f"--window-s must be > 0 s, got {args.window_s!r}")
        parts = [run_samples(d, args.agent, args.window_s, args.exclude_flagged)
                 for d in args.runs]
        samples = np.concatenate([x for x, _ in parts])
        dropped = sum(n for _, n in parts)
        if args.fit == "max":
            fit = fit_max_bound(samples, args.confidence, args.window_s, args.mission_s,
                                args.margin)
        else:
            fit = fit_tracking_bound(samples, args.quantile, args.confidence, args.window_s)
        written = (write_bound(args.write, fit, ", ".join(str(d) for d in args.runs))
                   if args.write is not None else None)
    except (FileNotFoundError, KeyError, ValueError) as exc:
        print(f"giveway calibrate tracking: {exc}", file=sys.stderr)
        return 2
    how = (describe(fit) if isinstance(fit, MaxFit) else
           f"q{fit.quantile:g} of {fit.window_s:g}-s window maxima at {fit.confidence:g} "
           f"confidence (order statistic {fit.order} of {fit.n_windows}); median "
           f"{fit.median_m:.4f} m, max {fit.max_m:.4f} m")
    print(f"tracking bound {fit.bound_m:.4f} m: {how}"
          + (f"; {dropped} window(s) with references the controller flagged left out"
             if args.exclude_flagged else "")
          + (f" -> {written}" if written is not None else ""))
    return 0
