"""The MAVLink vehicle with a PX4 personality, without sockets: messages in, messages out.

:class:`Px4Vehicle` wires the pure parts together around the software quadrotor:

* ``receive(msg, t)`` handles one decoded MAVLink message at vehicle time ``t`` (s) and
  returns the replies (COMMAND_ACK, PARAM_VALUE, PING, TIMESYNC, STATUSTEXT, ...);
* ``advance(t)`` runs the 250 Hz control loop (commander tick, navigator, position
  controller, quadrotor physics at 1 kHz) up to ``t`` and returns the telemetry due.

It never reads a clock or a socket: the shell in ``sim_bridge/vehicle.py`` passes the
time and moves the bytes, and tests drive it on a simulated clock. The object holds the
state (commander, parameters, quadrotor, stream schedule); every decision is made by the
pure functions of the other modules of :mod:`sim_bridge.px4`: ``modes``, ``control``,
``mavlink_io`` and ``telemetry``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from onboard.autopilot.dialect import decode_rotor_command
from onboard.control.frames import yaw_from_quat
from onboard.control.vehicle import VehicleParams
from sim_bridge.physics.quadrotor import (
    AttitudeCommand,
    Quadrotor,
    QuadState,
    RotorCommand,
    SensorNoise,
)
from sim_bridge.px4 import modes as pm
from sim_bridge.px4 import vision as ev
from sim_bridge.px4.control import (
    AttitudeSetpoint,
    ControllerState,
    PositionSetpoint,
    RotorSetpoint,
    Setpoint,
    gains_from_params,
    navigator_setpoint,
    position_control,
)
from sim_bridge.px4.ftp import ftp_reply
from sim_bridge.px4.mavlink_io import (
    GeoOrigin,
    attitude_setpoint_from_wire,
    default_schedule,
    due_streams,
    position_setpoint_from_wire,
    with_interval,
)
from sim_bridge.px4.params import commander_config, pack_param, px4_param_store, unpack_param
from sim_bridge.px4.telemetry import (
    BUILDERS,
    STATUSTEXT_CHUNK,
    AttitudeTarget,
    Snapshot,
    TelemetryContext,
    autopilot_version,
    statustext,
    statustext_chunks,
)

__all__ = ["VehicleCounters", "Px4Vehicle", "FORCE_ARM_MAGIC", "UNSIGNED_ALLOWED_MSG_IDS"]

_M = mavlink2
_Msg = mavlink2.MAVLink_message
FORCE_ARM_MAGIC = 21196  # MAV_CMD_COMPONENT_ARM_DISARM param2 that skips the checks
# PX4 (mavlink_receiver / MAVLink signing docs) accepts these unsigned even when signing is on.
UNSIGNED_ALLOWED_MSG_IDS = frozenset(
    {_M.MAVLINK_MSG_ID_HEARTBEAT, _M.MAVLINK_MSG_ID_RADIO_STATUS,
     _M.MAVLINK_MSG_ID_ADSB_VEHICLE, _M.MAVLINK_MSG_ID_COLLISION}
)
_STREAM_BY_ID = {getattr(_M, f"MAVLINK_MSG_ID_{name}"): name for name in BUILDERS}
_DEFAULT_HOME = GeoOrigin(47.397742, 8.545594, 488.0)  # PX4 SITL's default home (Zurich)


@dataclass(slots=True)
class VehicleCounters:
    """Counts the shell and the tests read (mutable on purpose: statistics, not state)."""

    rx_messages: int = 0
    rx_not_for_us: int = 0
    rx_bad_setpoints: int = 0
    rx_ignored: int = 0
    commands: int = 0
    unsupported_commands: int = 0
    vision_fused: int = 0
    vision_rejected: int = 0  # stale, jump, wrong frame or non-finite (sim_bridge.px4.vision)


class Px4Vehicle:
    """A PX4-personality vehicle around :class:`sim_bridge.physics.quadrotor.Quadrotor`.

    Parameters
    ----------
    sysid : int
        MAVLink system id (1..254); the component id is 1 (autopilot).
    params : VehicleParams
        The airframe.
    origin : GeoOrigin
        Geodetic position of the local origin (the take-off point on the ground).
    spawn_enu_m : tuple of 2 float
        Where the local origin is in the shared world ENU frame (m, east, north): the
        physics runs in world coordinates so two vehicles share one frame.
    unix_time_at_boot_s : float
        Unix time of vehicle time 0 (for SYSTEM_TIME), injected by the shell.
    quadrotor : Quadrotor or None
        Physics (default: ``Quadrotor(params)``, 1 kHz, no wind).
    control_rate_hz : float
        Rate of the commander tick and the position controller (PX4 runs them near 250 Hz).
    noise : SensorNoise or None
        White noise on the *reported* position/velocity (each telemetry message draws its
        own), for exercising the onboard filter; the vehicle's own controllers use the
        truth, as PX4's use its EKF. ``None``: telemetry is the truth.
    rng : numpy.random.Generator or None
        Source of that noise (required with ``noise``): same seed, same telemetry.
    """

    def __init__(
        self,
        sysid: int,
        params: VehicleParams,
        origin: GeoOrigin = _DEFAULT_HOME,
        spawn_enu_m: tuple[float, float] = (0.0, 0.0),
        unix_time_at_boot_s: float = 0.0,
        quadrotor: Quadrotor | None = None,
        control_rate_hz: float = 250.0,
        noise: SensorNoise | None = None,
        rng: np.random.Generator | None = None,
    ) -> None:
        if not 1 <= int(sysid) <= 254:
            raise ValueError(f"sysid must be in 1..254, got {sysid}")
        self.quad = quadrotor if quadrotor is not None else self._default_physics(params)
        dt = 1.0 / control_rate_hz
        steps = round(dt / self.quad.dt_s)
        if steps < 1 or abs(steps * self.quad.dt_s - dt) > 1e-9:
            raise ValueError(
                f"control_rate_hz={control_rate_hz} must divide the physics rate "
                f"{1.0 / self.quad.dt_s:g} Hz"
            )
        self.sysid = int(sysid)
        self.params = params
        self.dt_ctrl_s = steps * self.quad.dt_s
        self.spawn_enu_m = (float(spawn_enu_m[0]), float(spawn_enu_m[1]), 0.0)
        self.ctx = TelemetryContext(self.sysid, origin, float(unix_time_at_boot_s))
        self.store = self._initial_store(params)
        self.fence_box_enu_m: tuple[tuple[float, ...], tuple[float, ...]] | None = None
        self._configure()
        self.commander = self._initial_commander()
        self.state = self._initial_physics_state(params)
        self.schedule = default_schedule(0.0)
        self.t_s = 0.0
        self.offboard: Setpoint | None = None
        self.ctrl = ControllerState()
        self.target = AttitudeTarget()
        self.counters = VehicleCounters()
        self._text_id = 0  # id of the last chunked STATUSTEXT
        if noise is not None and rng is None:
            raise ValueError("noise needs an injected rng (numpy.random.Generator)")
        self.noise = noise
        self.rng = rng
        self.vision: ev.VisionEstimate | None = None  # None: the estimate is the truth

    # --- what a personality changes (sim_bridge.ardupilot.vehicle overrides these) -------------
    builders = BUILDERS  # stream name -> telemetry builder
    # External vision as EKF2 fuses it (set by _configure); a personality whose _configure
    # does not set it (ArduCopter) keeps the truth as its estimate.
    vision_cfg: ev.VisionConfig | None = None
    handlers: dict[str, str] = {}  # MAVLink message type -> handler method name (set below)

    def _default_physics(self, params: VehicleParams) -> Quadrotor:
        return Quadrotor(params)

    def _initial_physics_state(self, params: VehicleParams) -> QuadState:
        """The vehicle at power-on (on the ground at its spawn point); sets what the
        cascade starts from."""
        self._last_thrust = self._gains.thr_hover
        return QuadState.landed_at(self.spawn_enu_m, params)

    def _initial_store(self, params: VehicleParams):
        return px4_param_store(self.sysid, min(max(params.hover_thrust_norm, 0.1), 0.8))

    def _initial_commander(self):
        return pm.initial_state()

    def _transition(self, event: object, t: float) -> pm.Transition:
        return pm.transition(self.commander, event, t, self.config)

    def _navigate(self) -> tuple[Setpoint | None, bool]:
        """The setpoint of the current mode and whether the take-off climb rate applies."""
        return navigator_setpoint(self.commander, self.offboard, self.store)

    def pack_value(self, value: float, param_type: int) -> float:
        """A parameter value -> PARAM_VALUE's float (PX4: bytewise)."""
        return pack_param(value, param_type)

    def unpack_value(self, wire: float, param_type: int) -> float:
        return unpack_param(wire, param_type)

    def autopilot_version(self) -> mavlink2.MAVLink_autopilot_version_message:
        return autopilot_version(self.ctx)

    def _configure(self) -> None:
        """Derive what the loop reads from the parameters (once per PARAM_SET, not per tick)."""
        self.config = commander_config(self.store)
        if self.fence_box_enu_m is not None:
            # The fence is uploaded in the world frame; the commander checks home-relative
            # positions (local_p_m: x and y from the spawn point, z from the ground).
            s = self.spawn_enu_m
            lo, hi = (tuple(q - o for q, o in zip(c, s, strict=True)) for c in self.fence_box_enu_m)
            self.config = replace(self.config, geofence_box_m=(lo, hi))
        self._gains = gains_from_params(self.store)
        self._gains_takeoff = gains_from_params(self.store, float(self.store["MPC_TKO_SPEED"]))
        try:
            self.vision_cfg = ev.vision_config(self.store)
        except KeyError:
            self.vision_cfg = None  # a personality without EKF2 (ArduPilot): truth

    # --- views --------------------------------------------------------------------------------
    def local_p_m(self) -> tuple[float, float, float]:
        """Position ENU relative to the local origin (m)."""
        p = self.state.p_m
        s = self.spawn_enu_m
        return (float(p[0]) - s[0], float(p[1]) - s[1], float(p[2]))

    def estimate(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """The vehicle's own position (local ENU, m) and velocity (ENU, m/s): the external-
        vision estimate when EKF2_EV_CTRL fuses it, the truth otherwise."""
        if self.vision is not None:
            return self.vision.p_enu_m, self.vision.v_enu_mps
        v = self.state.v_mps
        return self.local_p_m(), (float(v[0]), float(v[1]), float(v[2]))

    def snapshot(self) -> Snapshot:
        """What telemetry reports now; position/velocity carry the measurement noise if any."""
        st = self.state
        p, v = self.estimate()
        if self.noise is not None:
            n = self.rng.standard_normal(6)
            ps, vs = self.noise.pos_sigma_m, self.noise.vel_sigma_mps
            p = (p[0] + ps * n[0], p[1] + ps * n[1], p[2] + ps * n[2])
            v = (v[0] + vs * n[3], v[1] + vs * n[4], v[2] + vs * n[5])
        return Snapshot(
            self.t_s, p, v, tuple(float(c) for c in st.q_wxyz),
            tuple(float(c) for c in st.w_radps), self.commander, self.target,
        )

    def build(self, name: str) -> mavlink2.MAVLink_message:
        """Telemetry message ``name`` (a key of ``sim_bridge.px4.telemetry.BUILDERS``) for now."""
        return self.builders[name](self.snapshot(), self.ctx)

    # --- the control loop ---------------------------------------------------------------------
    def _apply(self, tr: pm.Transition, out: list) -> pm.MavResult | None:
        before = (self.commander.armed, self.commander.mode)
        self.commander = tr.state
        if (tr.state.armed, tr.state.mode) != before:
            self.ctrl = ControllerState()  # a new flight phase starts without old windup
        for text in tr.texts:
            out.extend(self.texts(text.severity, text.text))
        return tr.result

    def texts(self, severity: int, text: str) -> list[mavlink2.MAVLink_message]:
        """STATUSTEXT of any length: chunks with this vehicle's next id when over 50
        characters (PX4 numbers its long texts so a receiver can join the chunks)."""
        if len(text) > STATUSTEXT_CHUNK:
            self._text_id = self._text_id % 0xFFFF + 1
        return statustext_chunks(severity, text, self._text_id)

    def _command(self) -> AttitudeCommand | RotorCommand:
        sp, takeoff = self._navigate()
        return self._fly(sp, takeoff)

    def _fly(self, sp: Setpoint | None, takeoff: bool) -> AttitudeCommand | RotorCommand:
        """The quadrotor command that flies ``sp`` now (rotors off for ``None``)."""
        st = self.state
        if sp is None:
            self.target = AttitudeTarget(tuple(float(c) for c in st.q_wxyz), (0.0, 0.0, 0.0), 0.0)
            return RotorCommand(np.zeros(4))
        if isinstance(sp, RotorSetpoint):
            return RotorCommand(np.asarray(sp.rotor_radps))
        if isinstance(sp, AttitudeSetpoint):
            thrust = sp.thrust_norm if sp.thrust_norm is not None else self._last_thrust
            self._last_thrust = thrust
            q = sp.q_wxyz if sp.q_wxyz is not None else tuple(float(c) for c in st.q_wxyz)
            mask = 128 if sp.q_wxyz is None else 0
            self.target = AttitudeTarget(q, sp.body_rates_radps, thrust, mask)
            return AttitudeCommand(np.asarray(q), thrust, np.asarray(sp.body_rates_radps),
                                   sp.q_wxyz is None)
        gains = self._gains_takeoff if takeoff else self._gains
        p, v = self.estimate()
        self.ctrl, out = position_control(
            self.ctrl, sp, p, v, yaw_from_quat(st.q_wxyz), gains, self.dt_ctrl_s,
        )
        self._last_thrust = out.thrust_norm
        self.target = AttitudeTarget(out.q_wxyz, (0.0, 0.0, out.yaw_rate_ff_radps),
                                     out.thrust_norm, 0)
        return AttitudeCommand(np.asarray(out.q_wxyz), out.thrust_norm,
                               np.array([0.0, 0.0, out.yaw_rate_ff_radps]))

    def control_step(self) -> list[mavlink2.MAVLink_message]:
        """One control period: commander tick, setpoint, physics for ``dt_ctrl_s``, telemetry."""
        out: list[mavlink2.MAVLink_message] = []
        st = self.state
        self._select_estimator()
        valid = self.vision is None or self.vision.valid
        tick = pm.Tick(self.estimate()[0], landed=bool(st.on_ground or st.crashed),
                       healthy=not st.crashed and valid, position_valid=valid)
        self._apply(self._transition(tick, self.t_s), out)
        command = self._command()
        self.state = self.quad.advance(self.state, command, self.t_s, self.dt_ctrl_s)
        self.t_s += self.dt_ctrl_s
        if self.vision is not None:
            accel = (self.state.v_mps - st.v_mps) / self.dt_ctrl_s  # what the IMU measures
            self.vision = ev.predict(self.vision, accel, self.t_s, self.dt_ctrl_s,
                                     self.vision_cfg)
        self.schedule, names = due_streams(self.schedule, self.t_s)
        out.extend(self.build(n) for n in names)
        return out

    def _select_estimator(self) -> None:
        """Switch between truth and external vision as EKF2_EV_CTRL says, on the ground
        only (PX4 applies estimator changes at the next boot)."""
        want = self.vision_cfg is not None and self.vision_cfg.enabled
        if want == (self.vision is not None) or self.commander.armed:
            return
        v = self.state.v_mps
        self.vision = ev.initial(self.local_p_m(), v) if want else None

    def advance(self, t: float) -> list[mavlink2.MAVLink_message]:
        """Run control periods while the next one ends at or before ``t`` (s)."""
        out: list[mavlink2.MAVLink_message] = []
        while self.t_s + self.dt_ctrl_s <= t + 1e-12:
            out.extend(self.control_step())
        return out

    def next_step_time(self) -> float:
        """Vehicle time at which the next control period ends (s)."""
        return self.t_s + self.dt_ctrl_s

    # --- receiving ----------------------------------------------------------------------------
    def _for_us(self, msg: mavlink2.MAVLink_message) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        return ts in (0, self.sysid) and tc in (0, 1)

    def receive(self, msg: mavlink2.MAVLink_message, t: float) -> list[mavlink2.MAVLink_message]:
        """Handle one decoded message at vehicle time ``t`` (s); returns the replies."""
        self.counters.rx_messages += 1
        if msg.get_srcSystem() == self.sysid and msg.get_srcComponent() == 1:
            return []  # our own traffic looped back (broadcast or a mirrored port)
        name = self.handlers.get(msg.get_type())
        if name is None:
            rotor = None
            try:
                rotor = decode_rotor_command(msg)
            except ValueError:
                self.counters.rx_bad_setpoints += 1
                return []
            if rotor is None:
                self.counters.rx_ignored += 1
                return []
            if rotor.target_system != self.sysid or rotor.target_component not in (0, 1):
                self.counters.rx_not_for_us += 1
                return []
            return self._setpoint(RotorSetpoint(rotor.rotor_radps), t)
        return getattr(self, name)(msg, t)

    def _setpoint(self, sp: Setpoint, t: float) -> list[mavlink2.MAVLink_message]:
        self.offboard = sp
        out: list = []
        self._apply(self._transition(pm.SetpointArrived(), t), out)
        return out

    def _on_heartbeat(self, msg: _Msg, t: float) -> list[_Msg]:
        if msg.type == _M.MAV_TYPE_GCS:
            out: list = []
            self._apply(self._transition(pm.GcsHeartbeat(), t), out)
            return out
        return []

    def _on_ping(self, msg: _Msg, t: float) -> list[_Msg]:
        if msg.target_system != 0:
            return []  # a reply to someone's ping, not a request
        return [_M.MAVLink_ping_message(msg.time_usec, msg.seq, msg.get_srcSystem(),
                                        msg.get_srcComponent())]

    def _on_timesync(self, msg: _Msg, t: float) -> list[_Msg]:
        if msg.tc1 != 0:
            return []  # an answer to our own request
        return [_M.MAVLink_timesync_message(int(t * 1e9), msg.ts1)]

    def _on_vision(self, msg: _Msg, t: float) -> list[_Msg]:
        """ODOMETRY / VISION_POSITION_ESTIMATE into the external-vision fusion."""
        if self.vision is None:
            self.counters.rx_ignored += 1  # EKF2_EV_CTRL = 0: PX4 ignores them too
            return []
        sample = vision_sample_from_wire(msg)
        if sample is None:
            self.counters.vision_rejected += 1
            return []
        self.vision, verdict = ev.fuse(self.vision, sample, t, self.vision_cfg)
        if verdict in ("fused", "reset"):
            self.counters.vision_fused += 1
        else:
            self.counters.vision_rejected += 1
        return []

    def _on_attitude_target(self, msg: _Msg, t: float) -> list[_Msg]:
        if not self._for_us(msg):
            self.counters.rx_not_for_us += 1
            return []
        try:
            sp = attitude_setpoint_from_wire(
                msg.type_mask, tuple(msg.q),
                (msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate), msg.thrust,
            )
        except ValueError:
            self.counters.rx_bad_setpoints += 1
            return []
        return self._setpoint(sp, t)

    def _on_position_target(self, msg: _Msg, t: float) -> list[_Msg]:
        if not self._for_us(msg):
            self.counters.rx_not_for_us += 1
            return []
        try:
            sp = position_setpoint_from_wire(
                msg.coordinate_frame, msg.type_mask, (msg.x, msg.y, msg.z),
                (msg.vx, msg.vy, msg.vz), (msg.afx, msg.afy, msg.afz), msg.yaw, msg.yaw_rate,
            )
        except ValueError:
            self.counters.rx_bad_setpoints += 1
            return []
        return self._position_target(sp, t)

    def _position_target(self, sp: PositionSetpoint, t: float) -> list[_Msg]:
        """A valid SET_POSITION_TARGET_LOCAL_NED's setpoint (a rover takes only x, y)."""
        return self._setpoint(sp, t)

    # --- parameters ---------------------------------------------------------------------------
    def param_value(self, index: int) -> mavlink2.MAVLink_param_value_message:
        d = self.store.defs[index]
        return _M.MAVLink_param_value_message(
            d.name.encode(), self.pack_value(self.store.values[index], d.param_type), d.param_type,
            len(self.store), index,
        )

    def _on_param_request_list(self, msg: _Msg, t: float) -> list[_Msg]:
        if not self._for_us(msg):
            return []
        return [self.param_value(i) for i in range(len(self.store))]

    def _param_index(self, name: bytes | str, index: int) -> int | None:
        if 0 <= index < len(self.store):
            return index
        key = name.decode("ascii", "replace") if isinstance(name, bytes) else name
        try:
            return self.store.index(key.rstrip("\x00"))
        except KeyError:
            return None

    def _on_param_request_read(self, msg: _Msg, t: float) -> list[_Msg]:
        if not self._for_us(msg):
            return []
        i = self._param_index(msg.param_id, msg.param_index)
        return [] if i is None else [self.param_value(i)]  # PX4 stays silent on unknown names

    def set_fence_box(self, min_enu_m: tuple[float, float, float],
                      max_enu_m: tuple[float, float, float]) -> None:
        """Upload an inclusion fence: the box [world ENU, m] (the scenario's flight volume)
        the commander keeps the vehicle in by ``GF_ACTION`` (``ValueError`` if empty)."""
        box = (tuple(float(x) for x in min_enu_m), tuple(float(x) for x in max_enu_m))
        old, self.fence_box_enu_m = self.fence_box_enu_m, box
        try:
            self._configure()
        except ValueError:
            self.fence_box_enu_m = old
            raise

    def set_param(self, name: str, value: float) -> None:
        """Set a parameter before flight (the shell's ``--param``); raises KeyError or
        ValueError naming it, as :meth:`ParamStore.set`."""
        self.store = self.store.set(name, value)
        self._configure()

    def _on_param_set(self, msg: _Msg, t: float) -> list[_Msg]:
        if not self._for_us(msg):
            return []
        i = self._param_index(msg.param_id, -1)
        if i is None:
            return [statustext(pm.Severity.WARNING, f"Unknown parameter {msg.param_id!r}")]
        d = self.store.defs[i]
        out = []
        try:
            value = self.unpack_value(msg.param_value, d.param_type)
            self.store = self.store.set(d.name, value)
            self._configure()
        except ValueError as exc:
            # The param protocol answers a refused set with the unchanged value.
            text = str(exc) if d.name in str(exc) else f"{d.name}: {exc}"
            out.extend(self.texts(pm.Severity.WARNING, text))
        out.insert(0, self.param_value(i))
        return out

    # --- commands -----------------------------------------------------------------------------
    def _on_ftp(self, msg: _Msg, t: float) -> list[_Msg]:
        if not self._for_us(msg):
            self.counters.rx_not_for_us += 1
            return []
        reply = ftp_reply(msg.payload)
        if reply is None:
            return []
        return [_M.MAVLink_file_transfer_protocol_message(
            0, msg.get_srcSystem(), msg.get_srcComponent(), list(reply))]

    def _on_command(self, msg: _Msg, t: float) -> list[_Msg]:
        if not self._for_us(msg):
            self.counters.rx_not_for_us += 1
            return []
        self.counters.commands += 1
        if msg.get_type() == "COMMAND_LONG":
            p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6,
                 msg.param7)
        else:
            p = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y),
                 msg.z)
        out: list = []
        result, extra = self._dispatch(msg.command, p, t, out)
        ack = _M.MAVLink_command_ack_message(
            msg.command, int(result), 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
        )
        # ACK first, then what it caused (PX4 sends the new HEARTBEAT after the ACK).
        return [ack, *out, *extra]

    def _dispatch(self, cmd: int, p: tuple, t: float, out: list
                  ) -> tuple[pm.MavResult, list]:
        R = pm.MavResult
        if cmd == _M.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] not in (0.0, 1.0):
                return R.DENIED, []
            ev = pm.ArmCommand(arm=p[0] == 1.0, force=_int(p[1]) == FORCE_ARM_MAGIC)
            return self._apply(self._transition(ev, t), out), [
                self.build("HEARTBEAT")
            ]
        if cmd == _M.MAV_CMD_DO_SET_MODE:
            if not _int(p[0], 0) & _M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return R.DENIED, []  # PX4 only takes custom (PX4) modes this way
            main, sub = _int(p[1]), _int(p[2], 0)
            mode = pm.FlightMode.from_main_sub(main, sub)
            if mode is None:
                out.append(statustext(pm.Severity.WARNING, f"Unknown mode {main}/{sub}"))
                return R.DENIED, []
            res = self._apply(self._transition(pm.ModeCommand(mode), t), out)
            return res, [self.build("HEARTBEAT")]
        if cmd == _M.MAV_CMD_NAV_TAKEOFF:
            ev = pm.TakeoffCommand(self._takeoff_alt_m(p[6], out))
            return self._apply(self._transition(ev, t), out), [
                self.build("HEARTBEAT")
            ]
        if cmd in (_M.MAV_CMD_NAV_LAND, _M.MAV_CMD_NAV_RETURN_TO_LAUNCH):
            ev = pm.LandCommand() if cmd == _M.MAV_CMD_NAV_LAND else pm.ReturnCommand()
            return self._apply(self._transition(ev, t), out), [
                self.build("HEARTBEAT")
            ]
        if cmd == _M.MAV_CMD_REQUEST_MESSAGE:
            reply = self._requested(_int(p[0]), p[1])
            return (R.ACCEPTED, reply) if reply else (R.DENIED, [])
        if cmd in (_M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,):
            return R.ACCEPTED, [self.autopilot_version()]
        if cmd == _M.MAV_CMD_GET_HOME_POSITION:
            return R.ACCEPTED, [self.build("HOME_POSITION")]
        if cmd == _M.MAV_CMD_SET_MESSAGE_INTERVAL:
            name = _STREAM_BY_ID.get(_int(p[0]))
            if name is None:
                return R.DENIED, []
            try:
                self.schedule = with_interval(self.schedule, name, p[1], t)
            except ValueError:
                return R.DENIED, []
            return R.ACCEPTED, []
        self.counters.unsupported_commands += 1
        return R.UNSUPPORTED, []

    def _takeoff_alt_m(self, param7: float, out: list) -> float:
        """NAV_TAKEOFF's target height above home [m], as PX4's navigator (takeoff.cpp)
        picks it: param7 is an AMSL altitude; nan, or one below home + MIS_TAKEOFF_ALT,
        gives MIS_TAKEOFF_ALT (with the same STATUSTEXT: MAVProxy's ``takeoff 3`` sends
        3 m AMSL, which PX4 flies as the minimum take-off altitude, not a refusal)."""
        min_alt = float(self.store["MIS_TAKEOFF_ALT"])
        note = f"Using minimum takeoff altitude: {min_alt:.2f} m"
        if not math.isfinite(param7):
            out.extend(self.texts(pm.Severity.INFO, note))
            return min_alt
        alt = param7 - self.ctx.origin.alt_m
        if alt < min_alt:
            if alt < min_alt - 0.1:  # PX4 does not complain about less than 10 cm
                out.extend(self.texts(pm.Severity.CRITICAL, note))
            return min_alt
        return alt

    def _requested(self, msg_id: int, param2: float) -> list:
        if msg_id == _M.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return [self.autopilot_version()]
        if msg_id == _M.MAVLINK_MSG_ID_PARAM_VALUE:
            i = _int(param2)
            return [self.param_value(i)] if 0 <= i < len(self.store) else []
        name = _STREAM_BY_ID.get(msg_id)
        return [self.build(name)] if name else []

    def goodbye(self) -> mavlink2.MAVLink_statustext_message:
        """The last STATUSTEXT before the shell closes the link."""
        return statustext(pm.Severity.NOTICE, "sim_bridge vehicle shutting down")


