"""Fault injection in the lockstep simulator (``giveway sim --fault KIND:AGENT@T:DURATION``)."""

from __future__ import annotations

import math

import pytest

from offboard.cli import main
from onboard.config.faults import Fault, parse_fault
from onboard.config.scenarios import apply_overrides, load_scenario
from onboard.logs.flightlog import read_run
from sim_bridge.lockstep import run

WINDOW = (8.0, 11.0)


def _short():
    return apply_overrides(load_scenario("acceptance"), {"duration_s": 14.0, "control_hz": 50})


@pytest.mark.parametrize("text, match", [
    ("radio_blackout", "KIND:AGENT@T:DURATION"),
    ("telepathy:give_way@1:2", "kind 'telepathy'"),
    ("radio_blackout:pilot@1:2", "agent 'pilot'"),
    ("radio_blackout:give_way@soon:2", "numbers"),
    ("radio_blackout:give_way@1:0", "DURATION > 0"),
    ("compute_delay:stand_on@-1:2", "T >= 0"),
    ("radio_blackout:give_way@1:2:3", "takes no AMOUNT"),
    ("compute_delay:give_way@1:2:0", "AMOUNT of compute_delay"),
    ("tracking_disturbance:give_way@1:2:99", "AMOUNT of tracking_disturbance"),
    ("clock_offset:give_way@1:0", "nonzero"),
    ("clock_offset:give_way@1:0.05:1", "no AMOUNT"),
])
def test_bad_faults_are_named_in_one_line(text, match):
    with pytest.raises(ValueError, match=match) as exc:
        parse_fault(text)
    assert text in str(exc.value) and "\n" not in str(exc.value)


def test_cli_rejects_a_bad_fault_without_a_traceback(tmp_path, capsys):
    code = main(["sim", "acceptance", "--out", str(tmp_path / "run"), "--fault",
                 "radio_blackout:x@1:2"])
    err = capsys.readouterr().err
    assert code == 2
    assert err.startswith("giveway sim: --fault 'radio_blackout:x@1:2'"), err
    assert len(err.strip().splitlines()) == 1, err  # one line, no traceback
    assert not (tmp_path / "run").exists()  # refused before anything was written


def _rx_times(run_dir, agent):
    return [r["t"] for r in read_run(run_dir).agents[agent].records("/radio")
            if r["direction"] == "rx"]


def test_radio_blackout_silences_the_agents_radio(tmp_path):
    assert parse_fault("radio_blackout:stand_on@8:3") == Fault("radio_blackout", "stand_on",
                                                                8.0, 3.0)
    run(_short(), 1, tmp_path / "ok", vehicle_model="kinematic")
    run(_short(), 1, tmp_path / "fault", vehicle_model="kinematic",
        faults=[parse_fault("radio_blackout:stand_on@8:3")])
    inside = lambda ts: [t for t in ts if WINDOW[0] <= t < WINDOW[1]]  # noqa: E731
    for agent in ("stand_on", "give_way"):
        assert inside(_rx_times(tmp_path / "ok", agent))
        assert not inside(_rx_times(tmp_path / "fault", agent))
        assert [t for t in _rx_times(tmp_path / "fault", agent) if t >= WINDOW[1]]


def test_every_kind_parses_with_its_defaults():
    assert parse_fault("clock_offset:give_way@10:0.05") == Fault(
        "clock_offset", "give_way", 10.0, math.inf, 0.05)
    assert parse_fault("compute_delay:stand_on@1:2").amount == 0.05
    assert parse_fault("tracking_disturbance:give_way@1:0.5:2.5").amount == 2.5
    for kind in ("telemetry_freeze", "companion_freeze", "radio_blackout"):
        assert parse_fault(f"{kind}:stand_on@20:0.6") == Fault(kind, "stand_on", 20.0, 0.6)


def test_companion_freeze_stalls_the_unit_and_it_resumes(tmp_path):
    run(_short(), 1, tmp_path / "ok", vehicle_model="kinematic")
    ok = [r["t"] for r in read_run(tmp_path / "ok").agents["give_way"].records("/events")]
    assert [t for t in ok if WINDOW[0] <= t < WINDOW[1]]
    run(_short(), 1, tmp_path, vehicle_model="kinematic",
        faults=[parse_fault("companion_freeze:give_way@8:3")])
    gw = read_run(tmp_path).agents["give_way"]
    events = [r["t"] for r in gw.records("/events")]
    assert not [t for t in events if WINDOW[0] <= t < WINDOW[1]]
    assert [t for t in events if t >= WINDOW[1]]  # requests again once it runs
    # The vehicle flew on meanwhile (its state is logged every step).
    states = [r["t"] for r in gw.records("/state") if WINDOW[0] <= r["t"] < WINDOW[1]]
    assert len(states) >= 3.0 * 50 - 1


