"""Post-flight analysis of a run folder: the metrics of ``giveway analyze``.

``analyze(run_dir)`` reads the run (``onboard.logs.flightlog.read_run``), recomputes every
``summary.json`` quantity from the MCAP logs alone and checks it against the summary, and
adds what the summary does not hold: violations with their times, messages against the
10 Hz periodic baseline, the event timeline, the delay estimate ``tau_max`` against the
measured delays and losses, tracking error, tilt and thrust use against the limits, loop
timing. ``offboard.analysis.report.write_outputs`` adds PNG figures (``offboard.analysis.plots``),
a Markdown report and ``metrics.json``. PX4 ULogs of the same flight are read and
aligned to the run by ``offboard.analysis.ulog``.

The metric functions are pure: arrays in, numbers out. A damaged log is analysed as far as
it reads, the loss is reported; a missing topic is named in ``Metrics.notes`` and the
metrics that need it are None, never a traceback.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from offboard.analysis.series import (
    band_violations,
    intervals,
    on_times,
    phase_difference_deg,
    reference_from_trajectories,
    separation_series,
    tilt_deg,
)
from offboard.analysis.ulog import align_ulog
from onboard.logs.flightlog import META_FORMAT, AgentLog, MissingTopicError, Run, read_run
from onboard.logs.mcap_io import gc_paused

#: Rate of the periodic-broadcast baseline the event-based scheme is measured against
#: (issue 5: "messages per run against the 10 Hz periodic baseline").
PERIODIC_BASELINE_RATE_HZ = 10.0
# Summary values recomputed from the same logged samples differ only by the order of
# floating-point operations: a few ulps of metres. 1e-9 m is far above that and far below
# any physical meaning.
SUMMARY_ABS_TOL = 1e-9
SUMMARY_REL_TOL = 1e-9
STAND_ON, GIVE_WAY = "stand_on", "give_way"
#: An agent's ``/state`` covers the flown span if it starts and ends within this of its
#: ends [s]: the shells log from the first control step to (past) the mission's end; a bench
#: process stopping at the end may miss a few 10-ms steps, a killed one misses seconds.
COVERAGE_TOL_S = 0.5


# --------------------------------------------------------------------------- results


@dataclass(frozen=True, slots=True)
class Check:
    """One ``summary.json`` quantity against its recomputation from the logs."""

    name: str
    summary: Any
    recomputed: Any
    tolerance: float
    ok: bool


@dataclass(frozen=True, slots=True)
class Metrics:
    """Everything ``analyze`` found; plain JSON-able values (``to_dict``).

    Groups are dicts of named quantities (units in the key names) or None when the topics
    they need are missing (``notes`` says which).
    """

    run_dir: str
    scenario: str | None
    seed: int | None
    shell: str | None
    """What flew the run: ``lockstep (kinematic)``, ``bench``, ``flight``, ... (None: unknown)."""
    roles: dict[str, str]
    losses: dict[str, dict[str, Any]]
    notes: list[str]
    separation: dict[str, Any] | None
    messages: dict[str, Any] | None
    events: dict[str, Any] | None
    delay: dict[str, Any] | None
    tracking: dict[str, Any] | None
    actuation: dict[str, Any] | None
    loop: dict[str, Any] | None
    coverage: dict[str, Any] | None = None
    """Span logged per agent against the span flown (:func:`coverage`); None without /state."""
    airspace: dict[str, Any] | None = None
    """Obstacles and flight volume against the flown positions (:func:`_airspace`); None
    when the run records no airspace."""
    checks: list[Check] = field(default_factory=list)
    ulog: list[dict[str, Any]] = field(default_factory=list)
    mode: dict[str, Any] | None = None
    """Per agent (bench and flight): the ``/mode`` changes in time order, each ``{t_s,
    phase, mode, armed}`` (pre-flight ones at ``t_s < 0``), and ``t_end_s``, the end of its
    log; None when no agent logged ``/mode`` (the lockstep has no autopilot)."""
    series: dict[str, Any] = field(default_factory=dict)
    """Plot data (positions per agent, prediction sets at event times); not in the JSON."""

    @property
    def summary_consistent(self) -> bool:
        return all(c.ok for c in self.checks)

    @property
    def complete(self) -> bool:
        """Every agent's log covers the span flown (False when that is unknown)."""
        return bool(self.coverage and self.coverage["complete"])

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


# --------------------------------------------------------------------------- pure metrics


















