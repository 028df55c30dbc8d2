"""Figures of a run's analysis (PNG), drawn from ``offboard.analysis.metrics.Metrics``: the
method's (separation, phase, paths, delays, messages, tracking error) here, each vehicle's
(state against setpoint, loop timing, mode and arming, ULog) in
``offboard.analysis.vehicle_plots``. :func:`make_figures` draws them all.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Ellipse, Rectangle
from matplotlib.ticker import MaxNLocator

from offboard.analysis.figure_base import save_figures, thin, title
from offboard.analysis.metrics import Metrics

__all__ = [
    "delay_figure",
    "make_figures",
    "messages_figure",
    "phase_figure",
    "separation_figure",
    "top_view_figure",
    "tracking_figure",
    "trajectories_3d_figure",
]

_EVENT_COLOURS = {
    "request": "tab:blue",
    "reception": "tab:green",
    "proactive_change": "tab:orange",
    "reactive_change": "tab:red",
    "delay_update": "tab:purple",
    "return": "tab:gray",
}


def _event_raster(ax: Any, metrics: Metrics) -> None:
    """Events as a raster: one row of ticks per agent and event type, under the curve."""
    rows: dict[tuple[str, str], list[float]] = {}
    for t, agent, kind in (metrics.events or {}).get("timeline", []):
        rows.setdefault((agent, kind), []).append(t)
    keys = sorted(rows, reverse=True)  # top to bottom in name order
    for y, key in enumerate(keys):
        ax.plot(rows[key], [y] * len(rows[key]), "|", ms=7, mew=0.8,
                color=_EVENT_COLOURS.get(key[1], "black"))
    ax.set_yticks(range(len(keys)), [f"{a}: {k} ({len(rows[(a, k)])})" for a, k in keys],
                  fontsize=7)
    ax.set_ylim(-0.6, len(keys) - 0.4)
    ax.set(xlabel="t [s]")
    ax.grid(axis="x", lw=0.3, alpha=0.5)


def _with_raster(metrics: Metrics, height: float) -> tuple[Figure, Any, Any | None]:
    """A figure with the main axes and, if there are events, a compact raster below it."""
    n_kinds = len({(agent, kind) for _, agent, kind in (metrics.events or {}).get("timeline",
                                                                                  [])})
    fig = Figure(figsize=(9, height + (0.25 * n_kinds + 0.3 if n_kinds else 0.0)),
                 layout="constrained")
    if not n_kinds:
        return fig, fig.add_subplot(), None
    ax, raster = fig.subplots(2, 1, sharex=True, gridspec_kw={
        "height_ratios": [height, 0.25 * n_kinds + 0.3]})
    _event_raster(raster, metrics)
    return fig, ax, raster


def separation_figure(metrics: Metrics) -> Figure | None:
    """Separation against the band: legend in words with units, breach shading, events."""
    sep = metrics.separation
    if sep is None:
        return None
    t, s = thin(sep["series"]["t_s"], sep["series"]["separation_m"])
    fig, ax, raster = _with_raster(metrics, 3.5)
    ax.plot(t, s, color="black", lw=1.0, label="separation s(t) [m]")
    for key, name, style in (("s_min_m", "s_min", "--"), ("s_max_m", "s_max", ":")):
        if sep.get(key) is not None:
            ax.axhline(sep[key], color="tab:red", ls=style, lw=1.0,
                       label=f"{name} = {sep[key]:.3g} m")
    breaches = sep["violation_intervals_min_s"] + sep["violation_intervals_max_s"]
    n_steps = (sep.get("violations_min") or 0) + (sep.get("violations_max") or 0)
    for k, (a, b) in enumerate(breaches):
        ax.axvspan(a, b, color="tab:red", alpha=0.2,
                   label=f"outside the band ({n_steps} steps)" if k == 0 else None)
    ax.set(ylabel="separation [m]", title=title(metrics, "Separation against the band"))
    if raster is None:
        ax.set(xlabel="t [s]")
    ax.legend(loc="best", fontsize=7)
    return fig


def phase_figure(metrics: Metrics) -> Figure | None:
    """Formation phase difference against ``180 +- gamma`` (1.3), events below."""
    sep = metrics.separation
    if sep is None or "phase_difference_deg" not in sep["series"]:
        return None
    t, d = thin(sep["series"]["t_s"], sep["series"]["phase_difference_deg"])
    fig, ax, raster = _with_raster(metrics, 3.0)
    ax.plot(t, d, color="black", lw=1.0, label="phase difference [deg]")
    g = sep["gamma_deg"]
    ax.axhspan(180.0 - g, 180.0 + g, color="tab:green", alpha=0.15,
               label=f"180 ± gamma = 180 ± {g:g} deg")
    ax.set(ylabel="phase difference [deg]", title=title(metrics, "Formation phase"))
    if raster is None:
        ax.set(xlabel="t [s]")
    ax.legend(loc="best", fontsize=7)
    return fig


#: Time ticks along the paths of the top view [s].
TOP_VIEW_TICK_S = 5.0


#: Time ticks closer than this share of the paths' extent share one label ("50-60": it
#: hovered there), so the labels of a hover do not print over each other.
TOP_VIEW_LABEL_GAP = 0.02


def _tick_labels(ticks: np.ndarray, xy: np.ndarray, gap_m: float) -> list[tuple[str, int]]:
    """``(label, index)`` per group of consecutive ticks within ``gap_m`` of the group's
    first one: ``"50"`` alone, ``"50-60"`` for a group, placed at the first."""
    out: list[tuple[str, int]] = []
    first = 0
    for j in range(1, len(ticks) + 1):
        if j == len(ticks) or np.linalg.norm(xy[j] - xy[first]) > gap_m:
            last = j - 1
            text = f"{ticks[first]:g}" if last == first else f"{ticks[first]:g}-{ticks[last]:g}"
            out.append((text, first))
            first = j
    return out


def top_view_figure(metrics: Metrics) -> Figure | None:
    """Top view: both paths with time ticks every :data:`TOP_VIEW_TICK_S`, start and end
    markers, prediction sets at events; equal aspect, one legend entry per kind."""
    paths = metrics.series.get("paths", {})
    if not paths:
        return None
    preds = metrics.series.get("prediction_at_events", [])
    fig = Figure(figsize=(7, 7), layout="constrained")
    ax = fig.add_subplot()
    allp = np.concatenate([p[:, :2] for _, p in paths.values()])
    gap_m = TOP_VIEW_LABEL_GAP * float(np.ptp(allp, axis=0).max())
    for k, (agent, (t, p)) in enumerate(paths.items()):
        (line,) = ax.plot(*thin(p[:, 0], p[:, 1]), lw=1.0, color=f"C{k}",
                          label=f"{agent} path")  # C{k}: the same colour in the 3-D view
        ticks = np.arange(np.ceil(t[0] / TOP_VIEW_TICK_S), np.floor(t[-1] / TOP_VIEW_TICK_S) + 1)
        ticks = ticks * TOP_VIEW_TICK_S
        i = np.clip(np.searchsorted(t, ticks), 0, len(t) - 1)
        ax.plot(p[i, 0], p[i, 1], ".", ms=5, color=line.get_color(),
                label=f"every {TOP_VIEW_TICK_S:g} s" if k == 0 else None)
        for text, j in _tick_labels(ticks, p[i, :2], gap_m):
            ax.annotate(text, (p[i[j], 0], p[i[j], 1]), fontsize=6, xytext=(2, 2),
                        textcoords="offset points", color=line.get_color())
        ax.plot(p[0, 0], p[0, 1], "o", mfc="none", mec="black", ms=8,
                label="start" if k == 0 else None)
        ax.plot(p[-1, 0], p[-1, 1], "s", mfc="none", mec="black", ms=8,
                label="end" if k == 0 else None)
    for k, (_, ellipsoids) in enumerate(preds):
        for j, e in enumerate(ellipsoids):
            c, q = np.asarray(e["center"], float), np.asarray(e["shape"], float)
            # The top-view shadow of {x: (x-c)^T Q^-1 (x-c) <= 1} is the ellipse of Q's
            # horizontal 2x2 block (projection of an ellipsoid = ellipse of the sub-matrix).
            w, v = np.linalg.eigh(q[:2, :2])
            w = np.sqrt(np.clip(w, 0.0, None))
            angle = np.degrees(np.arctan2(v[1, 1], v[0, 1]))
            ax.add_patch(Ellipse(c[:2], 2 * w[1], 2 * w[0], angle=angle, fill=False,
                                 color="tab:purple", lw=0.7, alpha=0.7,
                                 label="P_S at events" if k == j == 0 else None))
    _draw_airspace(ax, metrics.airspace, paths)
    ax.set(xlabel="x east [m]", ylabel="y north [m]", title=title(metrics, "Top view (ENU)"))
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(loc="best", fontsize=7)
    return fig


#: The 3-D view shows the paths' box widened by this much on every side [m].
TRAJECTORIES_3D_MARGIN_M = 1.0


def _draw_airspace(ax: Any, airspace: dict | None, paths: dict) -> None:
    """Obstacles (grey) and the flight volume (dashed) in the top view. A default volume
    (100 m beyond the waypoints) would dwarf the paths: it is drawn only when it reaches
    within a tenth of the paths' span of them."""
    if not airspace:
        return
    rec = airspace["record"]
    for k, o in enumerate(rec["obstacles"]):
        label = "obstacles" if k == 0 else None
        if o["kind"] == "box":
            (x0, y0, _), (x1, y1, _) = o["min_m"], o["max_m"]
            ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, color="0.6", alpha=0.6,
                                   label=label))
        else:
            ax.add_patch(Circle(o["center_m"], o["radius_m"], color="0.6", alpha=0.6,
                                label=label))
    pts = np.concatenate([p[:, :2] for _, p in paths.values()])
    lo, hi = np.asarray(rec["volume_min_m"][:2]), np.asarray(rec["volume_max_m"][:2])
    span = float(np.ptp(pts, axis=0).max()) if len(pts) else 0.0
    if np.min(np.concatenate([pts.min(axis=0) - lo, hi - pts.max(axis=0)])) <= 0.1 * span:
        ax.add_patch(Rectangle(lo, *(hi - lo), fill=False, ls="--", color="0.3",
                               label="flight volume"))