def test_a_fault_campaign_samples_records_and_counts_per_kind(tmp_path, capsys):
    import argparse

    from offboard import campaign
    from offboard.campaign import read_results, sampled_faults

    parser = argparse.ArgumentParser()
    campaign.add_cli(parser.add_subparsers())
    args = parser.parse_args(["campaign", "acceptance", "--runs", "3", "--out", str(tmp_path),
                              "--no-progress", "--no-plots", "--set", "duration_s=6",
                              "--set", "control_hz=25", "--vehicle-model", "kinematic",
                              "--fault-kinds", "radio_blackout,telemetry_freeze",
                              "--fault-window", "1,4", "--disable-monitor", "compute_delay"])
    assert args.func(args) == 0
    out = capsys.readouterr().out
    records = read_results(tmp_path)
    # Each run flies the fault its own stream drew, and its summary says so.
    for r in records:
        spec = sampled_faults({"kinds": ["radio_blackout", "telemetry_freeze"],
                               "t_window_s": [1.0, 4.0]}, r["seed"] - r["index"], r["index"])
        assert r["faults"] == list(spec)
        assert r["summary"]["faults"][0]["spec"] == spec[0]
        assert r["summary"]["monitors_disabled"] == ["compute_delay"]
        f = parse_fault(spec[0])
        assert f.kind in ("radio_blackout", "telemetry_freeze") and 1.0 <= f.t0_s <= 4.0
    kinds = {s.split(":")[0] for r in records for s in r["faults"]}
    for kind in kinds:
        assert f"| fault {kind}: runs, with s < s_min, 95 % upper bound |" in out


def test_a_bad_fault_campaign_is_refused_in_one_line(tmp_path, capsys):
    code = main(["campaign", "acceptance", "--runs", "1", "--out", str(tmp_path / "c"),
                 "--fault-kinds", "telepathy"])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("giveway campaign: fault kinds must be") and \
        len(err.strip().splitlines()) == 1, err


def test_a_push_is_sampled_only_on_an_aircraft_and_refused_for_two_robots(tmp_path, capsys):
    """A sampled tracking_disturbance on a ground robot failed its run ("not supported for
    ground robot"; 1 of 4 runs of a formation_robots campaign with every kind). The sampler
    now draws only agents a kind acts on, with as many draws, so an aircraft pair's faults
    are the same as before."""
    from offboard.campaign import CampaignConfig, plan_runs, sampled_faults

    window = {"kinds": ["tracking_disturbance", "radio_blackout"], "t_window_s": [1.0, 4.0]}
    cfg = CampaignConfig(scenario="mixed_pair", base_seed=7, ranges={}, keep_runs=False,
                         fixed={}, runner_kwargs={}, faults=window)
    specs = [parse_fault(s.faults[0]) for s in plan_runs(cfg, 40)]
    pushes = {f.agent for f in specs if f.kind == "tracking_disturbance"}
    blackouts = {f.agent for f in specs if f.kind == "radio_blackout"}
    robot = "stand_on" if load_scenario("mixed_pair").standon.limits.planar else "give_way"
    assert pushes and robot not in pushes
    assert blackouts == {"stand_on", "give_way"}
    # An aircraft pair draws what it drew before the rule (these three from ff96cb3).
    assert [sampled_faults(window, 7, i)[0] for i in range(3)] == [
        "radio_blackout:give_way@2.453:2.3142",
        "tracking_disturbance:give_way@2.872:0.3790:4.4082",
        "tracking_disturbance:give_way@1.351:0.3622:3.7831"]
    code = main(["campaign", "formation_robots", "--runs", "2", "--out", str(tmp_path / "c"),
                 "--no-progress", "--fault-kinds", "radio_blackout,tracking_disturbance"])
    err = capsys.readouterr().err
    assert code == 2 and "tracking_disturbance acts on no agent" in err, err
    assert "Traceback" not in err and not (tmp_path / "c" / "results.jsonl").exists()


def test_a_clock_offset_shifts_the_agents_own_time(tmp_path):
    """From T on, the give-way flies (and stamps) on its clock: its reference at mission time
    t is its plan at t + offset; before T, and the stand-on's throughout, are unshifted."""
    from onboard.config.channels import load_channel
    from onboard.units.build import build_units

    scen = _short()
    run(scen, 1, tmp_path, vehicle_model="kinematic",
        faults=[parse_fault("clock_offset:give_way@5:0.5")])
    units = build_units(scen, "event", load_channel(scen.channel.file), 0.2)
    desired = units["give_way"].cfg.desired
    gw = read_run(tmp_path).agents["give_way"]
    # Up to the first plan change the desired trajectory is in force.
    t_plan = min([r["t"] for r in gw.records("/trajectory") if r["t"] > 0.0] + [8.0])
    assert t_plan > 5.5, t_plan
    for r in gw.records("/setpoint"):
        if 1.0 <= r["t"] < t_plan:
            t_own = r["t"] + (0.5 if r["t"] >= 5.0 else 0.0)
            assert r["p_ref"] == pytest.approx(list(desired.eval(t_own)), abs=1e-9)
    sent = [r for r in gw.records("/radio") if r["direction"] == "tx" and r["t"] >= 5.0]
    assert sent  # (the radio runs on the shifted clock too: its stamps are checked by RTTs)
