"""Post-flight analysis: closed-form runs, summary recomputation, damaged logs, ULog alignment."""

from __future__ import annotations

import argparse
import json
import struct
from pathlib import Path

import numpy as np
import pytest

from offboard.analysis.cli import add_cli
from offboard.analysis.metrics import PERIODIC_BASELINE_RATE_HZ, analyze
from offboard.analysis.report import write_outputs
from offboard.analysis.series import bezier_eval, phase_difference_deg, tilt_deg
from offboard.analysis.ulog import estimate_time_offset
from onboard.logs.flightlog import RunLogger, write_summary

DT_S = 1.0 / 250.0  # control step of the lockstep simulator
DURATION_S = 20.0
S_MIN_M, S_MAX_M = 1.5, 8.0
# Same samples, different arithmetic order (norm of a difference vs the formula): a few
# ulps of the ~5 m separation.
SEPARATION_TOL_M = 1e-12


def main(argv: list[str]) -> int:
    """``giveway analyze ...`` through this module's own ``add_cli`` (the CLI contract)."""
    parser = argparse.ArgumentParser(prog="giveway")
    add_cli(parser.add_subparsers())
    args = parser.parse_args(argv)
    return args.func(args)


def offset_m(t: np.ndarray) -> np.ndarray:
    """The give-way's lateral offset from the stand-on: the separation in closed form."""
    return 5.0 + 4.0 * np.sin(2.0 * np.pi * t / 10.0)


def _write_band_run(run_dir: Path, *, truth_summary: bool = True) -> dict:
    """Stand-on on the x axis at 1 m/s, give-way beside it at offset_m(t) (closed form)."""
    t = np.arange(round(DURATION_S / DT_S) + 1) * DT_S
    y = offset_m(t)
    with RunLogger(run_dir, "standon") as so, RunLogger(run_dir, "giveway") as gw:
        gw.trajectory(0.0, {"segments": [{"t0": 0.0, "t1": DURATION_S,
                                          "points": [[0.0, 5.0, 2.0], [DURATION_S, 5.0, 2.0]]}]})
        for k, tk in enumerate(t):
            p_s = np.array([tk, 0.0, 2.0])
            p_g = np.array([tk, y[k], 2.0])
            so.state(tk, p_s, [1.0, 0, 0], p_s, [1.0, 0, 0], q=[1.0, 0, 0, 0])
            tilt = np.radians(10.0) * np.sin(tk)  # roll about x: tilt = |10 sin t| deg
            gw.state(tk, p_g, [1.0, 0, 0], p_g, [1.0, 0, 0],
                     q=[np.cos(tilt / 2), np.sin(tilt / 2), 0.0, 0.0])
            gw.setpoint(tk, thrust_norm=0.4 + 0.6 * (k % 1000 == 0))
            gw.prediction(tk, [{"center": p_s, "shape": np.eye(3) * (1.0 + 0.01 * k % 50)}])
            if k % 250 == 0:  # one request per second, every third lost
                seq = k // 250
                gw.radio(tk, "tx", "request", seq, 40, delivered=seq % 3 != 0)
                if seq % 3 != 0:
                    so.radio(tk + 0.02, "rx", "request", seq, 40, delay_s=0.02)
                    so.radio(tk + 0.02, "tx", "stand_on_data", seq, 200, delivered=True)
                    gw.radio(tk + 0.05, "rx", "stand_on_data", seq, 200, delay_s=0.03)
                    gw.event(tk + 0.05, "reception", seq=seq)
                gw.event(tk, "request", seq=seq)
                gw.log("/delay", tk, {"tau_max_s": 0.1})
    n_req = 21
    n_ok = sum(1 for s in range(n_req) if s % 3 != 0)
    summary = {
        "scenario": "closed_form", "seed": 3, "duration_s": DURATION_S,
        "s_min_m": S_MIN_M, "s_max_m": S_MAX_M,
        "min_separation_m": float(y.min()), "max_separation_m": float(y.max()),
        "violations_min": int((y < S_MIN_M).sum()), "violations_max": int((y > S_MAX_M).sum()),
        "messages": {"tx": {"request": n_req, "stand_on_data": n_ok},
                     "rx": {"request": n_ok, "stand_on_data": n_ok}},
        "events": {"request": n_req, "reception": n_ok},
        "max_tracking_error_m": float(np.abs(y - 5.0).max()),
        "wall_s": 1.0, "tilt_max_deg": 30.0,
    }
    if truth_summary:
        write_summary(run_dir, summary)
    return summary


