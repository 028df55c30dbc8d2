"""The MAVLink vehicle with an ArduCopter personality, without sockets.

:class:`CopterVehicle` is :class:`sim_bridge.px4.vehicle.Px4Vehicle` (physics, control
loop, telemetry schedule, parameter protocol, PING/TIMESYNC, message requests) with the
ArduCopter parts swapped in: parameters and their C-cast encoding
(:mod:`sim_bridge.ardupilot.params`), the mode/failsafe state machine
(:mod:`sim_bridge.ardupilot.modes`), the GUIDED navigator and thrust convention
(:mod:`sim_bridge.ardupilot.control`), and the HEARTBEAT (:mod:`sim_bridge.ardupilot.telemetry`).
"""

from __future__ import annotations

import math

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from onboard.control.frames import yaw_from_quat
from sim_bridge.ardupilot import modes as am
from sim_bridge.ardupilot.control import (
    ClimbAttitudeSetpoint,
    climb_rate_from_thrust,
    copter_setpoint,
)
from sim_bridge.ardupilot.params import (
    GUID_OPTIONS_THRUST,
    copter_gains,
    copter_param_store,
    pack_c_cast,
    unpack_c_cast,
)
from sim_bridge.ardupilot.telemetry import COPTER_BUILDERS, copter_autopilot_version
from sim_bridge.physics.quadrotor import AttitudeCommand
from sim_bridge.px4 import modes as pm
from sim_bridge.px4.control import (
    AttitudeSetpoint,
    PositionSetpoint,
    Setpoint,
    position_control,
    thrust_yaw_to_quat,
)
from sim_bridge.px4.vehicle import Px4Vehicle

__all__ = ["CopterVehicle"]

_M = mavlink2
_Msg = mavlink2.MAVLink_message
_NAN = math.nan
_GUIDED = frozenset({am.CopterMode.GUIDED, am.CopterMode.GUIDED_NOGPS})


def _param(p: tuple, i: int) -> int:
    x = p[i]
    return int(x) if math.isfinite(x) and abs(x) < 2**31 else -1