def trajectories_3d_figure(metrics: Metrics) -> Figure | None:
    """Both paths in 3-D with the prediction sets at events, at equal aspect (a metre is a
    metre on every axis, so a flat relay looks flat), the view on the paths."""
    paths = metrics.series.get("paths", {})
    if not paths:
        return None
    preds = metrics.series.get("prediction_at_events", [])
    fig = Figure(figsize=(9, 6), layout="constrained")
    ax = fig.add_subplot(projection="3d")
    points = []
    for k, (agent, (_, p)) in enumerate(paths.items()):
        (p,) = thin(p)
        ax.plot(p[:, 0], p[:, 1], p[:, 2], lw=1.0, color=f"C{k}", label=f"{agent} path")
        points.append(p)
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, 16), np.linspace(0, np.pi, 9))
    sphere = np.stack([np.cos(u) * np.sin(v), np.sin(u) * np.sin(v), np.cos(v)], axis=-1)
    for k, (_, ellipsoids) in enumerate(preds):
        for j, e in enumerate(ellipsoids):
            c, q = np.asarray(e["center"], float), np.asarray(e["shape"], float)
            w, vecs = np.linalg.eigh(q)
            a = vecs * np.sqrt(np.clip(w, 0.0, None))  # maps the unit sphere onto the set
            xyz = sphere @ a.T + c
            # Clipped to the paths' box: a set grown over a long delay (tens of metres)
            # would otherwise shrink both paths to a few pixels.
            ax.plot_wireframe(xyz[..., 0], xyz[..., 1], xyz[..., 2], color="tab:purple",
                              lw=0.3, alpha=0.4, axlim_clip=True,
                              label="P_S at events (clipped to the view)" if k == j == 0
                              else None)
    allp = np.concatenate(points)
    margin = TRAJECTORIES_3D_MARGIN_M
    lo, hi = allp.min(axis=0) - margin, allp.max(axis=0) + margin
    mid, half = (lo + hi) / 2.0, (hi - lo) / 2.0
    ax.set(xlim=(mid[0] - half[0], mid[0] + half[0]), ylim=(mid[1] - half[1], mid[1] + half[1]),
           zlim=(mid[2] - half[2], mid[2] + half[2]))
    ax.set_box_aspect(tuple(half))
    # Few ticks on the short axes: at equal aspect a flat one would print them as a smear.
    for axis, n in ((ax.xaxis, 6), (ax.yaxis, 4), (ax.zaxis, 3)):
        axis.set_major_locator(MaxNLocator(n))
    ax.set(xlabel="x east [m]", ylabel="y north [m]", zlabel="z up [m]",
           title=title(metrics, "Trajectories (ENU)"))
    ax.legend(loc="best", fontsize=7)
    return fig