def coverage(logged_s: Mapping[str, tuple[float, float] | None],
             flown_s: tuple[float, float] | None, tol_s: float = COVERAGE_TOL_S
             ) -> dict[str, Any]:
    """Span logged by each agent against the span flown (issue 11: runs cut short say so).

    Parameters
    ----------
    logged_s : mapping
        ``{agent: (first, last)}`` times of its ``/state`` [s], None for an agent without.
    flown_s : (start, end) or None
        The mission span [s]; None when unknown, then the union of the logged spans.
    tol_s : float
        Slack at either end before a log counts as short [s].

    Returns
    -------
    dict
        ``flown_s``, ``flown_known``, ``agents`` (``{agent: {logged_s, covered_s, share}}``),
        ``common_s`` (the span all agents logged, which the separation covers, or None) and
        ``complete`` (every agent covers ``flown_s`` within ``tol_s``, and it is known).
    """
    spans = [v for v in logged_s.values() if v is not None]
    known = flown_s is not None
    if flown_s is None:
        flown_s = (min(a for a, _ in spans), max(b for _, b in spans)) if spans else (0.0, 0.0)
    t0, t1 = float(flown_s[0]), float(flown_s[1])
    agents: dict[str, Any] = {}
    complete = known and bool(logged_s)
    for agent, span in logged_s.items():
        if span is None:
            agents[agent] = {"logged_s": None, "covered_s": 0.0, "share": 0.0}
            complete = False
            continue
        a, b = float(span[0]), float(span[1])
        covered = max(0.0, min(b, t1) - max(a, t0))
        agents[agent] = {"logged_s": [a, b], "covered_s": covered,
                         "share": covered / (t1 - t0) if t1 > t0 else 1.0}
        complete = complete and a <= t0 + tol_s and b >= t1 - tol_s
    common = None
    if spans and len(spans) == len(logged_s):
        lo, hi = max(a for a, _ in spans), min(b for _, b in spans)
        common = [float(lo), float(hi)] if hi >= lo else None
    return {"flown_s": [t0, t1], "flown_known": known, "agents": agents, "common_s": common,
            "complete": bool(complete)}


def describe_coverage(cov: Mapping[str, Any]) -> str:
    """One line: which agent logged what of the flown span (for notes and headlines)."""
    t0, t1 = cov["flown_s"]
    parts = []
    for agent, c in cov["agents"].items():
        if c["logged_s"] is None:
            parts.append(f"{agent} logged nothing")
        else:
            a, b = c["logged_s"]
            parts.append(f"{agent} logged {a:.1f}-{b:.1f} s ({100 * c['share']:.0f} %)")
    flown = f"{t0:.1f}-{t1:.1f} s flown" + ("" if cov["flown_known"] else " (span unknown)")
    common = cov["common_s"]
    tail = (f"; separation covers {common[0]:.1f}-{common[1]:.1f} s only" if common
            else "; no common span: no separation")
    return f"{', '.join(parts)} of {flown}{tail}"


def _quantiles(x: np.ndarray, qs: Iterable[float] = (0.5, 0.95, 0.99)) -> dict[str, float]:
    x = x[np.isfinite(x)]
    if len(x) == 0:
        return {}
    return {f"p{round(q * 100)}": float(np.quantile(x, q)) for q in qs} | {"max": float(x.max())}


def _count_nested(records: Iterable[Mapping[str, Any]], outer: str, inner: str) -> dict:
    counts: dict[str, Counter] = {}
    for r in records:
        counts.setdefault(str(r.get(outer)), Counter())[str(r.get(inner))] += 1
    return {k: dict(sorted(v.items())) for k, v in sorted(counts.items())}


# --------------------------------------------------------------------------- the run


@dataclass(frozen=True, slots=True)
class _Context:
    run: Run
    summary: Mapping[str, Any]
    stand_on: AgentLog | None
    give_way: AgentLog | None
    notes: list[str]
    _columns: dict[tuple[str, str, str], np.ndarray] = field(default_factory=dict)

    def column(self, log: AgentLog, topic: str, name: str) -> np.ndarray:
        """``log.column(topic, name)``, built once per analysis (metrics share columns)."""
        key = (log.agent, topic, name)
        if key not in self._columns:
            self._columns[key] = log.column(topic, name)
        return self._columns[key]

    def param(self, key: str) -> Any:
        """A run parameter from the summary, else from a log's format metadata (the
        give-way's first, then the stand-on's, then any other agent's: a solo flight)."""
        if self.summary.get(key) is not None:
            return self.summary[key]
        for log in (self.give_way, self.stand_on, *self.run.agents.values()):
            if log is not None:
                v = log.metadata.get(META_FORMAT, {}).get(key)
                if v is not None:
                    try:
                        return json.loads(v)
                    except ValueError:
                        return v
        return None

    def logs(self) -> list[AgentLog]:
        return list(self.run.agents.values())