@pytest.fixture(scope="module")
def band_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    run_dir = tmp_path_factory.mktemp("band")
    return run_dir, _write_band_run(run_dir)


def test_metrics_match_the_closed_form(band_run) -> None:
    run_dir, truth = band_run
    m = analyze(run_dir)
    assert m.roles == {"stand_on": "standon", "give_way": "giveway"}
    sep = m.separation
    assert sep["min_separation_m"] == pytest.approx(truth["min_separation_m"],
                                                    abs=SEPARATION_TOL_M)
    assert sep["violations_max"] == truth["violations_max"] > 0
    assert sep["violations_min"] == truth["violations_min"] > 0
    # offset_m > 8 when sin > 3/4, < 1.5 when sin < -7/8: one interval each per 10-s
    # period, centred on the sine's extremes t = 2.5 + 10 k and 7.5 + 10 k.
    for key, centres in (("violation_intervals_max_s", (2.5, 12.5)),
                         ("violation_intervals_min_s", (7.5, 17.5))):
        ivals = sep[key]
        assert len(ivals) == 2
        for (a, b), centre in zip(ivals, centres, strict=True):
            assert (a + b) / 2 == pytest.approx(centre, abs=DT_S)
    msg = m.messages
    assert msg["tx_total"] == 21 + 14 and msg["tx_not_delivered"] == 7
    assert msg["baseline_count"] == pytest.approx(PERIODIC_BASELINE_RATE_HZ * DURATION_S)
    assert msg["ratio_to_baseline"] == pytest.approx(35 / 200)
    assert m.events["by_type"] == {"reception": 14, "request": 21}
    assert m.delay["one_way_delay_s"]["later_than_bound"] == 0
    assert m.delay["one_way_delay_s"]["compared"] == 28
    assert m.delay["not_delivered_rate"] == pytest.approx(7 / 35)
    assert m.tracking["max_tracking_error_m"] == pytest.approx(4.0, abs=1e-6)
    act = m.actuation["giveway"]
    assert act["tilt_deg"]["max"] == pytest.approx(10.0, abs=1e-3)
    assert act["tilt_over_limit_steps"] == 0 and act["thrust_saturated_steps"] == 6
    assert m.summary_consistent, [c for c in m.checks if not c.ok]
    assert {c.name for c in m.checks} >= {"min_separation_m", "violations_max", "messages",
                                          "events", "max_tracking_error_m", "duration_s"}


def test_a_wrong_summary_is_flagged(tmp_path: Path, band_run) -> None:
    run_dir, truth = band_run
    for f in run_dir.iterdir():
        (tmp_path / f.name).write_bytes(f.read_bytes())
    write_summary(tmp_path, truth | {"violations_max": truth["violations_max"] + 1,
                                     "min_separation_m": truth["min_separation_m"] + 1e-6})
    bad = {c.name for c in analyze(tmp_path).checks if not c.ok}
    assert bad == {"violations_max", "min_separation_m"}


def test_cli_writes_report_metrics_and_figures(band_run, tmp_path: Path) -> None:
    run_dir, _ = band_run
    assert main(["analyze", str(run_dir), "--out", str(tmp_path)]) == 0
    data = json.loads((tmp_path / "metrics.json").read_text())
    assert data["summary_consistent"] is True
    assert "series" not in json.dumps(data)
    names = {p.name for p in tmp_path.glob("*.png")}
    assert {"separation.png", "top_view.png", "trajectories_3d.png", "delay.png",
            "messages.png", "tracking.png"} <= names
    report = (tmp_path / "report.md").read_text()
    assert "## Separation" in report and "separation.png" in report
    assert "data:image/png;base64," in (tmp_path / "report.html").read_text()


