"""Each vehicle's figures: position and velocity against the reference per axis, attitude
and thrust against the setpoint, control loop timing, the mode-and-arming timeline, and
PX4 ULogs aligned to the run. Drawn from ``offboard.analysis.metrics.Metrics``; the
method's figures are in ``offboard.analysis.plots``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from matplotlib.figure import Figure
from matplotlib.patches import Patch

from offboard.analysis.figure_base import save_figures, save_png, thin, title
from offboard.analysis.metrics import Metrics, mode_value_name
from offboard.analysis.series import tilt_deg

__all__ = [
    "attitude_thrust_figure",
    "loop_figure",
    "mode_figure",
    "reference_figure",
    "vehicle_figures",
]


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
                ax.plot(*thin(t, state[:, i]), lw=1.0, color=f"C{k}", label=agent)
                ax.plot(*thin(sp["t"], sp[ref][:, i]), lw=0.8, ls="--", color=f"C{k}",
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
            ax.plot(*thin(q[0], tilt_deg(q[1])), lw=1.0, color=f"C{k}", label=f"{agent} tilt")
        if "q_sp" in sp:
            ax.plot(*thin(sp["t"], tilt_deg(sp["q_sp"])), lw=0.8, ls="--", color=f"C{k}",
                    label=f"{agent} tilt setpoint")
        # Normalised thrust (SET_ATTITUDE_TARGET, [0, 1]) where logged, else newtons; one
        # unit per axis, so a run mixing both shows the normalised one.
        name = "thrust_norm" if "thrust_norm" in sp else "thrust_n" if "thrust_n" in sp else None
        if name is not None and (thrust_unit is None or name == thrust_unit):
            thrust_unit = name
            ax2.plot(*thin(sp["t"], sp[name]), lw=0.8, color=f"C{k}",
                     label=f"{agent} thrust command")
    ax.set(ylabel="tilt [deg]", title=title(metrics, "Attitude and thrust against the setpoint"))
    ax2.set(xlabel="t [s]", ylabel={"thrust_norm": "thrust command [0, 1]",
                                    "thrust_n": "thrust command [N]"}.get(thrust_unit, ""))
    for a in (ax, ax2):
        if a.get_legend_handles_labels()[0]:
            a.legend(loc="best", fontsize=7)
    return fig


def _ulog(metrics: Metrics, out: Path) -> list[Path]:
    """Per ULog: altitude (the alignment signal) and tilt, ours against the autopilot's.

    Tilt is the angle between body z and the vertical, the same in NED/FRD and ENU/FLU,
    so the ULog quaternions need no frame change for it.
    """
    result = []
    paths = metrics.series.get("paths", {})
    for k, u in enumerate(metrics.ulog):
        ser = u.get("series")
        if not ser or u.get("agent") not in paths:
            continue
        t, p = paths[u["agent"]]
        fig = Figure(figsize=(9, 6), layout="constrained")
        ax, ax2 = fig.subplots(2, 1, sharex=True)
        ax.plot(*thin(t, p[:, 2]), lw=1.0, label=f"{u['agent']} /state z")
        pos = ser["position"]
        ax.plot(*thin(pos["t_s"], pos["p_enu_m"][:, 2]), lw=1.0, ls="--",
                label=f"ULog altitude (offset {u['offset_s']:+.3f} s)")
        ax.set(ylabel="z up [m]", title=title(metrics, f"ULog {Path(u['path']).name} aligned"))
        ax.legend(loc="best", fontsize=7)
        q_ours = metrics.series.get("attitude", {}).get(u["agent"])
        if q_ours is not None:
            ax2.plot(*thin(q_ours[0], tilt_deg(q_ours[1])), lw=1.0, label="ours (/state q)")
        for name, label in (("vehicle_attitude", "ULog attitude"),
                            ("vehicle_attitude_setpoint", "ULog setpoint")):
            if name in ser:
                ax2.plot(*thin(ser[name]["t_s"], tilt_deg(ser[name]["q_ned_frd"])), lw=1.0,
                         ls="--", label=label)
        ax2.set(xlabel="t [s]", ylabel="tilt [deg]")
        ax2.legend(loc="best", fontsize=7)
        result.append(save_png(fig, out / f"ulog_{k}.png"))
    return result


def loop_figure(metrics: Metrics) -> Figure | None:
    """Control loop timing per agent (``/loop``: bench and flight): the period measured
    against the nominal one with the overruns marked, and the compute time of each step."""
    loops = metrics.series.get("loop", {})
    if not loops:
        return None
    fig = Figure(figsize=(9, 5), layout="constrained")
    ax, ax2 = fig.subplots(2, 1, sharex=True)
    for k, (agent, (t, dt, compute, overrun)) in enumerate(sorted(loops.items())):
        ax.plot(*thin(t, 1e3 * dt), ".", ms=2, color=f"C{k}", label=f"{agent} period [ms]")
        if overrun.any():
            ax.plot(t[overrun], 1e3 * dt[overrun], "x", ms=5, color=f"C{k}",
                    label=f"{agent} overruns ({int(overrun.sum())} steps)")
        nominal = ((metrics.loop or {}).get(agent) or {}).get("nominal_period_s")
        if nominal is not None:
            ax.axhline(1e3 * nominal, color=f"C{k}", ls="--", lw=0.8,
                       label=f"{agent} nominal period = {1e3 * nominal:.3g} ms")
        ax2.plot(*thin(t, 1e3 * compute), ".", ms=2, color=f"C{k}",
                 label=f"{agent} compute time [ms]")
    ax.set(ylabel="period [ms]", title=title(metrics, "Control loop timing"))
    ax2.set(xlabel="t [s]", ylabel="compute time [ms]")
    for a in (ax, ax2):
        a.legend(loc="upper right", fontsize=7)
    return fig


#: Colours of the supervisor phases (``onboard.autopilot.supervisor.Phase``) and of the
#: usual PX4 modes, fixed so that every run's timeline reads alike; others take the next
#: colour of :data:`_MORE_COLOURS`.
_COLOURS = {
    "phase": {"wait_heartbeat": "lightgray", "arming": "tab:olive", "prestream": "tab:cyan",
              "request_offboard": "tab:blue", "offboard": "tab:green", "landing": "tab:orange",
              "done": "darkgray", "control_taken": "tab:red", "link_lost": "tab:purple",
              "failed": "black"},
    "mode": {"OFFBOARD": "tab:green", "AUTO.LAND": "tab:orange", "AUTO.LOITER": "tab:blue",
             "AUTO.TAKEOFF": "tab:cyan", "AUTO.RTL": "tab:red", "POSCTL": "tab:purple",
             "MANUAL": "tab:brown", "no heartbeat": "whitesmoke"},
    "armed": {"armed": "tab:red", "disarmed": "lightgray", "no heartbeat": "whitesmoke"},
}
_MORE_COLOURS = ("tab:pink", "tab:olive", "tab:brown", "tab:gray", "gold", "teal")
#: The rows of each agent, top to bottom: ``/mode`` field and the row's name.
MODE_ROWS = (("phase", "supervisor phase"), ("mode", "autopilot mode"), ("armed", "arming"))
#: A span gets its name written inside when it is at least this share of the time axis.
_LABEL_MIN_SHARE = 0.08


def mode_spans(changes: list[dict[str, Any]], key: str,
               t_end_s: float) -> list[tuple[str, float, float]]:
    """``(name, t0, t1)`` [s] of each run of one ``/mode`` field's value, from its changes
    (time order) to ``t_end_s``; a value held across several changes is one span."""
    spans: list[tuple[str, float, float]] = []
    for c, nxt in zip(changes, [*changes[1:], None], strict=True):
        t1 = t_end_s if nxt is None else nxt["t_s"]
        name = mode_value_name(key, c[key])
        if spans and spans[-1][0] == name:
            spans[-1] = (name, spans[-1][1], t1)
        else:
            spans.append((name, c["t_s"], t1))
    return spans


def mode_figure(metrics: Metrics) -> Figure | None:
    """Timeline of the onboard supervisor's phase, the autopilot's mode and its arming,
    per agent, from pre-flight (``t < 0``) to the end of the log (``/mode``, bench and
    flight): when it armed, got OFFBOARD, landed, or lost control."""
    modes = metrics.mode
    if not modes:
        return None
    rows = [(agent, key, name) for agent in sorted(modes) for key, name in MODE_ROWS]
    t_lo = min(m["changes"][0]["t_s"] for m in modes.values())
    t_hi = max(m["t_end_s"] for m in modes.values())
    fig = Figure(figsize=(11, 1.2 + 0.4 * len(rows)), layout="constrained")
    ax = fig.add_subplot()
    handles: dict[tuple[str, str], Any] = {}
    colours = {key: dict(names) for key, names in _COLOURS.items()}
    extra = iter(_MORE_COLOURS * 4)
    for y, (agent, key, _) in enumerate(reversed(rows)):
        m = modes[agent]
        for name, t0, t1 in mode_spans(m["changes"], key, m["t_end_s"]):
            colour = colours[key].get(name) or colours[key].setdefault(name, next(extra))
            hatch = "///" if name == "no heartbeat" else None
            ax.broken_barh([(t0, t1 - t0)], (y - 0.4, 0.8), facecolors=colour, hatch=hatch,
                           edgecolor="white", lw=0.5, gid=f"{agent}/{key}/{name}")
            handles.setdefault((key, name), Patch(facecolor=colour, hatch=hatch,
                                                  label=f"{key}: {name}"))
            if t1 - t0 >= _LABEL_MIN_SHARE * (t_hi - t_lo):
                ax.text((t0 + t1) / 2, y, name, ha="center", va="center", fontsize=7)
            else:  # too short to see (arming takes 10 ms): a marker where it begins
                ax.plot(t0, y + 0.4, "v", ms=7, mfc=colour, mec="black", mew=0.5)
    handles[("", "")] = ax.axvline(0.0, color="black", ls="--", lw=0.8,
                                   label="mission start (t = 0 s)")
    ax.set_yticks(range(len(rows)), [f"{a}: {n}" for a, _, n in reversed(rows)], fontsize=7)
    ax.set_ylim(-0.6, len(rows) - 0.4)
    pad = 0.02 * (t_hi - t_lo)  # the markers of the first and last change stay inside
    ax.set_xlim(t_lo - pad, t_hi + pad)
    ax.set(xlabel="t [s] (negative: pre-flight)", title=title(metrics, "Mode and arming"))
    ax.grid(axis="x", lw=0.3, alpha=0.5)
    order = [key for key, _ in MODE_ROWS] + [""]  # the legend in the rows' order
    fig.legend(handles=[handles[k] for k in sorted(handles, key=lambda k: order.index(k[0]))],
               loc="outside right upper", fontsize=7)
    return fig


def vehicle_figures(metrics: Metrics, out: Path) -> list[Path]:
    """Draw each vehicle figure the metrics support into ``out``; returns the PNG paths."""
    return save_figures(out, ((reference_figure(metrics), "tracking_axes.png"),
                              (attitude_thrust_figure(metrics), "attitude_thrust.png"),
                              (loop_figure(metrics), "loop.png"),
                              (mode_figure(metrics), "mode.png"))) + _ulog(metrics, out)