def _role_of(text: str | None) -> str | None:
    """``stand_on``/``give_way`` from a role or agent name ("standon", "give-way", ...)."""
    t = (text or "").lower()
    return STAND_ON if "stand" in t else GIVE_WAY if "give" in t else None


def _has_field(log: AgentLog, topic: str, name: str) -> bool:
    """Whether the first records of ``topic`` carry ``name`` (fields are per topic, stable)."""
    return log.has(topic) and any(name in r for r in log.topics[topic][:10])


def _assign_roles(run: Run) -> tuple[AgentLog | None, AgentLog | None]:
    """Stand-on and give-way logs: by the ``role`` metadata, else the name, else by topic."""
    by_role: dict[str, AgentLog] = {}
    for log in run.agents.values():
        role = (_role_of(log.metadata.get(META_FORMAT, {}).get("role"))
                or _role_of(log.agent)
                or (GIVE_WAY if log.has("/prediction") else None))
        if role is not None:
            by_role.setdefault(role, log)
    return by_role.get(STAND_ON), by_role.get(GIVE_WAY)


def _series(log: AgentLog | None, topic: str, name: str, ctx: _Context):
    """``(t, values)`` of one field, or None with a note naming what is missing."""
    if log is None:
        return None
    try:
        return ctx.column(log, topic, "t"), ctx.column(log, topic, name)
    except MissingTopicError as exc:
        note = str(exc)
    except KeyError as exc:
        note = str(exc.args[0])
    if note not in ctx.notes:
        ctx.notes.append(note)
    return None


def _separation(ctx: _Context) -> dict[str, Any] | None:
    g = _series(ctx.give_way, "/state", "p", ctx)
    s = _series(ctx.stand_on, "/state", "p", ctx)
    if g is None or s is None:
        return None
    t, sep = separation_series(g[0], g[1], s[0], s[1])
    if len(t) == 0:
        ctx.notes.append("the two agents' /state logs do not overlap in time")
        return None
    out = band_violations(t, sep, ctx.param("s_min_m"), ctx.param("s_max_m"))
    out["series"] = {"t_s": t, "separation_m": sep}
    gamma, center = ctx.param("gamma_deg"), ctx.param("center_m")
    if gamma is not None and center is not None:
        inside = (g[0] >= s[0][0]) & (g[0] <= s[0][-1])
        dphi = phase_difference_deg(on_times(t, s[0], s[1]), g[1][inside], center)
        off = np.abs(dphi - 180.0)
        bad = off > float(gamma)
        out |= {
            "gamma_deg": float(gamma),
            "center_m": list(map(float, center)),
            "min_phase_diff_deg": float(dphi.min()),
            "max_phase_diff_deg": float(dphi.max()),
            "max_phase_error_deg": float(off.max()),
            "violations_phase": int(bad.sum()),
            "violation_intervals_phase_s": intervals(t, bad),
        }
        out["series"]["phase_difference_deg"] = dphi
    return out


def _messages(ctx: _Context, duration_s: float | None) -> dict[str, Any] | None:
    records = [r for log in ctx.logs() for r in log.topics.get("/radio", [])]
    if not records:
        ctx.notes.append("no /radio records in any log: message counts unavailable")
        return None
    # A datagram that failed decoding or authentication is logged as kind "rejected": it is
    # not a message of the protocol, so it is counted apart (as the simulator's summary does).
    radio = [r for r in records if r.get("kind") != "rejected"]
    tx = [r for r in radio if r.get("direction") == "tx"]
    delivered = [r.get("delivered") for r in tx]
    n_tx = len(tx)
    baseline = PERIODIC_BASELINE_RATE_HZ * duration_s if duration_s else None
    return {
        "by_direction_kind": _count_nested(radio, "direction", "kind"),
        "tx_total": n_tx,
        "rx_total": len(radio) - n_tx,
        "rx_rejected": len(records) - len(radio),
        "tx_delivered": sum(1 for d in delivered if d is True),
        "tx_not_delivered": sum(1 for d in delivered if d is False),
        "tx_bytes": int(sum(r.get("bytes", 0) for r in tx)),
        "baseline_rate_hz": PERIODIC_BASELINE_RATE_HZ,
        "baseline_count": baseline,
        "ratio_to_baseline": n_tx / baseline if baseline else None,
        "timeline": [
            (float(r["t"]), agent, r.get("direction"), r.get("kind"), r.get("delivered"))
            for agent, log in ctx.run.agents.items() for r in log.topics.get("/radio", [])
            if r.get("kind") != "rejected"
        ],
    }


