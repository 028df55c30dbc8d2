"""The analysis report: ``metrics.json``, ``report.md`` (PNGs beside it) and a
self-contained ``report.html`` (PNGs embedded), from ``offboard.analysis.metrics.Metrics``.

The report is built once as a list of blocks (heading, paragraph, table, figure) and
rendered twice, so the two files never say different things.
"""

from __future__ import annotations

import base64
import html
import json
from pathlib import Path
from typing import Any

from offboard.analysis.metrics import Metrics, mode_value_name
from onboard.logs.mcap_io import jsonable

__all__ = ["to_json_ready", "write_outputs", "write_report"]


def _drop_series(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _drop_series(v) for k, v in obj.items() if k != "series"}
    if isinstance(obj, list | tuple):
        return [_drop_series(v) for v in obj]
    return obj


def to_json_ready(obj: Any) -> Any:
    """Drop ``series`` (plot data) and turn numpy and non-finite values into JSON values."""
    return jsonable(_drop_series(obj))


def write_outputs(metrics: Metrics, out_dir: str | Path, *, plots: bool = True) -> Path:
    """Write ``metrics.json``, the figures and the report into ``out_dir``; returns report.md."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    data = to_json_ready(metrics.to_dict())
    data["summary_consistent"] = metrics.summary_consistent
    (out / "metrics.json").write_text(json.dumps(data, indent=2, allow_nan=False) + "\n")
    figures: list[Path] = []
    if plots:
        from offboard.analysis.plots import make_figures

        figures = make_figures(metrics, out)
    return write_report(metrics, figures, out)


# --------------------------------------------------------------------------- content


def _fmt(x: Any) -> str:
    if x is None:
        return "n/a"
    if isinstance(x, float):
        return f"{x:.4g}"
    if isinstance(x, dict):
        return ", ".join(f"{k}: {_fmt(v)}" for k, v in x.items())
    return str(x)


def _blocks(m: Metrics, figures: list[Path]) -> list[tuple[str, Any]]:
    b: list[tuple[str, Any]] = [("h1", f"Run analysis: {m.scenario or 'unknown scenario'}"
                                       f" (seed {m.seed})")]
    b.append(("p", f"Run folder `{m.run_dir}`; roles: {_fmt(m.roles) or 'unknown'}."))
    b.append(("h2", "Logs"))
    cov = m.coverage
    if cov is not None:
        t0, t1 = cov["flown_s"]
        verdict = "complete" if cov["complete"] else "**INCOMPLETE**"
        b.append(("p", f"Coverage: {verdict}; flown {t0:.2f}-{t1:.2f} s"
                       + ("" if cov["flown_known"] else " (unknown: the union of the logs)")
                       + (f", all agents logged {cov['common_s'][0]:.2f}-{cov['common_s'][1]:.2f}"
                          " s (the separation's span)" if cov["common_s"] else
                          ", no span logged by all agents") + "."))
    rows = []
    for a, lost in m.losses.items():
        c = (cov or {}).get("agents", {}).get(a)
        span = ("n/a" if not c or c["logged_s"] is None
                else f"{c['logged_s'][0]:.2f}-{c['logged_s'][1]:.2f} s ({100 * c['share']:.0f} %)")
        rows.append([a, lost["describe"], span, lost["chunks_read"], lost["file_bytes"]])
    b.append(("table", (["agent", "state", "logged span (of flown)", "chunks", "bytes"], rows)))
    if m.notes:
        b.append(("h2", "Notes (missing or damaged data)"))
        b.append(("list", m.notes))
    b.append(("h2", "Summary check (summary.json against the logs)"))
    if m.checks:
        b.append(("table", (["quantity", "summary", "from logs", "ok"],
                            [[c.name, _fmt(c.summary), _fmt(c.recomputed),
                              "yes" if c.ok else "**NO**"] for c in m.checks])))
    else:
        b.append(("p", "No summary quantities to check."))
    if m.separation:
        s = m.separation
        b.append(("h2", "Separation"))
        rows = [["band [m]", f"[{_fmt(s['s_min_m'])}, {_fmt(s['s_max_m'])}]"],
                ["min [m] at t [s]", f"{_fmt(s['min_separation_m'])} at "
                                     f"{_fmt(s['t_min_separation_s'])}"],
                ["max [m] at t [s]", f"{_fmt(s['max_separation_m'])} at "
                                     f"{_fmt(s['t_max_separation_s'])}"],
                ["steps below s_min", s["violations_min"]],
                ["steps above s_max", s["violations_max"]]]
        if "gamma_deg" in s:
            rows += [["gamma [deg]", _fmt(s["gamma_deg"])],
                     ["max |phase - 180| [deg]", _fmt(s["max_phase_error_deg"])],
                     ["steps outside 180 ± gamma", s["violations_phase"]]]
        b.append(("table", (["quantity", "value"], rows)))
        for key, label in (("violation_intervals_min_s", "below s_min"),
                           ("violation_intervals_max_s", "above s_max"),
                           ("violation_intervals_phase_s", "outside 180 ± gamma")):
            if s.get(key):
                b.append(("p", f"Intervals {label} [s]: " + ", ".join(
                    f"{a:.3f}-{z:.3f}" for a, z in s[key][:20])
                    + (" ..." if len(s[key]) > 20 else "")))
    if m.messages:
        msg = m.messages
        b.append(("h2", "Messages"))
        rows = [[d, k, n] for d, kinds in msg["by_direction_kind"].items()
                for k, n in kinds.items()]
        b.append(("table", (["direction", "kind", "count"], rows)))
        b.append(("p", f"{msg['tx_total']} packets sent ({msg['tx_not_delivered']} known not "
                       f"delivered, {msg['rx_rejected']} received packets rejected), against "
                       f"{_fmt(msg['baseline_count'])} for periodic broadcasting at "
                       f"{msg['baseline_rate_hz']:.0f} Hz: "
                       f"ratio {_fmt(msg['ratio_to_baseline'])}."))
    if m.events:
        ev = m.events
        b.append(("h2", "Events"))
        b.append(("table", (["type", "count"], [[k, n] for k, n in ev["by_type"].items()])))
        b.append(("p", f"Minimum time between distinct give-way event instants: "
                       f"{_fmt(ev['min_inter_event_s_give_way'])} s."))
        if ev["timeline"]:
            b.append(("table", (["t [s]", "agent", "type"],
                                [[f"{t:.3f}", a, k] for t, a, k in ev["timeline"][:50]])))
    if m.mode:
        b.append(("h2", "Mode and arming"))
        b.append(("p", "Every change of the onboard supervisor's phase, the autopilot's mode or "
                       "its arming (/mode); negative times are pre-flight."))
        b.append(("table", (["t [s]", "agent", "supervisor phase", "autopilot mode", "arming"],
                            [[f"{c['t_s']:.3f}", a, c["phase"], mode_value_name("mode", c["mode"]),
                              mode_value_name("armed", c["armed"])]
                             for a, entry in sorted(m.mode.items())
                             for c in entry["changes"]])))
    for title, group in (("Delay estimate", m.delay), ("Tracking error", m.tracking),
                         ("Tilt and thrust", m.actuation), ("Loop timing", m.loop)):
        if group:
            b.append(("h2", title))
            b.append(("table", (["item", "value"],
                                [[k, _fmt(to_json_ready(v))] for k, v in group.items()
                                 if k != "series"])))
    for u in m.ulog:
        b.append(("h2", f"ULog {Path(u['path']).name}"))
        b.append(("p", f"topics {', '.join(u['topics']) or 'none'}; time offset "
                       f"{_fmt(u.get('offset_s'))} s (correlation {_fmt(u.get('correlation'))})"))
    if figures:
        b.append(("h2", "Figures"))
        b += [("figure", f) for f in figures]
    return b


# --------------------------------------------------------------------------- rendering


def _markdown(blocks: list[tuple[str, Any]]) -> str:
    lines: list[str] = []
    for kind, body in blocks:
        if kind == "h1":
            lines += [f"# {body}", ""]
        elif kind == "h2":
            lines += [f"## {body}", ""]
        elif kind == "p":
            lines += [body, ""]
        elif kind == "list":
            lines += [f"- {x}" for x in body] + [""]
        elif kind == "table":
            head, rows = body
            lines.append("| " + " | ".join(head) + " |")
            lines.append("|" + "---|" * len(head))
            lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
            lines.append("")
        elif kind == "figure":
            lines += [f"![{body.stem}]({body.name})", ""]
    return "\n".join(lines)


def _html(blocks: list[tuple[str, Any]]) -> str:
    e = html.escape
    parts = ["<!doctype html><html><head><meta charset='utf-8'><title>giveway analysis</title>",
             "<style>body{font-family:sans-serif;max-width:1000px;margin:auto}"
             "table{border-collapse:collapse}td,th{border:1px solid #ccc;padding:2px 6px}"
             "img{max-width:100%}</style></head><body>"]
    for kind, body in blocks:
        if kind in ("h1", "h2"):
            parts.append(f"<{kind}>{e(body)}</{kind}>")
        elif kind == "p":
            parts.append(f"<p>{e(body)}</p>")
        elif kind == "list":
            parts.append("<ul>" + "".join(f"<li>{e(str(x))}</li>" for x in body) + "</ul>")
        elif kind == "table":
            head, rows = body
            parts.append("<table><tr>" + "".join(f"<th>{e(h)}</th>" for h in head) + "</tr>")
            parts += ["<tr>" + "".join(f"<td>{e(str(c))}</td>" for c in r) + "</tr>"
                      for r in rows]
            parts.append("</table>")
        elif kind == "figure":
            data = base64.b64encode(body.read_bytes()).decode()
            parts.append(f"<p><img alt='{e(body.stem)}' src='data:image/png;base64,{data}'></p>")
    parts.append("</body></html>")
    return "\n".join(parts)


def write_report(metrics: Metrics, figures: list[Path], out_dir: str | Path) -> Path:
    """Write ``report.md`` and ``report.html`` into ``out_dir``; returns the Markdown path."""
    out = Path(out_dir)
    blocks = _blocks(metrics, figures)
    (out / "report.html").write_text(_html(blocks), encoding="utf-8")
    path = out / "report.md"
    path.write_text(_markdown(blocks), encoding="utf-8")
    return path