def delay_figure(metrics: Metrics) -> Figure | None:
    """Measured delays against their bounds in ms: round trips against ``2 tau_max +
    latency`` (what the event generator plans with), one-way delays against ``tau_max``;
    the late shares against ``epsilon`` in the legend."""
    d = metrics.delay
    if d is None or not d["series"]:
        return None
    fig = Figure(figsize=(9, 3.5), layout="constrained")
    ax = fig.add_subplot()
    ser = d["series"]
    styles = {"one_way_delay_s": (".", "tab:gray", "one-way delay", 1.0, ":"),
              "round_trip_s": ("x", "tab:blue", "round trip", 2.0, "-")}
    for name, (marker, colour, what, legs, ls) in styles.items():
        if name not in ser:
            continue
        entry = d.get(name, {})
        share = entry.get("share_later")
        eps = entry.get("epsilon")
        late = "" if share is None else f", {100 * share:.2g} % late" + (
            "" if eps is None else f" (epsilon {100 * eps:.2g} %)")
        t, x = thin(*ser[name])
        ax.plot(t, 1e3 * np.asarray(x), marker, ms=3, color=colour,
                label=f"measured {what} [ms]{late}")
        if "tau_t_s" in ser and entry.get("bound"):
            bound_ms = 1e3 * (legs * np.asarray(ser["tau_max_s"]) + entry.get("latency_s", 0.0))
            ax.step(ser["tau_t_s"], bound_ms, where="post", color="tab:red", ls=ls,
                    label=f"bound {entry['bound']} [ms]")
    ax.set(xlabel="t [s]", ylabel="delay [ms]",
           title=title(metrics, "Measured delays against the delay bound"))
    ax.legend(loc="best", fontsize=7)
    return fig


