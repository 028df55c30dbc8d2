"""The flight engineer's figures of a real onboard process: ``giveway onboard`` flying the
software PX4 (``giveway sim-bridge``) on loopback, then ``analyze``. What the figures show
is checked against the raw MCAP records, read independently with ``read_agent_log``, and
against what the vehicle must have done (arm before OFFBOARD, land at the mission's end)."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
from _ports import free_port
from test_runtime import PREFLIGHT_S, Procs, _cli, _solo_config

from offboard.analysis.metrics import analyze
from offboard.analysis.report import write_outputs
from onboard.logs.flightlog import read_agent_log

pytestmark = [pytest.mark.bench, pytest.mark.slow]

MISSION_S = 4.0  # a hover: the mode timeline and loop timing need no manoeuvre
LOOP_RATE_HZ = 100.0  # configs/solo_sitl.toml


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory):
    tmp = tmp_path_factory.mktemp("flight")
    procs = Procs()
    try:
        port = free_port()
        procs.start(_cli("sim-bridge", "--sysid", "1", "--mavlink", f"udpout:127.0.0.1:{port}"),
                    tmp / "vehicle.log")
        epoch = time.time() + PREFLIGHT_S
        onboard = procs.start(_cli("onboard", "--config", str(_solo_config(tmp, port, MISSION_S)),
                                   "--epoch", repr(epoch), "--run-dir", str(tmp / "run")),
                              tmp / "onboard.log")
        assert onboard.wait(timeout=PREFLIGHT_S + MISSION_S + 60) == 0, (
            tmp / "onboard.log").read_text()
    finally:
        procs.stop()
    return tmp / "run", analyze(tmp / "run"), read_agent_log(tmp / "run" / "solo.mcap")


def _span(ax, gid: str) -> tuple[float, float]:
    """``(t0, t1)`` of the timeline bar drawn with ``gid`` (agent/field/value)."""
    (bar,) = [c for c in ax.collections if c.get_gid() == gid]
    x = bar.get_paths()[0].vertices[:, 0]
    return float(x.min()), float(x.max())


def test_mode_timeline_shows_arming_offboard_and_landing(flight, tmp_path: Path) -> None:
    from offboard.analysis.vehicle_plots import mode_figure

    _, m, log = flight
    raw = log.topics["/mode"]
    t_armed = next(r["t_s"] for r in raw if r["armed"])
    t_offboard = next(r["t_s"] for r in raw if r["mode"] == "OFFBOARD")
    t_landing = next(r["t_s"] for r in raw if r["phase"] == "landing")
    # What the vehicle must have done: armed, then OFFBOARD (in pre-flight unless the
    # loaded machine started the process late), the landing at the mission's end.
    assert t_armed < t_offboard < t_landing and t_landing >= MISSION_S
    assert raw[0]["t_s"] < 0.0 and raw[0]["t"] == 0.0  # pre-flight records at t = 0
    fig = mode_figure(m)
    ax = fig.axes[0]
    assert ax.get_title() == "Mode and arming (relay, seed 1, bench)"
    assert [t.get_text() for t in ax.get_yticklabels()][::-1] == [  # ticks: bottom up
        "solo: supervisor phase", "solo: autopilot mode", "solo: arming"]
    assert _span(ax, "solo/armed/armed")[0] == t_armed
    assert _span(ax, "solo/mode/OFFBOARD")[0] == t_offboard
    t_phase_offboard = next(r["t_s"] for r in raw if r["phase"] == "offboard")
    assert _span(ax, "solo/phase/offboard") == (t_phase_offboard, t_landing)
    legend = [t.get_text() for t in fig.legends[0].get_texts()]
    assert {"phase: offboard", "phase: landing", "mode: OFFBOARD", "armed: armed",
            "armed: disarmed", "mission start (t = 0 s)"} <= set(legend)
    # The 10-ms arming phase is too short to see as a bar: a marker where it begins.
    t_arming = next(r["t_s"] for r in raw if r["phase"] == "arming")
    assert any(np.array_equal(line.get_xdata(), [t_arming]) for line in ax.get_lines())
    report = write_outputs(m, tmp_path, plots=False).read_text()
    assert "## Mode and arming" in report
    assert f"| {t_offboard:.3f} | solo | offboard | OFFBOARD | armed |" in report


def test_loop_timing_shows_period_overruns_and_compute(flight) -> None:
    from offboard.analysis.vehicle_plots import loop_figure

    _, m, log = flight
    raw = log.topics["/loop"]
    ax, ax2 = loop_figure(m).axes
    assert ax.get_title() == "Control loop timing (relay, seed 1, bench)"
    lines = {line.get_label(): line for line in ax.get_lines()}
    np.testing.assert_array_equal(lines["solo period [ms]"].get_ydata(),
                                  1e3 * np.array([r["dt_s"] for r in raw]))
    nominal = lines[f"solo nominal period = {1e3 / LOOP_RATE_HZ:g} ms"]
    assert nominal.get_ydata()[0] == pytest.approx(1e3 / LOOP_RATE_HZ)
    n_over = sum(r["overrun"] for r in raw)
    assert (f"solo overruns ({n_over} steps)" in lines) == (n_over > 0)
    (compute,) = ax2.get_lines()
    np.testing.assert_array_equal(compute.get_ydata(),
                                  1e3 * np.array([r["compute_s"] for r in raw]))
    assert ax2.get_ylabel() == "compute time [ms]"
