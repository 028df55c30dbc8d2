"""Figures of a run's analysis (PNG), drawn from ``offboard.analysis.metrics.Metrics``.

Uses matplotlib's object API with the Agg canvas (``Figure`` + ``FigureCanvasAgg``), so it
never touches pyplot's global state or needs a display. Long series are decimated for
drawing only (``MAX_POINTS``); every metric is computed on the full data.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Ellipse, Rectangle

from offboard.analysis.metrics import Metrics

__all__ = [
    "delay_figure",
    "attitude_thrust_figure",
    "loop_figure",
    "make_figures",
    "reference_figure",
    "phase_figure",
    "separation_figure",
    "title",
    "top_view_figure",
    "trajectories_3d_figure",
]

MAX_POINTS = 20_000  # per line: beyond this a PNG shows nothing more, only draws slower
DPI = 110
_EVENT_COLOURS = {
    "request": "tab:blue",
    "reception": "tab:green",
    "proactive_change": "tab:orange",
    "reactive_change": "tab:red",
    "delay_update": "tab:purple",
    "return": "tab:gray",
}


def _thin(*arrays: np.ndarray) -> tuple[np.ndarray, ...]:
    n = len(arrays[0])
    step = max(1, n // MAX_POINTS)
    return tuple(a[::step] for a in arrays)


def _save(fig: Figure, path: Path) -> Path:
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=DPI)  # constrained layout: one draw, not two as with "tight"
    return path


def title(metrics: Metrics, what: str) -> str:
    """``what`` and the run it shows: scenario, seed and shell, in every figure's title."""
    run = ", ".join(x for x in (metrics.scenario or "unknown scenario",
                                f"seed {metrics.seed}" if metrics.seed is not None else "",
                                metrics.shell or "") if x)
    return f"{what} ({run})"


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
    t, s = _thin(sep["series"]["t_s"], sep["series"]["separation_m"])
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
    t, d = _thin(sep["series"]["t_s"], sep["series"]["phase_difference_deg"])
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


def _separation(metrics: Metrics, out: Path) -> list[Path]:
    paths = []
    for fig, name in ((separation_figure(metrics), "separation.png"),
                      (phase_figure(metrics), "phase.png")):
        if fig is not None:
            paths.append(_save(fig, out / name))
    return paths


#: Time ticks along the paths of the top view [s].
TOP_VIEW_TICK_S = 5.0