def messages_figure(metrics: Metrics) -> Figure | None:
    """Every datagram as a tick, one row per agent, direction and kind; the ones sent and
    not delivered as crosses; the count against periodic broadcasting in the title."""
    m = metrics.messages
    if m is None:
        return None
    rows = sorted({(agent, direction, kind) for _, agent, direction, kind, _ in m["timeline"]})
    fig = Figure(figsize=(9, 0.8 + 0.35 * len(rows)), layout="constrained")
    ax = fig.add_subplot()
    any_lost = False
    for y, row in enumerate(rows):
        ts = [t for t, *rest in m["timeline"] if tuple(rest[:3]) == row and rest[3] is not False]
        lost = [t for t, *rest in m["timeline"] if tuple(rest[:3]) == row and rest[3] is False]
        ax.plot(ts, [y] * len(ts), "|", color="tab:blue", ms=8,
                label="sent or received" if y == 0 else None)
        ax.plot(lost, [y] * len(lost), "x", color="tab:red", ms=5,
                label=None if any_lost or not lost else "sent, not delivered")
        any_lost = any_lost or bool(lost)
    ax.set_yticks(range(len(rows)), [" ".join(r) for r in rows], fontsize=7)
    # Two lines: the comparison with the baseline does not fit beside the run's name.
    ax.set(xlabel="t [s]", title=title(metrics, "Messages") + (
        f"\n{m['tx_total']} sent against {m['baseline_count'] or 0:.0f} for periodic "
        f"broadcasting at {m['baseline_rate_hz']:.0f} Hz"))
    ax.legend(loc="upper right", fontsize=7)
    return fig


def tracking_figure(metrics: Metrics) -> Figure | None:
    """Tracking error of each agent against the reference it tracked."""
    tr = metrics.tracking
    if tr is None:
        return None
    fig = Figure(figsize=(9, 3.5), layout="constrained")
    ax = fig.add_subplot()
    for role, entry in tr.items():
        if isinstance(entry, dict):
            t, e = thin(entry["series"]["t_s"], entry["series"]["error_m"])
            ax.plot(t, e, lw=1.0, label=f"{role} ({entry['reference']})")
    ax.set(xlabel="t [s]", ylabel="|p - p_ref| [m]", title=title(metrics, "Tracking error"))
    ax.legend(loc="best", fontsize=7)
    return fig


def make_figures(metrics: Metrics, out_dir: str | Path) -> list[Path]:
    """Draw every figure the metrics support into ``out_dir``; returns the PNG paths."""
    from offboard.analysis.vehicle_plots import vehicle_figures

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    return save_figures(out, (
        (separation_figure(metrics), "separation.png"), (phase_figure(metrics), "phase.png"),
        (top_view_figure(metrics), "top_view.png"),
        (trajectories_3d_figure(metrics), "trajectories_3d.png"),
        (delay_figure(metrics), "delay.png"), (messages_figure(metrics), "messages.png"),
        (tracking_figure(metrics), "tracking.png"))) + vehicle_figures(metrics, out)