def _events(ctx: _Context) -> dict[str, Any] | None:
    timeline = sorted(
        (float(r["t"]), agent, str(r.get("type")))
        for agent, log in ctx.run.agents.items() for r in log.topics.get("/events", [])
    )
    if not timeline:
        ctx.notes.append("no /events records in any log")
    give_way = ctx.give_way.agent if ctx.give_way is not None else None
    # The minimum inter-event time is a property of the give-way's generator E (no Zeno):
    # between distinct event instants (a request and a reactive change may share a step).
    gaps = np.diff(np.unique([t for t, agent, _ in timeline if agent == give_way]))
    return {
        "by_type": dict(sorted(Counter(e[2] for e in timeline).items())),
        "total": len(timeline),
        "min_inter_event_s_give_way": float(gaps.min()) if len(gaps) else None,
        "timeline": timeline,
    }


def _measured(ctx: _Context, direction: str, field_name: str) -> tuple[np.ndarray, np.ndarray]:
    """``(t, value)`` of a measured delay field on ``/radio`` records of ``direction``."""
    pairs = sorted((r["t"], r[field_name]) for log in ctx.logs()
                   for r in log.topics.get("/radio", [])
                   if r.get("direction") == direction and r.get(field_name) is not None)
    return np.array([p[0] for p in pairs], float), np.array([p[1] for p in pairs], float)


def _delay(ctx: _Context) -> dict[str, Any] | None:
    """``tau_max`` (``/delay``, or ``tau_max_s`` in event details) against measured delays.

    Measured: one-way ``delay_s`` on rx records (shells that know it), compared with the
    ``tau_max`` in force (method.md 6.4: the share later than ``tau_max`` is at most
    ``epsilon``); and round trips ``rtt_s`` on acknowledged tx records, compared with the
    round-trip bound ``2 tau_max + latency`` (``onboard.units.events.answer_time``; the
    latency, the peer's and our processing, from the logs' ``answer_latency_s`` metadata,
    else 0 and the bound is named ``2 tau_max``). Each late share is set against ``epsilon``
    (the ``epsilon`` metadata, the channel file's) when known.
    """
    tau = sorted((r["t"], r.get("tau_max_s")) for log in ctx.logs()
                 for r in log.topics.get("/delay", []))
    tau += sorted((r["t"], r["details"]["tau_max_s"]) for log in ctx.logs()
                  for r in log.topics.get("/events", [])
                  if isinstance(r.get("details"), dict) and "tau_max_s" in r["details"]
                  and not log.has("/delay"))
    tau.sort()
    tx = [r for log in ctx.logs() for r in log.topics.get("/radio", [])
          if r.get("direction") == "tx" and r.get("delivered") is not None]
    measured = {"one_way_delay_s": _measured(ctx, "rx", "delay_s"),
                "round_trip_s": _measured(ctx, "tx", "rtt_s")}
    if not tau and not any(len(t) for t, _ in measured.values()):
        ctx.notes.append("no tau_max (/delay) and no measured delays (/radio delay_s, rtt_s)")
        return None
    tau_t = np.array([t for t, _ in tau], float)
    tau_v = np.array([np.nan if v is None else v for _, v in tau], float)
    out: dict[str, Any] = {"n_tau_updates": len(tau), "series": {}}
    if len(tau):
        out["tau_max_s"] = _quantiles(tau_v, (0.5,)) | {"final": float(tau_v[-1])}
        out["series"].update(tau_t_s=tau_t, tau_max_s=tau_v)
    latency = ctx.param("answer_latency_s")
    epsilon = ctx.param("epsilon")
    bounds = {"one_way_delay_s": (1.0, 0.0, "tau_max"),
              "round_trip_s": (2.0, float(latency or 0.0),
                               "2 tau_max + latency" if latency is not None else "2 tau_max")}
    for name, (t, x) in measured.items():
        if not len(t):
            continue
        legs, extra_s, bound_name = bounds[name]
        entry: dict[str, Any] = _quantiles(x)
        if len(tau):
            k = np.searchsorted(tau_t, t, side="right") - 1
            ok = k >= 0
            late = int((x[ok] > legs * tau_v[k[ok]] + extra_s).sum())
            share = late / int(ok.sum()) if ok.any() else None
            entry |= {"bound": bound_name, "latency_s": extra_s, "later_than_bound": late,
                      "compared": int(ok.sum()), "share_later": share,
                      "epsilon": None if epsilon is None else float(epsilon),
                      "within_epsilon": (None if epsilon is None or share is None
                                         else share <= float(epsilon))}
        out[name] = entry
        out["series"][name] = (t, x)
    if tx:
        out["not_delivered_rate"] = sum(1 for r in tx if r["delivered"] is False) / len(tx)
    late = _answers_by_distance(ctx)
    if late is not None:
        out["answers_by_distance"] = late
    return out


