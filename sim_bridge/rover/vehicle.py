"""The MAVLink vehicle with a PX4 rover personality, without sockets.

:class:`RoverVehicle` is :class:`sim_bridge.px4.vehicle.Px4Vehicle` (commander, failsafes,
telemetry schedule, parameter protocol, PING/TIMESYNC, message requests, signing in the
shell) around the differential-drive model :mod:`sim_bridge.physics.diffdrive` instead of
the quadrotor, with PX4's rover offboard rules (:mod:`sim_bridge.rover.control`):

* SET_POSITION_TARGET_LOCAL_NED velocity ``vx, vy`` (or position ``x, y``) is driven; ``z``,
  ``vz``, the accelerations, ``yaw`` and ``yaw_rate`` are ignored; the heading follows the
  velocity's direction;
* SET_ATTITUDE_TARGET is not supported: as PX4's MAVLink receiver, it still counts as the
  offboard signal, but no rover controller reads it, so the rover stands still
  (``rx_ignored``; one STATUSTEXT says so);
* OFFBOARD (and arming in OFFBOARD) needs the setpoint stream at >= 2 Hz for more than 1 s;
* TAKEOFF, LAND and ALTCTL do not exist for a rover (DENIED); a disarm is never refused for
  "not landed" (PX4's commander exempts ground vehicles), and the land detector calls the
  rover landed exactly when it is disarmed (PX4 RoverLandDetector), so COM_DISARM_PRFLT
  never disarms an armed rover.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from onboard.control.frames import quat_from_yaw
from sim_bridge.physics.diffdrive import DiffDriveParams, DiffDriveState, step
from sim_bridge.px4 import modes as pm
from sim_bridge.px4.control import PositionSetpoint
from sim_bridge.px4.mavlink_io import GeoOrigin
from sim_bridge.px4.params import commander_config
from sim_bridge.px4.telemetry import AttitudeTarget, statustext
from sim_bridge.px4.vehicle import Px4Vehicle
from sim_bridge.rover.control import (
    DriveCommand,
    DriveState,
    RoverPosition,
    RoverSetpoint,
    RoverVelocity,
    StreamState,
    rover_navigator,
    stream_arrival,
    stream_established,
    velocity_control,
)
from sim_bridge.rover.params import rover_param_store
from sim_bridge.rover.telemetry import ROVER_BUILDERS, rover_autopilot_version

__all__ = ["RoverTruth", "RoverPhysics", "RoverVehicle", "drive_params"]

_M = mavlink2
_Msg = mavlink2.MAVLink_message
_DEFAULT_HOME = GeoOrigin(47.397742, 8.545594, 488.0)
_NOT_FOR_ROVERS = frozenset({pm.FlightMode.TAKEOFF, pm.FlightMode.LAND, pm.FlightMode.ALTCTL})
_ATTITUDE_TEXT = "SET_ATTITUDE_TARGET not supported for rovers"


def drive_params(robot: object) -> DiffDriveParams:
    """The model parameters of a robot vehicle file (``onboard.config.vehicles``): the
    fields both share by name (a DiffDriveParams is taken as it is)."""
    if isinstance(robot, DiffDriveParams):
        return robot
    names = [f.name for f in fields(DiffDriveParams)]
    return DiffDriveParams(**{n: getattr(robot, n) for n in names if hasattr(robot, n)})


@dataclass(frozen=True, slots=True, eq=False)
class RoverTruth:
    """The robot's true state with the views the PX4 vehicle's telemetry and shell read
    (world ENU; ``q_wxyz`` body FLU -> ENU, ``w_radps`` body FLU)."""

    drive: DiffDriveState
    v_mps: np.ndarray
    w_radps: tuple[float, float, float]
    on_ground = True  # the Tick's land flag is replaced by "disarmed" (_transition)
    crashed = False

    @classmethod
    def of(cls, drive: DiffDriveState, params: DiffDriveParams) -> RoverTruth:
        _, omega = drive.body_speeds(params)
        return cls(drive, np.array(drive.v_enu_mps(params)), (0.0, 0.0, omega))

    @property
    def p_m(self) -> np.ndarray:
        return np.array(self.drive.p_enu_m)

    @property
    def q_wxyz(self) -> np.ndarray:
        return quat_from_yaw(self.drive.yaw_rad)


class RoverPhysics:
    """:func:`sim_bridge.physics.diffdrive.step` at ``dt_s`` (1 kHz, as the quadrotor and the
    lockstep), with the seeded wheel-noise source the model asks for. ``wind`` is None: a
    ground robot is not blown about here."""

    wind = None

    def __init__(self, params: DiffDriveParams, dt_s: float = 0.001,
                 rng: np.random.Generator | None = None) -> None:
        self.params = params
        self.dt_s = float(dt_s)
        self.rng = rng if rng is not None else np.random.default_rng(0)

    def advance(self, truth: RoverTruth, cmd: DriveCommand, t: float, dt_s: float
                ) -> RoverTruth:
        drive = truth.drive
        for _ in range(max(1, round(dt_s / self.dt_s))):
            drive = step(drive, cmd.v_mps, cmd.yaw_rate_radps, self.dt_s, self.rng, self.params)
        return RoverTruth.of(drive, self.params)


class RoverVehicle(Px4Vehicle):
    """A PX4-rover-personality vehicle.

    Parameters as :class:`Px4Vehicle`, except ``params`` is the robot's
    :class:`~sim_bridge.physics.diffdrive.DiffDriveParams` and ``quadrotor`` is replaced by
    ``physics`` (default :class:`RoverPhysics` of ``params``); ``spawn_yaw_rad`` is the
    heading at power-on (ENU, from east counter-clockwise).
    """

    builders = ROVER_BUILDERS

    def __init__(self, sysid: int, params: DiffDriveParams, origin: GeoOrigin = _DEFAULT_HOME,
                 spawn_enu_m: tuple[float, float] = (0.0, 0.0), unix_time_at_boot_s: float = 0.0,
                 physics: RoverPhysics | None = None, control_rate_hz: float = 250.0,
                 noise=None, rng: np.random.Generator | None = None,
                 spawn_yaw_rad: float = 0.0) -> None:
        self.spawn_yaw_rad = float(spawn_yaw_rad)
        self.stream = StreamState()
        self.drive_ctrl = DriveState()
        self._told_attitude = False
        super().__init__(sysid, params, origin, spawn_enu_m, unix_time_at_boot_s,
                         physics if physics is not None else RoverPhysics(params),
                         control_rate_hz, noise, rng)

    # --- personality hooks ----------------------------------------------------------------
    def _initial_physics_state(self, params: DiffDriveParams) -> RoverTruth:
        x, y, _ = self.spawn_enu_m
        return RoverTruth.of(DiffDriveState(x, y, self.spawn_yaw_rad, z_m=params.ground_z_m),
                             params)

    def _initial_store(self, params):
        return rover_param_store(self.sysid)

    def _configure(self) -> None:
        self.config = commander_config(self.store)

    def autopilot_version(self) -> mavlink2.MAVLink_autopilot_version_message:
        return rover_autopilot_version(self.ctx)

    def goodbye(self) -> mavlink2.MAVLink_statustext_message:
        return statustext(pm.Severity.NOTICE, "sim_bridge rover shutting down")

    def _transition(self, event: object, t: float) -> pm.Transition:
        s = self.commander
        if isinstance(event, pm.Tick):
            event = replace(event, landed=not s.armed)  # PX4 RoverLandDetector
        elif isinstance(event, pm.ModeCommand) and event.mode in _NOT_FOR_ROVERS:
            return pm.Transition(s, pm.MavResult.DENIED, (pm.StatusText(
                pm.Severity.CRITICAL, f"Switching to {event.mode.name} denied: not for rovers"),))
        elif isinstance(event, (pm.TakeoffCommand, pm.LandCommand)):
            what = "Takeoff" if isinstance(event, pm.TakeoffCommand) else "Land"
            return pm.Transition(s, pm.MavResult.DENIED, (pm.StatusText(
                pm.Severity.CRITICAL, f"{what} denied: not for rovers"),))
        elif isinstance(event, pm.ArmCommand) and not event.arm:
            event = replace(event, force=True)  # PX4 never keeps a ground vehicle armed
        offboard_wanted = (
            (isinstance(event, pm.ModeCommand) and event.mode is pm.FlightMode.OFFBOARD
             and s.mode is not pm.FlightMode.OFFBOARD)
            or (isinstance(event, pm.ArmCommand) and event.arm and not s.armed
                and s.mode is pm.FlightMode.OFFBOARD))
        if offboard_wanted and not stream_established(self.stream, t):
            return pm.Transition(s, pm.MavResult.TEMPORARILY_REJECTED, (pm.StatusText(
                pm.Severity.CRITICAL, "OFFBOARD denied: setpoints not at 2 Hz for 1 s"),))
        return pm.transition(s, event, t, self.config)

    def snapshot(self):
        """As the PX4 vehicle's, with the reported height and climb rate the ground plane's:
        telemetry noise on a rover is horizontal only (the issue's "ground agents stay on
        the ground plane in the logs")."""
        s = super().snapshot()
        return replace(s, p_m=(s.p_m[0], s.p_m[1], self.state.drive.z_m),
                       v_mps=(s.v_mps[0], s.v_mps[1], 0.0))

    def _command(self) -> DriveCommand:
        p = self.local_p_m()
        sp = rover_navigator(self.commander, self.offboard, (p[0], p[1]), self.store)
        self.drive_ctrl, cmd = velocity_control(self.drive_ctrl, sp, self.state.drive.yaw_rad,
                                                self.store, self.dt_ctrl_s)
        speed_lim = max(float(self.store["RO_SPEED_LIM"]), 1e-6)
        self.target = AttitudeTarget(
            tuple(float(c) for c in quat_from_yaw(cmd.yaw_sp_rad)), (0.0, 0.0, cmd.yaw_rate_radps),
            min(abs(cmd.v_mps) / speed_lim, 1.0), 0)
        return cmd

    # --- receiving ----------------------------------------------------------------------------
    def _setpoint(self, sp, t: float) -> list[_Msg]:
        if not isinstance(sp, (RoverVelocity, RoverPosition)) and sp is not None:
            self.counters.rx_ignored += 1  # rotor-level commands: not a rover's business
            return []
        self.stream = stream_arrival(self.stream, t)
        return super()._setpoint(sp, t)

    def _position_target(self, sp: PositionSetpoint, t: float) -> list[_Msg]:
        rover: RoverSetpoint | None = None
        if all(map(math.isfinite, sp.v_mps[:2])):
            rover = RoverVelocity((float(sp.v_mps[0]), float(sp.v_mps[1])))
        elif all(map(math.isfinite, sp.p_m[:2])):
            rover = RoverPosition((float(sp.p_m[0]), float(sp.p_m[1])))
        if rover is None:
            self.counters.rx_ignored += 1  # z / acceleration only: nothing a rover drives
            return []
        return self._setpoint(rover, t)

    def _on_attitude_target(self, msg: _Msg, t: float) -> list[_Msg]:
        if not self._for_us(msg):
            self.counters.rx_not_for_us += 1
            return []
        self.counters.rx_ignored += 1
        out = self._setpoint(None, t)
        if not self._told_attitude:
            self._told_attitude = True
            out.append(statustext(pm.Severity.WARNING, _ATTITUDE_TEXT))
        return out

    def _takeoff_alt_m(self, param7: float, out: list) -> float:
        return math.nan  # no take-off height for a rover: the commander refuses the command