def test_truncated_logs_are_analysed_and_the_loss_reported(band_run, tmp_path: Path) -> None:
    run_dir, _ = band_run
    data = (run_dir / "giveway.mcap").read_bytes()
    (tmp_path / "standon.mcap").write_bytes((run_dir / "standon.mcap").read_bytes())
    rng = np.random.default_rng(11)
    for cut in [0, 30, *rng.integers(0, len(data), size=6)]:
        (tmp_path / "giveway.mcap").write_bytes(data[:cut])
        m = analyze(tmp_path)  # no summary, truncated give-way: must not raise
        assert m.losses["giveway"]["complete"] is False
        assert m.losses["giveway"]["describe"].startswith("truncated")
        assert any("summary.json missing" in n for n in m.notes)
        write_outputs(m, tmp_path / "out", plots=False)


def test_missing_topics_are_named_not_raised(tmp_path: Path) -> None:
    with RunLogger(tmp_path, "giveway") as gw:
        gw.event(1.0, "request")
    m = analyze(tmp_path)
    assert m.separation is None and m.tracking is None
    assert any("no stand_on log" in n for n in m.notes)
    assert any("topic /state missing" in n for n in m.notes)
    # Analysed and reported, but a run with no /state at all is not a complete run: exit 1.
    assert main(["analyze", str(tmp_path), "--out", str(tmp_path / "a")]) == 1
    assert (tmp_path / "a" / "report.md").is_file()