def _answers_by_distance(ctx: _Context) -> dict[str, Any] | None:
    """Late request-answer exchanges per distance band (``offboard.analysis.late_share``),
    from the give-way's request and reception events and both agents' ``/state``."""
    from offboard.analysis.late_share import (
        by_distance,
        exchange_starts,
        late_exchanges,
        merge_bands,
        request_details,
    )

    gw, so = ctx.give_way, ctx.stand_on
    if gw is None or so is None or not gw.has("/state") or not so.has("/state"):
        return None
    ev = [r for r in gw.topics.get("/events", []) if isinstance(r.get("details"), dict)]
    requests = exchange_starts(request_details(r["t"], r["details"])
                               for r in ev if r["type"] == "request")
    if not requests:
        return None
    answers = [(r["t"], r["details"].get("reply_to")) for r in ev if r["type"] == "reception"
               and r["details"].get("used_for_set", True)]
    t_g, p_g = ctx.column(gw, "/state", "t"), ctx.column(gw, "/state", "p")
    p_s = on_times(t_g, ctx.column(so, "/state", "t"), ctx.column(so, "/state", "p"))
    sep = np.linalg.norm(p_g - p_s, axis=1)
    bands = by_distance(late_exchanges(requests, answers, float(t_g[-1])),
                        lambda t: float(np.interp(t, t_g, sep)))
    eps = ctx.param("epsilon")
    return merge_bands([bands], None if eps is None else float(eps))


def _tracking(ctx: _Context) -> dict[str, Any] | None:
    out: dict[str, Any] = {}
    for role, log in ((STAND_ON, ctx.stand_on), (GIVE_WAY, ctx.give_way)):
        if log is None or not log.has("/state"):
            continue
        t, p = ctx.column(log, "/state", "t"), ctx.column(log, "/state", "p")
        ref = None
        if _has_field(log, "/setpoint", "p_ref"):
            ts, pr = ctx.column(log, "/setpoint", "t"), ctx.column(log, "/setpoint", "p_ref")
            ref = on_times(t, ts, pr)
            source = "/setpoint p_ref"
        elif log.has("/trajectory"):
            ref = reference_from_trajectories(log.records("/trajectory"), t)
            source = "/trajectory"
        if ref is None:
            ctx.notes.append(f"{log.agent}: no /setpoint p_ref nor /trajectory: no tracking error")
            continue
        err = np.linalg.norm(p - ref, axis=1)
        i = int(np.nanargmax(err))
        # The vehicle's declared bound the shell flew with (absent in logs before issue 12).
        bound = log.metadata.get(META_FORMAT, {}).get("tracking_bound_m")
        out[role] = {"reference": source, "max_m": float(err[i]), "t_max_s": float(t[i]),
                     "rms_m": float(np.sqrt(np.nanmean(err**2))),
                     "bound_m": None if bound is None else float(bound),
                     "series": {"t_s": t, "error_m": err}}
    if not out:
        return None
    out["max_tracking_error_m"] = max(v["max_m"] for v in out.values())
    return out


def _actuation(ctx: _Context) -> dict[str, Any] | None:
    tilt_limit = ctx.param("tilt_max_deg")
    out: dict[str, Any] = {}
    for log in ctx.logs():
        entry: dict[str, Any] = {}
        if _has_field(log, "/state", "q"):
            tilt = tilt_deg(ctx.column(log, "/state", "q"))
            entry["tilt_deg"] = _quantiles(tilt)
            entry["tilt_limit_deg"] = tilt_limit
            if tilt_limit is not None:
                entry["tilt_over_limit_steps"] = int((tilt > float(tilt_limit)).sum())
        if log.has("/setpoint"):
            recs = log.topics["/setpoint"][:10]
            for name in ("thrust_norm", "thrust_n"):
                if any(name in r for r in recs):
                    thrust = ctx.column(log, "/setpoint", name)
                    entry[name] = _quantiles(thrust)
                    if name == "thrust_norm":
                        # 1 is the SET_ATTITUDE_TARGET maximum: commands at it are saturated.
                        entry["thrust_saturated_steps"] = int((thrust >= 1.0).sum())
        if entry:
            out[log.agent] = entry
    if not out:
        ctx.notes.append("no attitude (/state q) and no thrust (/setpoint) logged")
        return None
    return out


