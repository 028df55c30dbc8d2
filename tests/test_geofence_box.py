"""The bench geofence is the scenario's flight volume (issue 19): an inclusion box in the
PX4 commander, uploaded in the world frame, and every bench vehicle gets it."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from offboard.bench_config import vehicle_argv
from onboard.config.scenarios import load_scenario
from onboard.config.vehicles import load_vehicle
from sim_bridge.px4 import modes as pm
from sim_bridge.px4.vehicle import Px4Vehicle

_M = mavlink2
REPO = Path(__file__).resolve().parents[1]
BOX = ((-1.0, -2.0, 0.0), (3.0, 2.0, 2.0))  # home-relative [m, ENU]


def _tick(s, t, p, cfg):
    return pm.transition(s, pm.Tick(p, landed=False), t, cfg)


@pytest.mark.parametrize("p", [(-1.1, 0.0, 1.0), (3.1, 0.0, 1.0), (0.0, -2.1, 1.0),
                               (0.0, 2.1, 1.0), (0.0, 0.0, 2.1)])
def test_leaving_the_box_on_any_face_takes_gf_action_once(p):
    cfg = pm.CommanderConfig(geofence_box_m=BOX, geofence_action=2)
    s = pm.transition(pm.initial_state(), pm.ArmCommand(True), 0.0, cfg).state
    tr = _tick(s, 0.004, (2.9, 1.9, 1.9), cfg)
    assert not tr.texts and not tr.state.geofence_breached  # inside, near a corner
    tr = _tick(tr.state, 0.008, p, cfg)
    assert tr.state.mode is pm.FlightMode.HOLD and tr.state.failsafe == "geofence"
    assert [x.text for x in tr.texts] == ["Geofence breached: switching to HOLD"]
    assert not _tick(tr.state, 0.012, p, cfg).texts  # once per breach


def test_an_empty_box_is_refused():
    with pytest.raises(ValueError, match="geofence_box_m"):
        pm.CommanderConfig(geofence_box_m=((0.0, 0.0, 0.0), (1.0, -1.0, 1.0)))


def _cmd(v: Px4Vehicle, command: int, *params: float):
    p = list(params) + [0.0] * (7 - len(params))
    msg = _M.MAVLink_command_long_message(v.sysid, 1, command, 0, *p)
    msg._header = _M.MAVLink_header(msg.id, srcSystem=1, srcComponent=191)
    return v.receive(msg, v.t_s)


def _takeoff(fence):
    """A vehicle spawned at (10, 5) in the world taking off to 2.5 m (MIS_TAKEOFF_ALT)."""
    v = Px4Vehicle(1, load_vehicle("crazyflie"), spawn_enu_m=(10.0, 5.0))
    if fence is not None:
        v.set_fence_box(*fence)
    _cmd(v, _M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    _cmd(v, _M.MAV_CMD_NAV_TAKEOFF, *[math.nan] * 7)
    out = v.advance(8.0)
    return v, [m.text for m in out if m.get_type() == "STATUSTEXT"]


def test_a_vehicle_climbing_out_of_the_volume_holds_at_its_ceiling():
    """The fence is given in the world frame (the scenario's volume): the vehicle spawned at
    (10, 5) is inside a box around that point, and a climb to 2.5 m through its 2-m ceiling
    is stopped by GF_ACTION = 2 (HOLD) just above the ceiling."""
    free, texts = _takeoff(None)
    assert free.local_p_m()[2] == pytest.approx(2.5, abs=0.1) and "Geofence" not in str(texts)
    v, texts = _takeoff(((9.0, 4.0, 0.0), (11.0, 6.0, 2.0)))
    assert "Geofence breached: switching to HOLD" in texts
    assert v.commander.mode is pm.FlightMode.HOLD and v.commander.failsafe == "geofence"
    assert 1.9 < v.local_p_m()[2] < 2.3  # held where it crossed, not at the take-off height
    # A box around the world origin does not hold the vehicle's home: breached once armed.
    v, texts = _takeoff(((-1.0, -1.0, 0.0), (1.0, 1.0, 5.0)))
    assert texts[0] == "Geofence breached: switching to HOLD"


def _sim_bridge_args(argv):
    """``argv`` as the sim-bridge's own parser reads it (what the vehicle process gets)."""
    import argparse

    from sim_bridge.vehicle import add_cli

    parser = argparse.ArgumentParser()
    add_cli(parser.add_subparsers(dest="cmd"))
    return parser.parse_args(argv)


def _fence(scen):
    argv = vehicle_argv(scen, "crazyflie", 2, 14541, (0.0, 1.5), 15000)
    return [float(x) for x in _sim_bridge_args(argv).geofence_box.split(",")]


def test_bench_vehicle_argv_parses_with_values_below_zero():
    # A volume, a spawn point and a wind whose first value is negative: as separate words
    # argparse took "-100.0,..." for an option and no bench vehicle started (found by CI).
    from onboard.config.scenarios import apply_overrides

    scen = apply_overrides(load_scenario("relay"), {"wind.mean_mps": [-1.0, 0.5, 0.0]})
    args = _sim_bridge_args(vehicle_argv(scen, "px4_sih_quad", 1, 14540, (-3.0, -2.0), 15000))
    assert args.spawn_enu == "-3.0,-2.0" and args.wind_mps.startswith("-1.0")
    assert args.geofence_box.startswith(repr(float(scen.airspace.volume_min_m[0])))


def test_bench_vehicles_get_the_flight_volume_as_their_geofence():
    from offboard.bench_config import FENCE_BELOW_GROUND_M

    scen = load_scenario("corridor")
    lo, hi = scen.airspace.volume_min_m, scen.airspace.volume_max_m
    assert _fence(scen) == [lo[0], lo[1], min(lo[2], 0.0) - FENCE_BELOW_GROUND_M, *hi]
    # A volume above the ground: the fence has no floor (as PX4's), the vehicle takes off,
    # and an estimate just below the ground (vision fusion on the pad) does not breach it.
    from onboard.config.scenarios import apply_overrides

    high = apply_overrides(scen, {"flight_volume.min_m.2": 1.0})
    assert high.airspace.volume_min_m[2] == 1.0 and _fence(high)[2] < -1.0


def test_sim_bridge_refuses_a_bad_box_naming_the_flag():
    res = subprocess.run([sys.executable, "-m", "offboard.cli", "sim-bridge", "--sysid", "1",
                          "--geofence-box", "0,0,0,1,1"], capture_output=True, text=True,
                         cwd=REPO, timeout=60)
    assert res.returncode == 2 and "--geofence-box" in res.stderr
    res = subprocess.run([sys.executable, "-m", "offboard.cli", "sim-bridge", "--sysid", "1",
                          "--geofence-box", "0,0,0,1,-1,1"], capture_output=True, text=True,
                         cwd=REPO, timeout=60)
    assert res.returncode == 2 and "--geofence-box" in res.stderr
