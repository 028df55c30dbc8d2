"""The onboard core drives a ground robot through a PX4 rover: velocity setpoints (never
attitude), the pre-stream that satisfies PX4's >= 2 Hz for > 1 s rule, HOLD instead of
LAND, and a heartbeat check that the autopilot is the kind of vehicle the agent is.

The core runs against sim_bridge's rover personality on a simulated clock, every message
packed and parsed by the real MAVLink codec (``test_runtime.WireHarness``).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_runtime import WireHarness

from onboard.autopilot.rover import ROVER_PRESTREAM_S, VelocityTarget, velocity_target
from onboard.autopilot.supervisor import (
    Phase,
    SupervisorConfig,
    initial_supervisor_state,
    land_command,
    supervise,
)
from onboard.autopilot.translate import AttitudeTarget, AutopilotHeartbeat
from onboard.config.vehicles import load_vehicle
from onboard.runtime.guidance import SoloGuidance
from onboard.runtime.loop import CoreParams, OnboardCore
from onboard.runtime.rover import RoverTracker
from onboard.trajectories.bezier import BezierCurve
from onboard.trajectories.trajectory import Trajectory
from sim_bridge.rover.params import ROVER_DEPLOY_PARAMS
from sim_bridge.rover.vehicle import RoverVehicle, drive_params

ROBOT = "turtlebot3_burger"


def _line(t0: float, t1: float, end_m=(1.0, 0.5, 0.0)) -> Trajectory:
    """Rest at the origin to rest at ``end_m`` (degree 9, zero derivatives at both ends)."""
    pts = np.vstack([np.zeros((5, 3)), np.tile(np.asarray(end_m, float), (5, 1))])
    return Trajectory([BezierCurve(pts, t0, t1)])


def _rover_run(duration_s: float = 16.0, stop_at: float | None = None):
    robot = load_vehicle(ROBOT)
    sup = SupervisorConfig(ground=True, prestream_s=ROVER_PRESTREAM_S)
    core = OnboardCore(CoreParams(supervisor=sup, origin_enu_m=np.zeros(3),
                                  duration_s=duration_s),
                       SoloGuidance(_line(0.0, 12.0)), RoverTracker(robot, 0.01), -4.0)
    vehicle = RoverVehicle(1, drive_params(robot))
    for name, value in ROVER_DEPLOY_PARAMS:
        vehicle.set_param(name, value)
    harness = WireHarness(core, vehicle)
    positions: list[tuple[float, np.ndarray]] = []
    harness.run(duration_s + 2.0, stop_at=stop_at,
                on_step=lambda t, out: positions.append((t, vehicle.local_p_m())))
    return harness, vehicle, positions


def test_core_drives_the_px4_rover_with_velocity_setpoints_along_the_plan():
    harness, vehicle, positions = _rover_run()
    setpoints = [out.setpoint for _, out in harness.outputs if out.setpoint is not None]
    assert setpoints and all(isinstance(sp, VelocityTarget) for sp in setpoints)
    assert not any(isinstance(sp, AttitudeTarget) for sp in setpoints)
    phases = {}
    for t, out in harness.outputs:
        phases.setdefault(out.phase, t)
    # PX4's rule: the stream ran for more than a second before OFFBOARD was asked for.
    assert phases[Phase.REQUEST_OFFBOARD] - phases[Phase.PRESTREAM] >= ROVER_PRESTREAM_S - 1e-6
    assert Phase.OFFBOARD in phases and vehicle.counters.rx_bad_setpoints == 0
    plan = _line(0.0, 12.0)
    errors = [float(np.linalg.norm(p[:2] - plan.flat_outputs(min(t, 12.0))[0][:2]))
              for t, p in positions if 0.0 <= t <= 14.0]
    assert max(errors) < 0.05  # TurtleBot3 class robot, 0.11 m/s mean along a 1.1 m line
    assert all(p[2] == 0.0 for _, p in positions)  # on the ground plane throughout
    end = positions[-1][1]
    assert math.hypot(end[0] - 1.0, end[1] - 0.5) < 0.03


def test_mission_end_stops_the_rover_in_hold_not_land():
    harness, vehicle, _ = _rover_run(duration_s=6.0)
    final = harness.outputs[-1][1]
    assert final.phase is Phase.DONE and vehicle.commander.mode.name == "HOLD"
    sent = [c.label for _, out in harness.outputs for c in out.commands]
    assert "set mode AUTO.LOITER" in sent and "set mode AUTO.LAND" not in sent
    vehicle.advance(vehicle.t_s + 2.0)  # HOLD brakes (RO_DECEL_LIM) and stands
    assert float(np.hypot(*vehicle.state.v_mps[:2])) < 1e-3


def test_rover_supervision_rules():
    with pytest.raises(ValueError, match="prestream_s must exceed 1"):
        SupervisorConfig(ground=True)  # the multicopter's 1.0 s is not "more than 1 s"
    with pytest.raises(ValueError, match="PX4 rover"):
        SupervisorConfig(ground=True, prestream_s=1.5, firmware="ardupilot")
    cfg = SupervisorConfig(ground=True, prestream_s=ROVER_PRESTREAM_S)
    assert land_command(cfg).label == "set mode AUTO.LOITER"
    quad = AutopilotHeartbeat(t=0.1, sysid=1, armed=False, custom_mode=50593792,
                              system_status=3)
    state, _ = supervise(initial_supervisor_state(0.0), 0.1, [quad], False, cfg)
    assert state.phase is Phase.FAILED and "ground rover" in state.reason
    rover = AutopilotHeartbeat(t=0.1, sysid=1, armed=False, custom_mode=50593792,
                               system_status=3, vehicle_type=10)
    state, _ = supervise(initial_supervisor_state(0.0), 0.1, [rover], False,
                         SupervisorConfig())
    assert state.phase is Phase.FAILED and "multicopter" in state.reason


def test_velocity_target_is_ned_and_never_nan():
    sp = velocity_target(np.array([0.3, -0.2, 5.0]))  # ENU east, north; z dropped
    assert sp.v_ned_mps.tolist() == [-0.2, 0.3] and not sp.clamped
    bad = velocity_target(np.array([math.nan, 0.1, 0.0]))
    assert bad.v_ned_mps.tolist() == [0.0, 0.0] and bad.clamped


def test_a_late_drive_to_the_start_point_keeps_to_the_robots_speed():
    """OFFBOARD comes too late to reach the start point 0.5 m away by t = 0 at leisure: the
    drive then takes the robot's own caps (the multicopter's take-off caps, 1.5 m/s, would
    ask seven times its top speed and saturate)."""
    robot = load_vehicle(ROBOT)
    sup = SupervisorConfig(ground=True, prestream_s=ROVER_PRESTREAM_S)
    core = OnboardCore(CoreParams(supervisor=sup, origin_enu_m=np.zeros(3), duration_s=14.0),
                       SoloGuidance(Trajectory.hover(np.array((0.5, 0.0, 0.0)), 0.0, 14.0)),
                       RoverTracker(robot, 0.01), -4.0)
    vehicle = RoverVehicle(1, drive_params(robot))
    for name, value in ROVER_DEPLOY_PARAMS:
        vehicle.set_param(name, value)
    harness = WireHarness(core, vehicle)
    harness.run(12.0)
    kinds = [e[1] for e in core.preflight_events] + [
        r.fields["type"] for _, out in harness.outputs for r in out.records
        if r.topic == "/events"]
    assert "late_start" in kinds
    assert "setpoint_clamped" not in kinds  # the plan never asked for more than the robot has
    assert math.hypot(vehicle.local_p_m()[0] - 0.5, vehicle.local_p_m()[1]) < 0.03
