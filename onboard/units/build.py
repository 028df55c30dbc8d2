"""Construction of the two control units from a scenario (shared by every shell).

:func:`build_units` turns a :class:`~onboard.config.scenarios.Scenario` into the stand-on and
give-way units (planning limits, desired trajectories, event and delay settings): the
lockstep simulator (``sim_bridge.lockstep``), the bench runtime and flight
(``onboard.runtime.process``) all fly the very objects built here.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from onboard.control.vehicle import GRAVITY_MPS2
from onboard.units.baselines import IdealGiveWayUnit, PeriodicGiveWayUnit
from onboard.units.clock import ClockConfig
from onboard.units.events import EventConfig
from onboard.units.formation import FormationConfig, FormationGiveWayUnit, circle_sample
from onboard.units.giveway import GiveWayConfig, GiveWayUnit
from onboard.units.interfaces import ChannelDelay
from onboard.units.planning_unit import CircularStandOnPlanner, PlanningT, timed_trajectory
from onboard.units.prediction import CircularLimits, StandOnSample
from onboard.units.standon import StandOnConfig, StandOnUnit

if TYPE_CHECKING:  # a Scenario comes in as data: the units never read a file
    from onboard.config.scenarios import Scenario

#: Default agent ids (= MAVLink sysids and radio ids) of the stand-on and the give-way.
STANDON_ID, GIVEWAY_ID = 1, 2

#: Reactive plans of the give-way fly at up to this factor of its nominal cap (thesis
#: Assumption 1.2: ``v_G,max = 1.5 v_max``); the scenario's give-way ``v_max_mps`` is the
#: reactive cap.
REACTIVE_FACTOR = 1.5


def planning_limits(lim: Any, reactive_factor: float = 1.0, *, airspace: Any = None) -> Any:
    """``onboard.planning.limits.Limits`` from a scenario agent's limits.

    The thrust range is ``g + [a_z_min, a_z_max]``; the tilt is capped so that the
    horizontal acceleration ``c_max sin(tilt)`` stays within ``a_h_max_mps2``. ``airspace``
    (the scenario's obstacles and volume) is kept clear of by every plan.
    """
    from onboard.planning.limits import Limits
    from onboard.planning.planar import PlanarLimits

    c_min, c_max = GRAVITY_MPS2 + lim.a_z_min_mps2, GRAVITY_MPS2 + lim.a_z_max_mps2
    tilt = min(lim.tilt_max_deg, math.degrees(math.asin(min(lim.a_h_max_mps2 / c_max, 1.0))))
    planar = (PlanarLimits(lim.a_h_max_mps2, lim.omega_max_radps)
              if getattr(lim, "planar", False) else None)
    return Limits(v_max_mps=lim.v_max_mps / reactive_factor, tilt_max_deg=tilt,
                  thrust_min_mps2=c_min, thrust_max_mps2=c_max,
                  reactive_speed_factor=reactive_factor, airspace=airspace, planar=planar)


def standon_spans(scen: Scenario) -> list[tuple[float, float]]:
    """When each stand-on path (the first, then each change) is flown: from the control step
    its change applies at (the first at or after ``t_s``) to the next change's [s]."""
    starts = [math.ceil(c.t_s * scen.control_hz - 1e-9) / scen.control_hz
              for c in scen.standon.changes]
    return list(zip([-math.inf] + starts, starts + [math.inf], strict=True))


def motion_limits(lim: Any) -> Any:
    """The prediction unit's cylinder of reference accelerations allowed by ``Limits``.

    Thrust ``c in [c_min, c_max]`` tilted at most ``phi``: ``||a_xy|| <= c_max sin(phi)``,
    ``c_min cos(phi) - g <= a_z <= c_max - g``.
    """
    from onboard.units.prediction import MotionLimits

    if lim.planar is not None:
        return MotionLimits.planar(lim.v_max_mps, lim.planar.a_max_mps2)
    phi = math.radians(lim.tilt_max_deg)
    return MotionLimits(lim.v_max_mps, lim.thrust_max_mps2 * math.sin(phi),
                        lim.thrust_min_mps2 * math.cos(phi) - GRAVITY_MPS2,
                        lim.thrust_max_mps2 - GRAVITY_MPS2)


def _stated_motion(lim_s: Any) -> dict:
    """The stand-on's type and motion limits as its ``S_S`` states them."""
    from onboard.link.messages import AGENT_GROUND, AGENT_QUADROTOR

    kind = AGENT_GROUND if lim_s.planar is not None else AGENT_QUADROTOR
    return {"agent_type": kind, "motion": motion_limits(lim_s)}


def build_units(scen: Scenario, baseline: str, channel_params: Any,
                track_m: float | tuple[float, float], emit_prediction: bool = True, *,
                standon_id: int = STANDON_ID, giveway_id: int = GIVEWAY_ID) -> dict:
    """The two control units of a scenario: ``{"stand_on": ..., "give_way": ...}``.

    Parameters
    ----------
    scen : Scenario
        Relay or formation scenario.
    baseline : {"event", "periodic", "ideal"}
        The give-way's communication policy (relay only; the formation is event-based).
    channel_params : onboard.units.channel_params.ChannelParams
        Channel model of the delay estimator D.
    track_m : float or (float, float)
        Declared tracking-error bounds ``(e_S, e_G)`` [m] of the stand-on's and the
        give-way's vehicles (``onboard.config.vehicles.declared_tracking_bounds_m``); one
        number for both.
    emit_prediction : bool
        Give-way emits ``P_S(t)`` every step (for ``/prediction``).
    standon_id, giveway_id : int
        Agent (sender) ids of the stand-on and the give-way.
    """
    if baseline not in ("event", "periodic", "ideal"):
        raise ValueError(f"baseline must be 'event', 'periodic' or 'ideal', got {baseline!r}")
    e_s, e_g = (track_m, track_m) if isinstance(track_m, int | float) else track_m
    if scen.kind == "formation":
        return _formation_units(scen, e_s, standon_id, giveway_id, channel_params)
    lim_s = planning_limits(scen.standon.limits, airspace=scen.airspace)
    lim_g = planning_limits(scen.giveway.limits, REACTIVE_FACTOR, airspace=scen.airspace)
    spans = standon_spans(scen)
    w_s = timed_trajectory(scen.standon.path.times_s, scen.standon.path.points_m, lim_s,
                           spans[0])
    changes = tuple((c.t_s, timed_trajectory(c.path.times_s, c.path.points_m, lim_s, span))
                    for c, span in zip(scen.standon.changes, spans[1:], strict=True))
    w_g = timed_trajectory(scen.giveway.path.times_s, scen.giveway.path.points_m, lim_g)
    # The stand-on answers at its next control step and we read the answer at ours.
    latency = 2.0 / scen.control_hz + 0.002
    ev = EventConfig(s_min_m=scen.separation.s_min_m, s_max_m=scen.separation.s_max_m,
                     own_error_m=e_g, v_own_max_mps=lim_g.speed_cap_mps(True),
                     latency_s=latency)
    # Pushes keep the give-way's T_min at the stand-on too (the give-way enforces it again).
    standon = StandOnUnit(StandOnConfig(standon_id, giveway_id, w_s, changes, PlanningT(lim_s),
                                        push_min_interval_s=ev.t_min_s,
                                        tracking_bound_m=e_s, **_stated_motion(lim_s),
                                        **_standon_delay(scen, channel_params)))
    # What the give-way was briefed (the stand-on's own plan, unless the scenario says
    # the briefing differs: the pre-flight check must then refuse the mission).
    brief = scen.preflight.briefed_standon_start_m
    p0 = np.asarray(w_s.eval(w_s.t0) if brief is None else brief, dtype=float)
    v0 = np.asarray(w_s.eval(w_s.t0, 1), dtype=float)
    cfg = GiveWayConfig(giveway_id, standon_id, w_g, motion_limits(lim_s), e_s, ev,
                        PlanningT(lim_g), _channel_delay(channel_params),
                        StandOnSample(p0, v0, w_s.t0, w_s.t0, e_s, 0.0),
                        emit_prediction=emit_prediction,
                        clock=ClockConfig() if scen.preflight.clock_sync else None,
                        schedule_entries=(scen.messages.schedule_entries
                                          if scen.messages.flow == "schedule" else 0))
    gw_cls = {"event": GiveWayUnit, "periodic": PeriodicGiveWayUnit,
              "ideal": IdealGiveWayUnit}[baseline]
    return {"stand_on": standon, "give_way": gw_cls(cfg)}


def _circle(circ: Any, form: Any, t_end: float) -> Any:
    """Constant-rate circle as a CylindricalTrajectory (one straight (phi, z) segment)."""
    from onboard.trajectories.cylindrical import CylindricalTrajectory
    from onboard.trajectories.segments import segment_from_derivatives
    from onboard.trajectories.trajectory import Trajectory

    w = form.direction * circ.speed_mps / form.radius_m
    phi0 = math.radians(circ.phase0_deg)
    rows0 = np.zeros((5, 2))
    rows0[0], rows0[1] = (phi0, circ.z_m), (w, 0.0)
    rows1 = rows0.copy()
    rows1[0, 0] = phi0 + w * t_end
    seg = segment_from_derivatives(rows0, rows1, 0.0, t_end)
    return CylindricalTrajectory(Trajectory([seg]), form.radius_m, form.center_m)


def _omega_range(lim: Any, form: Any) -> tuple[float, float]:
    lo, hi = sorted((form.direction * lim.v_min_mps / form.radius_m,
                     form.direction * lim.v_max_mps / form.radius_m))
    return lo, hi


def _formation_units(scen: Scenario, track_m: float, standon_id: int, giveway_id: int,
                     channel_params: Any) -> dict:
    """Stand-on and give-way on the formation circle (Fig. 1.4)."""
    form = scen.formation
    t_end = scen.duration_s + 600.0
    lim_s, lim_g = planning_limits(scen.standon.limits), planning_limits(scen.giveway.limits)
    w_s, w_g = _circle(scen.standon.circle, form, t_end), _circle(scen.giveway.circle, form,
                                                                   t_end)
    changes = tuple((c.t_s, ("z", c.z_m) if c.z_m is not None else ("speed", c.speed_mps))
                    for c in scen.standon.changes)
    standon = StandOnUnit(StandOnConfig(standon_id, giveway_id, w_s, changes,
                                        CircularStandOnPlanner(lim_s,
                                                               *_omega_range(scen.standon.limits,
                                                                             form)),
                                        **_standon_delay(scen, channel_params)))
    sl = scen.standon.limits
    circ_lim = CircularLimits(form.radius_m, sl.v_min_mps, sl.v_max_mps, sl.a_h_max_mps2,
                              sl.v_max_mps, max(-sl.a_z_min_mps2, sl.a_z_max_mps2),
                              form.z_l_m, form.z_h_m, form.direction)
    cfg = FormationConfig(giveway_id, standon_id, w_g, circ_lim, form.gamma_deg, lim_g,
                          *_omega_range(scen.giveway.limits, form), standon_error_m=track_m,
                          latency_s=2.0 / scen.control_hz + 0.002,
                          delay=_channel_delay(channel_params))
    s0 = circle_sample(cfg, w_s.eval(0.0), w_s.eval(0.0, 1), 0.0, 0.0)
    return {"stand_on": standon, "give_way": FormationGiveWayUnit(cfg, s0)}


def preflight_config(scen: Scenario, giveway_id: int = GIVEWAY_ID) -> Any:
    """The give-way's pre-flight check of a relay scenario (``None`` for a formation,
    whose give-way unit has no briefed start sample to confirm, or when the scenario says
    ``preflight.required = false``)."""
    from onboard.units.preflight import PreflightConfig

    if scen.kind == "formation" or not scen.preflight.required:
        return None
    pf = scen.preflight
    w_s0 = scen.standon.path.points_m[0]
    brief = pf.briefed_standon_start_m if pf.briefed_standon_start_m is not None else w_s0
    bound = pf.clock_bound_max_s if pf.clock_sync else math.inf
    return PreflightConfig(giveway_id, np.asarray(brief, dtype=float), bound,
                           pf.start_tolerance_m)


def _standon_delay(scen: Scenario, channel_params: Any) -> dict:
    """The stand-on's own estimator D (the article's flow: it resends an unacknowledged
    ``S_S`` at ``2 tau_max``), made for the distance the give-way keeps within."""
    return {"delay": _channel_delay(channel_params),
            "delay_distance_m": scen.separation.s_max_m}


def _channel_delay(channel_params: Any) -> ChannelDelay:
    """Estimator D of the give-way; its bound covers the largest S_S, which a radio with a
    small MTU (SiK's 252 B) carries in several packets."""
    from onboard.link.fragments import fragments_needed
    from onboard.units.delay import EstimatorConfig
    from onboard.units.standon import largest_standon_data_bytes

    n = fragments_needed(largest_standon_data_bytes(), channel_params.mtu_bytes)
    return ChannelDelay(channel_params, EstimatorConfig(message_fragments=n) if n > 1 else None)