def _loop(ctx: _Context) -> dict[str, Any] | None:
    out: dict[str, Any] = {}
    for log in ctx.logs():
        recs = log.topics.get("/loop")
        if not recs:
            continue
        entry: dict[str, Any] = {"steps": len(recs)}
        for name in ("dt_s", "compute_s"):
            if any(name in r for r in recs[:10]):
                x = ctx.column(log, "/loop", name)
                entry[name] = _quantiles(x) | {"mean": float(np.nanmean(x))}
        entry["overruns"] = sum(1 for r in recs if r.get("overrun"))
        rate_hz = log.metadata.get(META_FORMAT, {}).get("loop_rate_hz")
        if rate_hz is not None:
            entry["nominal_period_s"] = 1.0 / float(rate_hz)
        out[log.agent] = entry
    return out or None


def mode_value_name(key: str, value: Any) -> str:
    """A ``/mode`` field's value in words: ``"armed"``/``"disarmed"``, ``"no heartbeat"``
    before the autopilot's first heartbeat, else the value (phase or PX4 mode name)."""
    if value is None:
        return "no heartbeat"
    if key == "armed":
        return "armed" if value else "disarmed"
    return str(value)


def _mode(ctx: _Context) -> dict[str, Any] | None:
    """Mode and arming timeline per agent from ``/mode`` (docs/run-folder.md)."""
    out: dict[str, Any] = {}
    for log in ctx.logs():
        recs = log.topics.get("/mode")
        if not recs:
            continue
        changes = sorted(({"t_s": float(r.get("t_s", r["t"])), "phase": r.get("phase"),
                           "mode": r.get("mode"), "armed": r.get("armed")} for r in recs),
                         key=lambda c: c["t_s"])
        ends = [changes[-1]["t_s"]] + [float(log.topics[topic][-1]["t"])
                                       for topic in ("/state", "/loop") if log.has(topic)]
        out[log.agent] = {"changes": changes, "t_end_s": max(ends)}
    return out or None


def _duration(ctx: _Context) -> float | None:
    spans = [(log.records("/state")[0]["t"], log.records("/state")[-1]["t"])
             for log in ctx.logs() if log.has("/state")]
    if not spans:
        return None
    return max(b for _, b in spans) - min(a for a, _ in spans)


def _shell(ctx: _Context) -> str | None:
    """The summary's or the logs' ``shell`` (bench, flight); the lockstep's vehicle model."""
    shell = ctx.param("shell")
    if shell is not None:
        return str(shell)
    model = ctx.param("vehicle_model")
    return f"lockstep ({model})" if model is not None else None


def _coverage(ctx: _Context) -> dict[str, Any] | None:
    """:func:`coverage` of this run: the flown span is the mission, ``[0, mission_s]`` (bench
    summary) or ``[0, duration_s]`` (lockstep summary, onboard log metadata)."""
    if not ctx.logs():
        return None
    logged = {log.agent: ((float(log.records("/state")[0]["t"]),
                           float(log.records("/state")[-1]["t"])) if log.has("/state") else None)
              for log in ctx.logs()}
    for role, log in ((STAND_ON, ctx.stand_on), (GIVE_WAY, ctx.give_way)):
        if log is None:
            logged[role] = None
    mission = ctx.param("mission_s") or ctx.param("duration_s")
    cov = coverage(logged, (0.0, float(mission)) if mission else None)
    if not cov["complete"]:
        ctx.notes.append("incomplete run: " + describe_coverage(cov))
    return cov


def _airspace(ctx: _Context) -> dict[str, Any] | None:
    """Flown positions (``/state`` ``p`` of both agents) against the run's airspace (the
    ``airspace`` record of summary.json or of the log metadata): positions inside an
    obstacle or outside the volume, and the least distances [m]."""
    from onboard.planning.airspace import (
        airspace_from_record,
        obstacle_distance_m,
        violation_counts,
        volume_distance_m,
    )

    rec = ctx.param("airspace")
    if rec is None:
        return None
    try:
        space = airspace_from_record(json.loads(rec) if isinstance(rec, str) else rec)
    except (KeyError, TypeError, ValueError) as exc:
        ctx.notes.append(f"airspace record unreadable ({exc}): no obstacle counts")
        return None
    pts = [ctx.column(log, "/state", "p") for log in ctx.logs() if log.has("/state")]
    p = np.concatenate([np.asarray(x, dtype=float).reshape(-1, 3) for x in pts]) if pts \
        else np.zeros((0, 3))
    n_obst, n_vol = violation_counts(space, p)
    d_obst = [float(obstacle_distance_m(o, p).min()) for o in space.obstacles if len(p)]
    return {"obstacle_violations": n_obst, "volume_violations": n_vol,
            "min_obstacle_distance_m": min(d_obst) if d_obst else None,
            "min_volume_distance_m": float(volume_distance_m(space, p).min()) if len(p)
            else None,
            "record": rec if isinstance(rec, dict) else json.loads(rec)}