def test_analyze_of_nothing_is_a_clean_error(tmp_path: Path, capsys) -> None:
    assert main(["analyze", str(tmp_path / "absent")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_formation_phase_against_closed_form(tmp_path: Path) -> None:
    """Opposite on a circle with a phase error of 10 sin(t) deg; gamma = 8 deg."""
    t = np.arange(0, 12.0, DT_S)
    w = 0.3
    err = np.radians(10.0 * np.sin(t))
    centre = np.array([1.0, -2.0, 0.0])
    with RunLogger(tmp_path, "standon") as so, RunLogger(tmp_path, "giveway") as gw:
        for k, tk in enumerate(t):
            a, b = w * tk, w * tk + np.pi + err[k]
            p_s = centre + [3 * np.cos(a), 3 * np.sin(a), 2.0]
            p_g = centre + [3 * np.cos(b), 3 * np.sin(b), 3.0]
            so.state(tk, p_s, np.zeros(3), p_s, np.zeros(3))
            gw.state(tk, p_g, np.zeros(3), p_g, np.zeros(3))
    dphi = np.degrees(np.pi + err) % 360.0  # giveway phase minus stand-on phase
    write_summary(tmp_path, {"gamma_deg": 8.0, "center_m": centre.tolist(),
                             "s_min_m": 1.0, "s_max_m": 7.0,
                             "min_phase_diff_deg": float(dphi.min()),
                             "max_phase_diff_deg": float(dphi.max())})
    m = analyze(tmp_path)
    sep = m.separation
    # atan2 differences vs the closed form: a few ulps of a few hundred degrees.
    assert {c.name for c in m.checks if c.ok} >= {"min_phase_diff_deg", "max_phase_diff_deg"}
    assert sep["max_phase_error_deg"] == pytest.approx(10.0, abs=1e-3)
    assert sep["violations_phase"] == int((np.degrees(np.abs(err)) > 8.0).sum())


def test_pure_helpers_against_closed_forms() -> None:
    # Quadratic Bezier (0, 1, 0) peaks at 1/2 at u = 1/2 (Bernstein: 2 u (1 - u)).
    pts = np.array([[0.0], [1.0], [0.0]])
    assert bezier_eval(pts, 2.0, 4.0, np.array([3.0]))[0, 0] == pytest.approx(0.5)
    assert bezier_eval(pts, 2.0, 4.0, np.array([9.0]))[0, 0] == 0.0  # holds the end
    half = np.radians(30.0) / 2  # 30 deg about y
    assert tilt_deg(np.array([[np.cos(half), 0.0, np.sin(half), 0.0]]))[0] == pytest.approx(30.0)
    d = phase_difference_deg(np.array([[1.0, 0, 0]]), np.array([[0.0, -1, 0]]), [0, 0, 0])
    assert d[0] == pytest.approx(270.0)


def test_time_offset_recovers_a_known_shift() -> None:
    rng = np.random.default_rng(2)
    t = np.arange(0.0, 40.0, 0.004)
    z = 2.0 + np.cumsum(rng.normal(size=len(t))) * 0.01  # an aperiodic altitude history
    shift = 123.456  # the other clock reads this much more than the reference
    t_true = np.arange(3.0, 30.0, 0.01)  # the other log covers part of the run, at 100 Hz
    offset, corr = estimate_time_offset(t, z, t_true + shift, np.interp(t_true, t, z))
    # Cross-correlation on a 50-ms grid: the offset is found to within one grid step.
    assert offset == pytest.approx(-shift, abs=0.05) and corr > 0.95


# ---------------------------------------------------------------- a minimal ULog writer

def _ulog_bytes(topics: dict[str, dict[str, np.ndarray]]) -> bytes:
    """ULog v1 (PX4 file format spec): header, F/A definitions, D data, float fields only."""
    def msg(kind: str, payload: bytes) -> bytes:
        return struct.pack("<HB", len(payload), ord(kind)) + payload

    out = [b"ULog\x01\x12\x35\x01" + struct.pack("<Q", 0)]
    out.append(msg("B", bytes(40)))  # flag bits: no compat/incompat flags, no appended data
    for name, fields in topics.items():
        spec = "uint64_t timestamp;" + "".join(f"float {f};" for f in fields if f != "timestamp")
        out.append(msg("F", f"{name}:{spec}".encode()))
    for msg_id, name in enumerate(topics):
        out.append(msg("A", struct.pack("<BH", 0, msg_id) + name.encode()))
    rows = []
    for msg_id, (_, fields) in enumerate(topics.items()):
        names = [f for f in fields if f != "timestamp"]
        for i, ts in enumerate(fields["timestamp"]):
            payload = struct.pack("<HQ", msg_id, int(ts)) + struct.pack(
                f"<{len(names)}f", *(float(fields[f][i]) for f in names))
            rows.append((int(ts), msg("D", payload)))
    out += [r for _, r in sorted(rows, key=lambda r: r[0])]
    return b"".join(out)


def test_ulog_is_aligned_and_overlaid(band_run, tmp_path: Path) -> None:
    run_dir, _ = band_run
    # The give-way's altitude is constant in band_run; make one with an altitude history.
    t = np.arange(0.0, 20.0, DT_S)
    z = 2.0 + np.where(t > 5.0, 1.0, 0.0) * np.minimum(t - 5.0, 3.0) / 3.0
    with RunLogger(tmp_path, "giveway") as gw:
        for tk, zk in zip(t, z, strict=True):
            gw.state(tk, [0.0, 0.0, zk], np.zeros(3), [0.0, 0.0, zk], np.zeros(3))
    boot_offset_s = 37.5  # the autopilot booted 37.5 s before the run's t = 0
    tu = np.arange(0.0, 20.0, 0.02)
    ulog = tmp_path / "flight.ulg"
    ulog.write_bytes(_ulog_bytes({
        "vehicle_local_position": {"timestamp": (tu + boot_offset_s) * 1e6, "x": 0 * tu,
                                   "y": 0 * tu, "z": -np.interp(tu, t, z)},
        "vehicle_attitude": {"timestamp": (tu + boot_offset_s) * 1e6, "q[0]": 1 + 0 * tu,
                             "q[1]": 0 * tu, "q[2]": 0 * tu, "q[3]": 0 * tu},
    }))
    m = analyze(tmp_path, [ulog])
    u = m.ulog[0]
    assert u["offset_s"] == pytest.approx(-boot_offset_s, abs=0.05)
    assert any("vehicle_attitude_setpoint missing" in n for n in m.notes)
    # Exit 1: the folder holds the give-way's log only, so the run is incomplete.
    assert main(["analyze", str(tmp_path), "--ulog", str(ulog), "--out",
                 str(tmp_path / "out")]) == 1
    assert (tmp_path / "out" / "ulog_0.png").exists()
    # Not a ULog at all: named, not raised.
    junk = tmp_path / "junk.ulg"
    junk.write_bytes(b"not a ulog")
    assert any("junk.ulg" in n for n in analyze(tmp_path, [junk]).notes)


# ------------------------------------------------------------ a real lockstep run

# 20 s of the relay with the kinematic vehicle keeps this under ~10 s on the shared CI box;
# the log format and the summary code paths are those of a full run.
SIM_DURATION_S = 20.0


@pytest.fixture(scope="module")
def sim_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    from onboard.config.scenarios import apply_overrides, load_scenario
    from sim_bridge.lockstep import run as simulate

    run_dir = tmp_path_factory.mktemp("sim")
    scen = apply_overrides(load_scenario("relay"), {"duration_s": SIM_DURATION_S})
    return run_dir, simulate(scen, 3, out_dir=run_dir, vehicle_model="kinematic")


def test_analysis_reproduces_the_simulators_summary(sim_run) -> None:
    run_dir, summary = sim_run
    m = analyze(run_dir)
    names = {c.name for c in m.checks}
    assert names >= {"min_separation_m", "max_separation_m", "violations_min",
                     "violations_max", "messages", "events", "max_tracking_error_m",
                     "duration_s"}
    assert m.summary_consistent, [c for c in m.checks if not c.ok]
    assert m.separation["min_separation_m"] == pytest.approx(summary["min_separation_m"],
                                                             abs=SEPARATION_TOL_M)


def test_a_truncated_real_run_is_analysed(sim_run, tmp_path: Path) -> None:
    run_dir, _ = sim_run
    data = (run_dir / "give_way.mcap").read_bytes()
    (tmp_path / "stand_on.mcap").write_bytes((run_dir / "stand_on.mcap").read_bytes())
    for cut in np.random.default_rng(12).integers(0, len(data), size=4):
        (tmp_path / "give_way.mcap").write_bytes(data[:cut])
        m = analyze(tmp_path)
        lost = m.losses["give_way"]
        assert not lost["complete"] and lost["good_bytes"] <= cut
        write_outputs(m, tmp_path / "out", plots=False)


EXAMPLE_RUN = Path(__file__).resolve().parents[1] / "flight_logs" / "examples" / "relay_6s"


@pytest.mark.skipif(not EXAMPLE_RUN.is_dir(), reason="example run not in this checkout")
def test_the_shipped_example_run_is_consistent(tmp_path: Path) -> None:
    """The example (written by the simulator) still reads and matches its summary."""
    m = analyze(EXAMPLE_RUN)
    assert m.summary_consistent, [c for c in m.checks if not c.ok]
    assert all(v["describe"] == "complete" for v in m.losses.values())
    assert m.actuation["give_way"]["thrust_norm"]["max"] < 1.0
    assert main(["analyze", str(EXAMPLE_RUN), "--out", str(tmp_path), "--no-plots"]) == 0


def test_separation_figure_reads_for_a_flight_engineer(band_run) -> None:
    """Events as a compact raster under the curve (not a vertical line each), a legend in
    words with units, the breach shading in the legend, the run in the title."""
    from matplotlib.collections import LineCollection

    from offboard.analysis.plots import separation_figure

    run_dir, summary = band_run
    m = analyze(run_dir)
    fig = separation_figure(m)
    ax, raster = fig.axes
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert f"s_min = {S_MIN_M:g} m" in legend and f"s_max = {S_MAX_M:g} m" in legend
    n_out = summary["violations_min"] + summary["violations_max"]
    assert n_out > 0 and f"outside the band ({n_out} steps)" in legend
    assert not any(isinstance(c, LineCollection) for c in ax.collections)
    rows = [t.get_text() for t in raster.get_yticklabels()]
    assert rows == [f"giveway: request ({summary['events']['request']})",
                    f"giveway: reception ({summary['events']['reception']})"]
    assert ax.get_title() == "Separation against the band (closed_form, seed 3)"


def test_titles_name_scenario_seed_and_shell(sim_run, tmp_path: Path) -> None:
    from matplotlib.image import imread

    from offboard.analysis.figure_base import title
    from offboard.analysis.plots import make_figures

    run_dir, _ = sim_run
    m = analyze(run_dir)
    assert m.shell == "lockstep (kinematic)"
    assert title(m, "Tracking error") == "Tracking error (relay, seed 3, lockstep (kinematic))"
    figures = make_figures(m, tmp_path)
    assert {p.name for p in figures} >= {"separation.png", "top_view.png", "tracking.png"}
    assert all(imread(p).shape[0] > 100 for p in figures)


def test_top_and_3d_views_read_for_a_flight_engineer(sim_run) -> None:
    """Top view: ticks every 5 s along both paths, start and end markers, equal aspect, one
    legend entry per kind. 3-D view: equal aspect (box proportional to the data's extent), on
    the paths."""
    from offboard.analysis.plots import (
        TOP_VIEW_TICK_S,
        TRAJECTORIES_3D_MARGIN_M,
        top_view_figure,
        trajectories_3d_figure,
    )

    run_dir, _ = sim_run
    m = analyze(run_dir)
    ax = top_view_figure(m).axes[0]
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert sorted(legend) == sorted(["stand_on path", "give_way path", "every 5 s", "start",
                                     "end", "P_S at events"])
    n_ticks = int(SIM_DURATION_S // TOP_VIEW_TICK_S) + 1  # 0, 5, ... on each path
    assert sorted(t.get_text() for t in ax.texts) == sorted(
        [f"{TOP_VIEW_TICK_S * i:g}" for i in range(n_ticks)] * 2)
    assert ax.get_aspect() == 1.0
    ax3 = trajectories_3d_figure(m).axes[0]
    spans = np.array([np.diff(ax3.get_xlim())[0], np.diff(ax3.get_ylim())[0],
                      np.diff(ax3.get_zlim())[0]])
    box = np.asarray(ax3.get_box_aspect())
    np.testing.assert_allclose(box / box[0], spans / spans[0], rtol=1e-9)
    # The view is the paths' box plus the margin: prediction sets grown over a delay are
    # clipped to it rather than shrinking the paths.
    allp = np.concatenate([p for _, p in m.series["paths"].values()])
    lims = np.array([ax3.get_xlim(), ax3.get_ylim(), ax3.get_zlim()])
    np.testing.assert_allclose(lims[:, 0], allp.min(axis=0) - TRAJECTORIES_3D_MARGIN_M)
    np.testing.assert_allclose(lims[:, 1], allp.max(axis=0) + TRAJECTORIES_3D_MARGIN_M)


def test_messages_figure_has_a_row_per_agent_direction_and_kind(sim_run) -> None:
    """One row of ticks per agent, direction and kind, as many ticks as the simulator's
    summary counts datagrams; the comparison with broadcasting on its own title line."""
    from offboard.analysis.plots import messages_figure

    run_dir, summary = sim_run
    ax = messages_figure(analyze(run_dir)).axes[0]
    rows = [t.get_text() for t in ax.get_yticklabels()]
    ticks = [line for line in ax.get_lines() if line.get_marker() == "|"]
    per_row = {}
    for row, line in zip(rows, ticks, strict=True):
        _, direction, kind = row.split(" ")
        per_row.setdefault((direction, kind), 0)
        per_row[(direction, kind)] += len(line.get_xdata())
    assert per_row == {(d, k): n for d, kinds in summary["messages"].items()
                       for k, n in kinds.items() if n}
    first, second = ax.get_title().split("\n")
    assert first == "Messages (relay, seed 3, lockstep (kinematic))"
    assert second.endswith("for periodic broadcasting at 10 Hz")


def test_tracking_figure_draws_each_agents_error_up_to_the_summarys_maximum(sim_run) -> None:
    from offboard.analysis.plots import tracking_figure

    run_dir, summary = sim_run
    ax = tracking_figure(analyze(run_dir)).axes[0]
    lines = {line.get_label(): line for line in ax.get_lines()}
    assert set(lines) == {"stand_on (/setpoint p_ref)", "give_way (/setpoint p_ref)"}
    # The simulator's own maximum over both agents: the figure recomputes it from the logs.
    top = max(float(np.max(line.get_ydata())) for line in lines.values())
    assert top == pytest.approx(summary["max_tracking_error_m"], rel=1e-9)
    assert ax.get_ylabel() == "|p - p_ref| [m]"


def test_phase_figure_of_a_formation_run(tmp_path: Path) -> None:
    """The formation's phase difference against 180 +- gamma (the scenario's gamma), the
    run's extremes in the line, events below."""
    from offboard.analysis.plots import phase_figure
    from onboard.config.scenarios import apply_overrides, load_scenario
    from sim_bridge.lockstep import run as simulate

    scen = apply_overrides(load_scenario("formation"), {"duration_s": 6.0})
    summary = simulate(scen, 2, out_dir=tmp_path, vehicle_model="kinematic")
    fig = phase_figure(analyze(tmp_path))
    ax, raster = fig.axes
    (line,) = ax.get_lines()
    d = line.get_ydata()
    assert np.min(d) == pytest.approx(summary["min_phase_diff_deg"], abs=1e-9)
    assert np.max(d) == pytest.approx(summary["max_phase_diff_deg"], abs=1e-9)
    g = summary["gamma_deg"]
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert f"180 ± gamma = 180 ± {g:g} deg" in legend
    (band,) = ax.patches  # a rectangle in data y (axes x)
    assert (band.get_y(), band.get_y() + band.get_height()) == (180.0 - g, 180.0 + g)
    assert ax.get_title() == "Formation phase (formation, seed 2, lockstep (kinematic))"
    assert any("request" in t.get_text() for t in raster.get_yticklabels())


def test_top_view_labels_a_hover_once(tmp_path: Path) -> None:
    """Ticks of a vehicle hovering in place share one label ("10-20"), not six labels
    printed over each other."""
    from offboard.analysis.plots import top_view_figure

    with RunLogger(tmp_path, "stand_on") as so:
        for k in range(201):  # 1 m/s east for 10 s, then a hover at x = 10 m (1-cm wobble)
            p = np.array([min(k * 0.1, 10.0), 0.01 * np.sin(k), 2.0])
            so.state(k * 0.1, p, np.zeros(3), p, np.zeros(3))
    ax = top_view_figure(analyze(tmp_path)).axes[0]
    assert [t.get_text() for t in ax.texts] == ["0", "5", "10-20"]


def test_round_trips_are_judged_against_the_round_trip_bound(sim_run) -> None:
    """Round trips against 2 tau_max + latency (what the event generator plans with), not a
    one-way bound that every one exceeds; the late share against epsilon; plotted in ms."""
    from offboard.analysis.plots import delay_figure
    from onboard.config.channels import load_channel

    run_dir, _ = sim_run
    m = analyze(run_dir)
    rt = m.delay["round_trip_s"]
    assert rt["bound"] == "2 tau_max + latency"
    assert rt["latency_s"] == pytest.approx(2.0 / 250.0 + 0.002)  # relay: 250-Hz control
    assert rt["epsilon"] == load_channel("default").epsilon
    assert rt["compared"] > 10 and rt["share_later"] <= rt["epsilon"] and rt["within_epsilon"]
    ax = delay_figure(m).axes[0]
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert "bound 2 tau_max + latency [ms]" in legend
    assert any(t.startswith("measured round trip [ms], 0 % late (epsilon") for t in legend)
    assert ax.get_ylabel() == "delay [ms]"
    rtt_ms = ax.get_lines()[0].get_ydata()
    assert np.max(rtt_ms) == pytest.approx(1e3 * rt["max"])


def test_state_against_setpoint_and_loop_figures(sim_run, tmp_path: Path) -> None:
    """Per-axis position and velocity against the reference, attitude and thrust against
    the setpoint (full physics); the lockstep logs no /loop (loop timing of a real onboard
    process: tests/test_analysis_flight.py)."""
    from offboard.analysis.vehicle_plots import (
        attitude_thrust_figure,
        loop_figure,
        reference_figure,
    )
    from onboard.config.scenarios import apply_overrides, load_scenario
    from sim_bridge.lockstep import run as simulate

    run_dir, _ = sim_run
    m = analyze(run_dir)
    axes = reference_figure(m).axes
    assert len(axes) == 6 and [a.get_ylabel() for a in axes[:2]] == ["east [m]", "east [m/s]"]
    t, p = m.series["paths"]["give_way"]
    # The dashed reference line is the logged p_ref, the solid one the logged state.
    solid, dashed = axes[0].get_lines()[:2]
    np.testing.assert_allclose(solid.get_ydata(), p[:, 0][:: max(1, len(t) // 20_000)])
    assert dashed.get_linestyle() == "--"
    assert attitude_thrust_figure(m) is None and loop_figure(m) is None  # kinematic: neither

    quad = tmp_path / "quad"
    simulate(apply_overrides(load_scenario("relay"), {"duration_s": 2.0}), 1, out_dir=quad)
    ax, ax2 = attitude_thrust_figure(analyze(quad)).axes
    assert {"give_way tilt", "give_way tilt setpoint"} <= {
        t.get_text() for t in ax.get_legend().get_texts()}
    assert ax2.get_ylabel() == "thrust command [0, 1]"
