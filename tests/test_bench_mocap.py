"""The bench in mocap mode: poses enter the vehicles through ODOMETRY from the emulated
mocap and the forwarders, the latency of every pose is logged, and the run passes
acceptance as a truth-mode bench does (tests/test_bench.py)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from _ports import free_bench_base

from offboard.bench_mocap import forwarder_argv, mocap_ports, mocap_vehicle_args

REPO = Path(__file__).resolve().parent.parent
# The relay's first swerve (stand-on towards the give-way from 14 s) and the give-way's
# change for it (~14.2 s) are inside 26 s.
MISSION_S = 26.0
# Two more processes than a truth-mode bench start with the vehicles: on a loaded host the
# onboard processes need the extra seconds to be airborne by t = 0.
PREFLIGHT_S = 30.0


def test_mocap_arguments_wire_each_vehicle_to_its_forwarder(tmp_path):
    (m0, m1), (f0, f1) = mocap_ports(15102)
    assert len({m0, m1, f0, f1, *range(15102, 15107)}) == 9  # no port shared
    v = mocap_vehicle_args(m0, f0)
    assert v[v.index("--mocap-to") + 1] == f"127.0.0.1:{m0}"
    assert v[v.index("--mavlink-peer") + 1] == f"127.0.0.1:{f0}"
    assert "EKF2_EV_CTRL=3" in v
    a = forwarder_argv(mocap_port=m0, forwarder_port=f0, sysid=1, start_enu_m=(3.0, 4.0),
                       signing_key=tmp_path / "k", run_dir=tmp_path, role="stand_on",
                       epoch=1.0)
    assert a[a.index("--source") + 1] == f"emulated://127.0.0.1:{m0}"
    assert a[a.index("--autopilot") + 1] == f"udp://127.0.0.1:{f0}"
    assert "--home-ned=4.0,3.0,0" in a  # (N, E, D) of the ENU start; "=": N may be < 0
    assert a[a.index("--frame") + 1] == v[v.index("--mocap-frame") + 1]


def test_an_unknown_position_source_is_refused_before_anything_starts(tmp_path):
    res = subprocess.run([sys.executable, "-m", "offboard.cli", "bench", "relay", "--out",
                          str(tmp_path / "r"), "--position-source", "gps"],
                         capture_output=True, text=True, cwd=REPO, timeout=60)
    assert res.returncode == 2 and "--position-source" in res.stderr
    assert not (tmp_path / "r").exists()


@pytest.mark.slow
@pytest.mark.bench
def test_relay_bench_flies_on_motion_capture(tmp_path):
    from onboard.logs.flightlog import read_agent_log, read_run

    base = free_bench_base()
    run_dir = tmp_path / "run"
    res = subprocess.run(
        [sys.executable, "-m", "offboard.cli", "bench", "relay", "--out", str(run_dir),
         "--duration", str(MISSION_S), "--preflight", str(PREFLIGHT_S), "--no-plots",
         "--position-source", "mocap",
         "--mavlink-base-port", str(base), "--radio-base-port", str(base + 2)],
        capture_output=True, text=True, cwd=REPO, timeout=PREFLIGHT_S + MISSION_S + 150)
    out = res.stdout + res.stderr
    assert res.stdout.strip(), out
    # The verdict of `giveway accept`, with the one known load limit of test_bench.py:
    # tracking past its declared bound on a loaded host (issue 11), which can cost s_max.
    verdict = res.stdout.strip().splitlines()[-1]
    failed = [row.split()[0] for row in res.stdout.splitlines()
              if len(row.split()) > 1 and row.split()[1] == "NO"]
    assert verdict == "verdict: PASS" or (
        verdict.startswith("verdict: FAIL: ") and failed
        and set(failed) <= {"s_max_kept", "tracking_within_bound"}), out
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["position_source"] == "mocap"
    assert summary["violations_min"] == 0
    run = read_run(run_dir)
    assert set(run.agents) == {"stand_on", "give_way"}  # the mocap logs are not agents
    for role in ("stand_on", "give_way"):
        m = summary["mocap"][role]
        assert m["sent"] > 40 * (MISSION_S + 5), m  # ~50 Hz over the flight
        assert 0.010 < m["latency_p50_s"] < 0.1, m  # 12 ms emulated + the hops after it
        assert m["ev_delay_ms"] == pytest.approx(1e3 * m["latency_p50_s"], abs=15.0), m
        log = read_agent_log(run_dir / "mocap" / f"{role}.mcap")
        rec = log.records("/mocap")
        assert all(r["latency_s"] is not None for r in rec)
        sent = [r for r in rec if r["sent"]]
        lat = np.array([r["latency_s"] for r in sent])
        assert np.all(lat > 0.0) and np.median(lat) == pytest.approx(m["latency_p50_s"])
        # The vehicle's own position came from those poses: its exit line counts them.
        vlog = (run_dir / "bench" / f"vehicle_{role}.log").read_text().splitlines()[-1]
        counts = dict(kv.split("=") for kv in vlog.split()[2:])
        assert int(counts["vision_fused"]) > 0.9 * m["sent"], vlog
    # And the agents' logged positions (the vehicles' estimates) follow the poses.
    from onboard.config.scenarios import load_scenario

    for role, which in (("stand_on", "standon"), ("give_way", "giveway")):
        e0, n0 = load_scenario("relay").__getattribute__(which).path.points_m[0][:2]
        poses = read_agent_log(run_dir / "mocap" / f"{role}.mcap").records("/mocap")
        t_pose = np.array([r["t_rx"] for r in poses])
        p_pose = np.array([r["p_ned_m"] for r in poses])
        errs = []
        for r in run.agents[role].records("/state")[::50]:
            k = min(int(np.searchsorted(t_pose, r["t"])), len(t_pose) - 1)
            n, e, d = p_pose[k]
            errs.append(float(np.linalg.norm(np.asarray(r["p"]) - (e + e0, n + n0, -d))))
        assert errs and max(errs) < 0.3, (role, max(errs))