def _checks(ctx: _Context, m: dict[str, Any]) -> list[Check]:
    """Compare each summary quantity present with its recomputation from the logs."""
    checks: list[Check] = []
    summ = ctx.summary

    def close(name: str, got: Any, tol_abs: float = SUMMARY_ABS_TOL) -> None:
        if name not in summ or got is None:
            return
        want = summ[name]
        ok = (want is not None and math.isclose(float(want), float(got), rel_tol=SUMMARY_REL_TOL,
                                                abs_tol=tol_abs))
        checks.append(Check(name, want, got, tol_abs, ok))

    def equal(name: str, got: Any, want: Any) -> None:
        if name in summ and got is not None:
            checks.append(Check(name, want, got, 0.0, want == got))

    sep = m["separation"]
    if sep is not None:
        for key in ("min_separation_m", "max_separation_m"):
            close(key, sep[key])
        for key in ("violations_min", "violations_max"):
            equal(key, sep[key], summ.get(key))
        for key in ("min_phase_diff_deg", "max_phase_diff_deg"):
            if key in sep:
                close(key, sep[key])
        if "violations_phase" in sep:
            equal("violations_phase", sep["violations_phase"], summ.get("violations_phase"))
    if m["tracking"] is not None:
        close("max_tracking_error_m", m["tracking"]["max_tracking_error_m"])
    if m["messages"] is not None:
        equal("messages", m["messages"]["by_direction_kind"],
              _normalise_counts(summ.get("messages")))
    if m["events"] is not None:
        want = summ.get("events")
        equal("events", m["events"]["by_type"],
              {k: v for k, v in want.items() if v} if isinstance(want, dict) else want)
    if m["airspace"] is not None:
        for key in ("obstacle_violations", "volume_violations"):
            equal(key, m["airspace"][key], summ.get(key))
    dt = _state_step(ctx)
    if m["duration_s"] is not None and dt is not None:
        # The logs hold samples, not the end time: the span can fall short of the scenario
        # duration by up to one control step.
        close("duration_s", m["duration_s"], tol_abs=1.5 * dt)
    return checks


def _state_step(ctx: _Context) -> float | None:
    log = ctx.give_way or ctx.stand_on
    if log is None or len(log.topics.get("/state", [])) < 2:
        return None
    return float(np.median(np.diff(ctx.column(log, "/state", "t"))))


def _normalise_counts(counts: Any) -> Any:
    """Messages in the summary as ``{direction: {kind: n}}`` whichever nesting it used."""
    if not isinstance(counts, dict):
        return counts
    if set(counts) <= {"tx", "rx"}:
        return {d: {k: n for k, n in sorted(v.items()) if n} for d, v in sorted(counts.items())
                if any(v.values())}
    flipped: dict[str, dict[str, int]] = {}
    for kind, by_dir in counts.items():
        if isinstance(by_dir, dict):
            for d, n in by_dir.items():
                if n:
                    flipped.setdefault(d, {})[kind] = n
    return {d: dict(sorted(v.items())) for d, v in sorted(flipped.items())}


def analyze(run_dir: str | Path, ulogs: Sequence[str | Path] = ()) -> Metrics:
    """Metrics of one run folder, recomputed from its logs and checked against its summary.

    Parameters
    ----------
    run_dir : path
        A run folder (docs/run-folder.md).
    ulogs : paths
        PX4 ULog files of the same flight, aligned in time to the run by the altitude
        history (:func:`offboard.analysis.ulog.align_ulog`) and overlaid in the report.

    Returns
    -------
    Metrics
        Time series used for plots are kept under ``series`` keys (numpy arrays); they are
        dropped from ``metrics.json``.
    """
    with gc_paused():  # see gc_paused: the metrics build large arrays from the records
        return _analyze(run_dir, ulogs)