def top_view_figure(metrics: Metrics) -> Figure | None:
    """Top view: both paths with time ticks every :data:`TOP_VIEW_TICK_S`, start and end
    markers, prediction sets at events; equal aspect, one legend entry per kind."""
    paths = metrics.series.get("paths", {})
    if not paths:
        return None
    preds = metrics.series.get("prediction_at_events", [])
    fig = Figure(figsize=(7, 7), layout="constrained")
    ax = fig.add_subplot()
    for k, (agent, (t, p)) in enumerate(paths.items()):
        (line,) = ax.plot(*_thin(p[:, 0], p[:, 1]), lw=1.0, color=f"C{k}",
                          label=f"{agent} path")  # C{k}: the same colour in the 3-D view
        ticks = np.arange(np.ceil(t[0] / TOP_VIEW_TICK_S), np.floor(t[-1] / TOP_VIEW_TICK_S) + 1)
        ticks = ticks * TOP_VIEW_TICK_S
        i = np.clip(np.searchsorted(t, ticks), 0, len(t) - 1)
        ax.plot(p[i, 0], p[i, 1], ".", ms=5, color=line.get_color(),
                label=f"every {TOP_VIEW_TICK_S:g} s" if k == 0 else None)
        for ti, j in zip(ticks, i, strict=True):
            ax.annotate(f"{ti:g}", (p[j, 0], p[j, 1]), fontsize=6, xytext=(2, 2),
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
    metre on every axis, so a flat relay looks flat)."""
    paths = metrics.series.get("paths", {})
    if not paths:
        return None
    preds = metrics.series.get("prediction_at_events", [])
    fig = Figure(figsize=(7, 6), layout="constrained")
    ax = fig.add_subplot(projection="3d")
    points = []
    for k, (agent, (_, p)) in enumerate(paths.items()):
        (p,) = _thin(p)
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
            ax.plot_wireframe(xyz[..., 0], xyz[..., 1], xyz[..., 2], color="tab:purple",
                              lw=0.3, alpha=0.4, label="P_S at events" if k == j == 0 else None)
            points.append(xyz.reshape(-1, 3))
    allp = np.concatenate(points)
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    mid, half = (lo + hi) / 2.0, np.maximum((hi - lo) / 2.0, 0.05)  # 5 cm: a hover is a dot
    ax.set(xlim=(mid[0] - half[0], mid[0] + half[0]), ylim=(mid[1] - half[1], mid[1] + half[1]),
           zlim=(mid[2] - half[2], mid[2] + half[2]))
    ax.set_box_aspect(tuple(half))
    ax.set(xlabel="x [m]", ylabel="y [m]", zlabel="z [m]",
           title=title(metrics, "Trajectories (ENU)"))
    ax.legend(loc="best", fontsize=7)
    return fig


def _paths(metrics: Metrics, out: Path) -> list[Path]:
    result = []
    for fig, name in ((top_view_figure(metrics), "top_view.png"),
                      (trajectories_3d_figure(metrics), "trajectories_3d.png")):
        if fig is not None:
            result.append(_save(fig, out / name))
    return result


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
        t, x = _thin(*ser[name])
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


def _delay(metrics: Metrics, out: Path) -> list[Path]:
    fig = delay_figure(metrics)
    return [] if fig is None else [_save(fig, out / "delay.png")]


def _messages(metrics: Metrics, out: Path) -> list[Path]:
    m = metrics.messages
    if m is None:
        return []
    rows = sorted({(agent, direction, kind) for _, agent, direction, kind, _ in m["timeline"]})
    fig = Figure(figsize=(9, 0.8 + 0.35 * len(rows)), layout="constrained")
    ax = fig.add_subplot()
    for y, row in enumerate(rows):
        ts = [t for t, *rest in m["timeline"] if tuple(rest[:3]) == row and rest[3] is not False]
        lost = [t for t, *rest in m["timeline"] if tuple(rest[:3]) == row and rest[3] is False]
        ax.plot(ts, [y] * len(ts), "|", color="tab:blue", ms=8)
        ax.plot(lost, [y] * len(lost), "x", color="tab:red", ms=5)
    ax.set_yticks(range(len(rows)), [" ".join(r) for r in rows], fontsize=7)
    ax.set(xlabel="t [s]", title=title(
        metrics, f"Messages (x = lost); {m['tx_total']} sent against "
                 f"{m['baseline_count'] or 0:.0f} for the {m['baseline_rate_hz']:.0f} Hz baseline"))
    return [_save(fig, out / "messages.png")]


def _tracking(metrics: Metrics, out: Path) -> list[Path]:
    tr = metrics.tracking
    if tr is None:
        return []
    fig = Figure(figsize=(9, 3.5), layout="constrained")
    ax = fig.add_subplot()
    for role, entry in tr.items():
        if isinstance(entry, dict):
            t, e = _thin(entry["series"]["t_s"], entry["series"]["error_m"])
            ax.plot(t, e, lw=1.0, label=f"{role} ({entry['reference']})")
    ax.set(xlabel="t [s]", ylabel="|p - p_ref| [m]", title=title(metrics, "Tracking error"))
    ax.legend(loc="best", fontsize=7)
    return [_save(fig, out / "tracking.png")]


def reference_figure(metrics: Metrics) -> Figure | None:
    """Per axis (east, north, up), position and velocity of each agent against the
    reference it tracked (``/setpoint`` ``p_ref``, ``v_ref``)."""
    refs = {a: sp for a, sp in metrics.series.get("setpoint", {}).items() if "p_ref" in sp}
    if not refs:
        return None
    fig = Figure(figsize=(11, 7), layout="constrained")
    axes = fig.subplots(3, 2, sharex=True)
    for k, (agent, sp) in enumerate(sorted(refs.items())):
        t, p = metrics.series["paths"][agent]
        _, v = metrics.series["velocity"][agent]
        for col, (state, ref, unit) in enumerate(((p, "p_ref", "m"), (v, "v_ref", "m/s"))):
            if ref not in sp:
                continue
            for i, axis in enumerate(("east", "north", "up")):
                ax = axes[i, col]
                ax.plot(*_thin(t, state[:, i]), lw=1.0, color=f"C{k}", label=agent)
                ax.plot(*_thin(sp["t"], sp[ref][:, i]), lw=0.8, ls="--", color=f"C{k}",
                        label=f"{agent} reference")
                ax.set(ylabel=f"{axis} [{unit}]")
    axes[0, 0].set(title="position [m] against the reference")
    axes[0, 1].set(title="velocity [m/s] against the reference")
    for ax in axes[-1]:
        ax.set(xlabel="t [s]")
    axes[0, 0].legend(loc="best", fontsize=7)
    fig.suptitle(title(metrics, "Tracking per axis"))
    return fig


def attitude_thrust_figure(metrics: Metrics) -> Figure | None:
    """Tilt against the attitude setpoint's tilt, and the thrust command, per agent."""
    from offboard.analysis.series import tilt_deg

    sps = {a: sp for a, sp in metrics.series.get("setpoint", {}).items()
           if "q_sp" in sp or "thrust_norm" in sp or "thrust_n" in sp}
    if not sps:
        return None
    fig = Figure(figsize=(9, 5.5), layout="constrained")
    ax, ax2 = fig.subplots(2, 1, sharex=True)
    thrust_unit = None
    for k, (agent, sp) in enumerate(sorted(sps.items())):
        q = metrics.series.get("attitude", {}).get(agent)
        if q is not None:
            ax.plot(*_thin(q[0], tilt_deg(q[1])), lw=1.0, color=f"C{k}", label=f"{agent} tilt")
        if "q_sp" in sp:
            ax.plot(*_thin(sp["t"], tilt_deg(sp["q_sp"])), lw=0.8, ls="--", color=f"C{k}",
                    label=f"{agent} tilt setpoint")
        # Normalised thrust (SET_ATTITUDE_TARGET, [0, 1]) where logged, else newtons; one
        # unit per axis, so a run mixing both shows the normalised one.
        name = "thrust_norm" if "thrust_norm" in sp else "thrust_n" if "thrust_n" in sp else None
        if name is not None and (thrust_unit is None or name == thrust_unit):
            thrust_unit = name
            ax2.plot(*_thin(sp["t"], sp[name]), lw=0.8, color=f"C{k}", label=f"{agent} {name}")
    ax.set(ylabel="tilt [deg]", title=title(metrics, "Attitude and thrust against the setpoint"))
    ax2.set(xlabel="t [s]", ylabel={"thrust_norm": "thrust command [0, 1]",
                                    "thrust_n": "thrust command [N]"}.get(thrust_unit, ""))
    for a in (ax, ax2):
        if a.get_legend_handles_labels()[0]:
            a.legend(loc="best", fontsize=7)
    return fig