_VISION_FRAMES = (_M.MAV_FRAME_LOCAL_NED, _M.MAV_FRAME_LOCAL_FRD)


def vision_sample_from_wire(msg: _Msg) -> ev.VisionSample | None:
    """The pose of an ODOMETRY (frame LOCAL_NED or LOCAL_FRD, as PX4 accepts; FRD is taken
    as aligned with NED, i.e. the mocap frame's N axis is north) or VISION_POSITION_ESTIMATE
    (NED), in local ENU; ``None`` for another frame or a non-finite position."""
    if msg.get_type() == "ODOMETRY":
        if msg.frame_id not in _VISION_FRAMES:
            return None
        cov = msg.pose_covariance
        var_ned = (cov[0], cov[6], cov[11])
        stamp, reset = int(msg.time_usec), int(getattr(msg, "reset_counter", 0))
    else:
        cov = msg.covariance
        var_ned = (cov[0], cov[6], cov[11])
        stamp, reset = int(msg.usec), int(getattr(msg, "reset_counter", 0))
    x, y, z = float(msg.x), float(msg.y), float(msg.z)
    if not all(math.isfinite(c) for c in (x, y, z)):
        return None
    var = tuple(float(c) if math.isfinite(c) and c >= 0 else math.nan for c in var_ned)
    # NED -> ENU: swap north/east, flip down.
    return ev.VisionSample((y, x, -z), (var[1], var[0], var[2]), stamp, reset)


def _int(x: float, default: int = -1) -> int:
    """A command parameter as an integer; clients send nan for "unused" (MAVSDK does)."""
    return int(x) if math.isfinite(x) and abs(x) < 2**31 else default


Px4Vehicle.handlers = {
    "HEARTBEAT": "_on_heartbeat",
    "PING": "_on_ping",
    "TIMESYNC": "_on_timesync",
    "SET_ATTITUDE_TARGET": "_on_attitude_target",
    "SET_POSITION_TARGET_LOCAL_NED": "_on_position_target",
    "PARAM_REQUEST_LIST": "_on_param_request_list",
    "PARAM_REQUEST_READ": "_on_param_request_read",
    "PARAM_SET": "_on_param_set",
    "COMMAND_LONG": "_on_command",
    "COMMAND_INT": "_on_command",
    "FILE_TRANSFER_PROTOCOL": "_on_ftp",
    "ODOMETRY": "_on_vision",
    "VISION_POSITION_ESTIMATE": "_on_vision",
}