def _analyze(run_dir: str | Path, ulogs: Sequence[str | Path]) -> Metrics:
    run = read_run(run_dir)
    stand_on, give_way = _assign_roles(run)
    notes: list[str] = []
    if run.summary_error:
        notes.append(run.summary_error)
    for role, log in ((STAND_ON, stand_on), (GIVE_WAY, give_way)):
        if log is None:
            notes.append(f"no {role} log (.mcap) in {run.path}")
    ctx = _Context(run, run.summary or {}, stand_on, give_way, notes)
    m: dict[str, Any] = {"separation": _separation(ctx)}
    m["duration_s"] = _duration(ctx)
    m["coverage"] = _coverage(ctx)
    duration = ctx.param("duration_s") or m["duration_s"]
    m |= {"messages": _messages(ctx, duration), "events": _events(ctx), "delay": _delay(ctx),
          "tracking": _tracking(ctx), "actuation": _actuation(ctx), "loop": _loop(ctx),
          "mode": _mode(ctx), "airspace": _airspace(ctx)}
    checks = _checks(ctx, m)
    ulog_results = []
    if ulogs:
        for path in ulogs:
            ulog_results.append(align_ulog(path, give_way or stand_on, notes))
    roles = {r: log.agent for r, log in ((STAND_ON, stand_on), (GIVE_WAY, give_way)) if log}
    series = {"paths": {a: (ctx.column(log, "/state", "t"), ctx.column(log, "/state", "p"))
                        for a, log in run.agents.items() if log.has("/state")},
              "attitude": {a: (ctx.column(log, "/state", "t"), ctx.column(log, "/state", "q"))
                           for a, log in run.agents.items() if _has_field(log, "/state", "q")},
              "prediction_at_events": _predictions_at_events(give_way, m["events"]),
              "velocity": {a: (ctx.column(log, "/state", "t"), ctx.column(log, "/state", "v"))
                           for a, log in run.agents.items() if log.has("/state")},
              "loop": {a: (ctx.column(log, "/loop", "t"), ctx.column(log, "/loop", "dt_s"),
                           ctx.column(log, "/loop", "compute_s"),
                           np.array([bool(r.get("overrun")) for r in log.topics["/loop"]]))
                       for a, log in run.agents.items()
                       if all(_has_field(log, "/loop", f) for f in ("dt_s", "compute_s"))},
              "setpoint": {a: _setpoint_columns(ctx, log) for a, log in run.agents.items()
                           if log.has("/setpoint")}}
    return Metrics(
        run_dir=str(run.path),
        scenario=ctx.param("scenario"),
        seed=ctx.param("seed"),
        shell=_shell(ctx),
        roles=roles,
        losses={a: dataclasses.asdict(log.lost) | {"describe": log.lost.describe()}
                for a, log in run.agents.items()},
        notes=notes,
        separation=m["separation"],
        messages=m["messages"],
        events=m["events"],
        delay=m["delay"],
        tracking=m["tracking"],
        actuation=m["actuation"],
        loop=m["loop"],
        mode=m["mode"],
        coverage=m["coverage"],
        airspace=m["airspace"],
        checks=checks,
        ulog=ulog_results,
        series=series,
    )


#: ``/setpoint`` fields drawn against the state (those a shell logged; docs/run-folder.md).
SETPOINT_FIELDS = ("p_ref", "v_ref", "q_sp", "thrust_norm", "thrust_n")


def _setpoint_columns(ctx: _Context, log: AgentLog) -> dict[str, np.ndarray]:
    """``t`` and every :data:`SETPOINT_FIELDS` column the agent's ``/setpoint`` holds."""
    cols = {"t": ctx.column(log, "/setpoint", "t")}
    for name in SETPOINT_FIELDS:
        if _has_field(log, "/setpoint", name):
            cols[name] = ctx.column(log, "/setpoint", name)
    return cols


#: At most this many prediction sets are drawn, at events spread evenly over the run.
MAX_PREDICTIONS_DRAWN = 12


def _predictions_at_events(log: AgentLog | None, events: dict[str, Any] | None) -> list:
    """``(t, ellipsoids)`` of the give-way's ``/prediction`` record at (or just before) events."""
    if log is None or not log.has("/prediction") or not events:
        return []
    recs = log.topics["/prediction"]
    ts = np.array([r["t"] for r in recs])
    times = np.array([t for t, agent, _ in events["timeline"] if agent == log.agent])
    k = np.unique(np.searchsorted(ts, times, side="right") - 1)
    k = k[k >= 0]
    if len(k) > MAX_PREDICTIONS_DRAWN:
        k = k[np.linspace(0, len(k) - 1, MAX_PREDICTIONS_DRAWN).round().astype(int)]
    return [(float(ts[i]), recs[i]["ellipsoids"]) for i in k]


# --------------------------------------------------------------------------- CLI




