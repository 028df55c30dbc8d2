"""The give-way's quiet step (``onboard.units.giveway._quiet_step``) equals its full step.

Nearly every control step of ``A_G`` has nothing new but the own tracking error; the quiet
step returns its state and output from the predicates the full step decides by. Here every
step a run takes quietly is also taken the full way (``full_step``, from the same state and
inputs) and both results must be equal, field by field and bit for bit: on every shipped
scenario, so that a new one is covered without editing this file, and under the faults and
the baseline that reach the quiet step's guards.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
from _same import same as _same

import onboard.units.giveway as gw
from onboard.config.faults import parse_faults
from sim_bridge.lockstep import run

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = sorted(p.stem for p in (ROOT / "scenarios").glob("*.toml"))


@pytest.fixture
def checked(monkeypatch):
    """Every quiet step checked against the full step; returns the counts."""
    quiet = gw._quiet_step
    counts = {"quiet": 0, "full": 0}

    def checking(cfg, st, t, local, inbox):
        got = quiet(cfg, st, t, local, inbox)
        if got is None:
            counts["full"] += 1
            return None
        counts["quiet"] += 1
        want = gw.full_step(cfg, st, t, local, inbox)
        for part, g, w in zip(("state", "output"), got, want, strict=True):
            bad = [f.name for f in dataclasses.fields(w)
                   if not _same(getattr(g, f.name), getattr(w, f.name))]
            assert not bad, f"t={t}: the quiet step's {part} differs in {bad}"
        return got

    monkeypatch.setattr(gw, "_quiet_step", checking)
    return counts


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_quiet_steps_equal_full_steps(scenario, checked):
    run(scenario, 1, vehicle_model="kinematic")
    if checked["quiet"] + checked["full"] == 0:
        pytest.skip(f"{scenario}: no event-based give-way unit (formation or robots)")
    # The shortcut is taken (else this proves nothing) and the full step still runs.
    assert checked["quiet"] > checked["full"] > 0


@pytest.mark.parametrize("faults", [
    "compute_delay:give_way@10:5:0.05",
    "telemetry_freeze:give_way@12:1",
    "radio_blackout:stand_on@15:3",
    "clock_offset:stand_on@8:0.2",
    "tracking_disturbance:give_way@20:2",
])
def test_quiet_steps_under_faults(faults, checked):
    run("relay", 3, vehicle_model="kinematic", faults=parse_faults([faults]))
    assert checked["quiet"] > checked["full"] > 0


def test_quiet_steps_full_physics_and_periodic(checked):
    run("relay", 2)
    run("relay", 2, vehicle_model="kinematic", baseline="periodic")
    assert checked["quiet"] > checked["full"] > 0


def test_compute_delay_and_new_data_take_the_full_step():
    """The guards: a step with a measured compute delay, or with anything in its inbox,
    is never quiet (both change what the full step computes)."""
    from onboard.config.channels import load_channel
    from onboard.config.scenarios import load_scenario
    from onboard.units.build import build_units
    from onboard.units.interfaces import LinkAttempt, LocalState

    scen = load_scenario("relay")
    unit = build_units(scen, "event", load_channel(scen.channel.file), (0.2, 0.2),
                       emit_prediction=False)["give_way"]
    traj = unit.cfg.desired
    p, v = traj.eval(0.0), traj.eval(0.0, 1)
    unit.step(0.0, LocalState(p, v), [])
    st, t = unit.state, 0.004
    assert gw._quiet_step(unit.cfg, st, t, LocalState(p, v), []) is not None
    assert gw._quiet_step(unit.cfg, st, t, LocalState(p, v, compute_delay_s=0.01), []) is None
    assert gw._quiet_step(unit.cfg, st, t, LocalState(p, v), [LinkAttempt(t, True)]) is None