class CopterVehicle(Px4Vehicle):
    """An ArduCopter-personality vehicle; constructor as :class:`Px4Vehicle`."""

    builders = COPTER_BUILDERS

    def _initial_store(self, params):
        return copter_param_store(self.sysid, params.hover_thrust_norm)

    def _initial_commander(self) -> am.CopterState:
        return am.initial_copter_state()

    def _configure(self) -> None:
        st = self.store
        self.config = am.CopterConfig(
            my_gcs_sysid=int(st["SYSID_MYGCS"]), gcs_failsafe=int(st["FS_GCS_ENABLE"]),
            gcs_timeout_s=float(st["FS_GCS_TIMEOUT"]), disarm_delay_s=float(st["DISARM_DELAY"]),
            rtl_alt_m=float(st["RTL_ALT"]) / 100.0,
        )
        self._gains = self._gains_takeoff = copter_gains(st)
        self.thrust_is_thrust = bool(int(st["GUID_OPTIONS"]) & GUID_OPTIONS_THRUST)

    def _transition(self, event: object, t: float) -> pm.Transition:
        return am.copter_transition(self.commander, event, t, self.config)

    def _apply(self, tr: pm.Transition, out: list) -> pm.MavResult | None:
        if tr.state.mode is not self.commander.mode:
            self.offboard = None  # a GUIDED setpoint does not outlive the mode it came in
        return super()._apply(tr, out)

    def pack_value(self, value: float, param_type: int) -> float:
        return pack_c_cast(value, param_type)

    def unpack_value(self, wire: float, param_type: int) -> float:
        return unpack_c_cast(wire, param_type)

    def autopilot_version(self) -> mavlink2.MAVLink_autopilot_version_message:
        return copter_autopilot_version(self.ctx)

    def goodbye(self) -> mavlink2.MAVLink_statustext_message:
        return self.texts(pm.Severity.NOTICE, "sim_bridge ArduCopter vehicle shutting down")[0]

    # --- flying -------------------------------------------------------------------------------
    def _navigate(self):
        return copter_setpoint(self.commander, self.offboard, self.t_s, self.store), False

    def _fly(self, sp, takeoff: bool):
        if not isinstance(sp, ClimbAttitudeSetpoint):
            return super()._fly(sp, takeoff)
        st = self.state
        v = st.v_mps
        yaw_now = yaw_from_quat(st.q_wxyz)
        self.ctrl, out = position_control(
            self.ctrl, PositionSetpoint(v_mps=(_NAN, _NAN, sp.climb_rate_mps)), self.local_p_m(),
            (float(v[0]), float(v[1]), float(v[2])), yaw_now, self._gains, self.dt_ctrl_s,
        )
        q = sp.q_wxyz
        if sp.yaw_hold:
            q = thrust_yaw_to_quat((0.0, 0.0, 1.0), yaw_now)
        if q is None:
            cos_tilt = 1.0
        else:  # body z's world-up component: the thrust that lifts is thrust * cos(tilt)
            w, x, y, _ = q
            cos_tilt = 1.0 - 2.0 * (x * x + y * y)
        thrust = min(out.thrust_norm / max(cos_tilt, 0.5), self._gains.thr_max)
        self._last_thrust = thrust
        return AttitudeCommand(np.asarray(q if q is not None else st.q_wxyz), thrust,
                               np.asarray(sp.body_rates_radps), q is None)

    # --- receiving ----------------------------------------------------------------------------
    def _setpoint(self, sp: Setpoint, t: float) -> list[_Msg]:
        mode = self.commander.mode
        if mode not in _GUIDED or (mode is am.CopterMode.GUIDED_NOGPS
                                   and not isinstance(sp, AttitudeSetpoint)):
            self.counters.rx_ignored += 1  # ArduCopter drops setpoints outside GUIDED
            return []
        if isinstance(sp, AttitudeSetpoint) and not self.thrust_is_thrust:
            sp = ClimbAttitudeSetpoint(sp.q_wxyz, sp.body_rates_radps, climb_rate_from_thrust(
                sp.thrust_norm, float(self.store["WPNAV_SPEED_UP"]),
                float(self.store["WPNAV_SPEED_DN"])))
        return super()._setpoint(sp, t)

    def _on_heartbeat(self, msg: _Msg, t: float) -> list[_Msg]:
        if msg.get_srcSystem() != self.config.my_gcs_sysid:
            return []  # only SYSID_MYGCS keeps the GCS failsafe quiet, whatever its type
        out: list = []
        self._apply(self._transition(am.MyGcsHeartbeat(), t), out)
        return out

    def _on_set_mode(self, msg: _Msg, t: float) -> list[_Msg]:
        if msg.target_system != self.sysid:
            self.counters.rx_not_for_us += 1
            return []
        out: list = []
        self._apply(self._transition(am.CopterModeCommand(int(msg.custom_mode)), t), out)
        return [*out, self.build("HEARTBEAT")]

    def _dispatch(self, cmd: int, p: tuple, t: float, out: list) -> tuple[pm.MavResult, list]:

        if cmd == _M.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] not in (0.0, 1.0):
                return pm.MavResult.DENIED, []
            ev = pm.ArmCommand(arm=p[0] == 1.0, force=_param(p, 1) in am.FORCE_ARM_MAGICS)
        elif cmd == _M.MAV_CMD_DO_SET_MODE:
            if not _param(p, 0) & _M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return pm.MavResult.DENIED, []
            ev = am.CopterModeCommand(_param(p, 1))
        elif cmd == _M.MAV_CMD_NAV_TAKEOFF:
            ev = pm.TakeoffCommand(p[6])  # ArduCopter: metres above home
        elif cmd == _M.MAV_CMD_NAV_LAND:
            ev = pm.LandCommand()
        elif cmd == _M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            ev = pm.ReturnCommand()
        else:
            return super()._dispatch(cmd, p, t, out)
        return self._apply(self._transition(ev, t), out), [self.build("HEARTBEAT")]


CopterVehicle.handlers = {**Px4Vehicle.handlers, "SET_MODE": "_on_set_mode"}