def loop_figure(metrics: Metrics) -> Figure | None:
    """Control loop timing per agent (``/loop``: bench and flight): period and compute time."""
    loops = metrics.series.get("loop", {})
    if not loops:
        return None
    fig = Figure(figsize=(9, 3.5), layout="constrained")
    ax = fig.add_subplot()
    for k, (agent, (t, dt, compute)) in enumerate(sorted(loops.items())):
        ax.plot(*_thin(t, 1e3 * dt), ".", ms=2, color=f"C{k}", label=f"{agent} period [ms]")
        ax.plot(*_thin(t, 1e3 * compute), ".", ms=2, color=f"C{k}", alpha=0.4,
                label=f"{agent} compute [ms]")
    ax.set(xlabel="t [s]", ylabel="time [ms]", title=title(metrics, "Control loop timing"))
    ax.legend(loc="best", fontsize=7)
    return fig


def _extra(metrics: Metrics, out: Path) -> list[Path]:
    paths = []
    for fig, name in ((reference_figure(metrics), "tracking_axes.png"),
                      (attitude_thrust_figure(metrics), "attitude_thrust.png"),
                      (loop_figure(metrics), "loop.png")):
        if fig is not None:
            paths.append(_save(fig, out / name))
    return paths


def _ulog(metrics: Metrics, out: Path) -> list[Path]:
    """Per ULog: altitude (the alignment signal) and tilt, ours against the autopilot's.

    Tilt is the angle between body z and the vertical, the same in NED/FRD and ENU/FLU,
    so the ULog quaternions need no frame change for it.
    """
    from offboard.analysis.series import tilt_deg

    result = []
    paths = metrics.series.get("paths", {})
    for k, u in enumerate(metrics.ulog):
        ser = u.get("series")
        if not ser or u.get("agent") not in paths:
            continue
        t, p = paths[u["agent"]]
        fig = Figure(figsize=(9, 6), layout="constrained")
        ax, ax2 = fig.subplots(2, 1, sharex=True)
        ax.plot(*_thin(t, p[:, 2]), lw=1.0, label=f"{u['agent']} /state z")
        pos = ser["position"]
        ax.plot(*_thin(pos["t_s"], pos["p_enu_m"][:, 2]), lw=1.0, ls="--",
                label=f"ULog altitude (offset {u['offset_s']:+.3f} s)")
        ax.set(ylabel="z up [m]", title=title(metrics, f"ULog {Path(u['path']).name} aligned"))
        ax.legend(loc="best", fontsize=7)
        q_ours = metrics.series.get("attitude", {}).get(u["agent"])
        if q_ours is not None:
            ax2.plot(*_thin(q_ours[0], tilt_deg(q_ours[1])), lw=1.0, label="ours (/state q)")
        for name, label in (("vehicle_attitude", "ULog attitude"),
                            ("vehicle_attitude_setpoint", "ULog setpoint")):
            if name in ser:
                ax2.plot(*_thin(ser[name]["t_s"], tilt_deg(ser[name]["q_ned_frd"])), lw=1.0,
                         ls="--", label=label)
        ax2.set(xlabel="t [s]", ylabel="tilt [deg]")
        ax2.legend(loc="best", fontsize=7)
        result.append(_save(fig, out / f"ulog_{k}.png"))
    return result


def make_figures(metrics: Metrics, out_dir: str | Path) -> list[Path]:
    """Draw every figure the metrics support into ``out_dir``; returns the PNG paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    figures: list[Path] = []
    for draw in (_separation, _paths, _delay, _messages, _tracking, _extra, _ulog):
        figures += draw(metrics, out)
    return figures
