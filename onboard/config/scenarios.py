"""Scenario files: TOML -> validated, frozen :class:`Scenario` (schema: ``docs/scenarios.md``).

Onboard so that the onboard process can load its scenario without importing ``offboard``; the
ground side (``offboard``, ``sim_bridge.lockstep``) imports it from here too.

A scenario fixes everything a run needs except the seed's randomness: the two agents'
desired trajectories (waypoints with times, or circles for the formation), the stand-on's
trajectory changes during the flight, the vehicle, the channel and its overrides, wind,
the separation band (``s_min``, ``s_max``) or the formation tolerances (``gamma``, ``z_l``,
``z_h``), durations and rates, and a ``[campaign]`` table of parameter ranges that Monte
Carlo campaigns sample.

Every field is checked on load; an error names the dotted field and its allowed range
(:class:`ScenarioError`). Overrides (:func:`apply_overrides`) go through the same checks, so
a campaign can never build a scenario a file could not.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from onboard.config.vehicles import DEFAULT_VEHICLE
from onboard.planning.airspace import Airspace

#: Directory that scenario names resolve to (``<repo>/scenarios/NAME.toml``).
SCENARIO_DIR = Path(__file__).resolve().parents[2] / "scenarios"

KINDS = ("relay", "formation")


class ScenarioError(ValueError):
    """A scenario field is missing, of the wrong type or out of range.

    Attributes
    ----------
    field : str
        Dotted path of the offending field, e.g. ``"separation.s_min_m"``.
    """

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message

    def __reduce__(self):
        # Picklable, so a worker process's refusal reaches the campaign as this error (the
        # default reduce calls __init__ with the formatted text alone and fails).
        return (type(self), (self.field, self.message))


# ------------------------------------------------------------------------ field readers


def _get(d: Mapping, key: str, path: str, default: Any = ...) -> Any:
    if key in d:
        return d[key]
    if default is ...:
        raise ScenarioError(f"{path}.{key}" if path else key, "required field is missing")
    return default


def _num(d: Mapping, key: str, path: str, lo: float, hi: float, default: Any = ...,
         *, lo_open: bool = False, integer: bool = False) -> float:
    field = f"{path}.{key}" if path else key
    v = _get(d, key, path, default)
    rng = f"{'(' if lo_open else '['}{lo}, {hi}]"
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise ScenarioError(field, f"must be a number in {rng}, got {v!r}")
    if integer and int(v) != v:
        raise ScenarioError(field, f"must be an integer in {rng}, got {v!r}")
    v = float(v)
    if not math.isfinite(v) or v < lo or v > hi or (lo_open and v == lo):
        raise ScenarioError(field, f"must be in {rng}, got {v!r}")
    return int(v) if integer else v


def _str(d: Mapping, key: str, path: str, default: Any = ..., choices=None) -> str:
    field = f"{path}.{key}" if path else key
    v = _get(d, key, path, default)
    if not isinstance(v, str) or not v:
        raise ScenarioError(field, f"must be a non-empty string, got {v!r}")
    if choices is not None and v not in choices:
        raise ScenarioError(field, f"must be one of {list(choices)}, got {v!r}")
    return v


def _vec(d: Mapping, key: str, path: str, n: int, lo: float, hi: float,
         default: Any = ...) -> np.ndarray:
    field = f"{path}.{key}" if path else key
    v = _get(d, key, path, default)
    try:
        a = np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        raise ScenarioError(field, f"must be a list of {n} numbers, got {v!r}") from None
    if a.shape != (n,) or not np.all(np.isfinite(a)):
        raise ScenarioError(field, f"must be a list of {n} finite numbers, got {v!r}")
    if np.any(a < lo) or np.any(a > hi):
        raise ScenarioError(field, f"entries must be in [{lo}, {hi}], got {v!r}")
    a.setflags(write=False)
    return a


def _table(d: Mapping, key: str, path: str, default: Any = ...) -> Mapping:
    field = f"{path}.{key}" if path else key
    v = _get(d, key, path, default)
    if not isinstance(v, Mapping):
        raise ScenarioError(field, f"must be a table, got {type(v).__name__}")
    return v


def _no_extra(d: Mapping, path: str, allowed: set[str]) -> None:
    extra = sorted(set(d) - allowed)
    if extra:
        where = path or "top level"
        raise ScenarioError(f"{path}.{extra[0]}" if path else extra[0],
                            f"unknown field in {where}; allowed: {sorted(allowed)}")


# Workspace limits: a box large enough for the thesis' outdoor relay and the MULAN test bed.
POS_LIMIT_M = 10_000.0
Z_RANGE_M = (0.0, 500.0)
DURATION_MAX_S = 3600.0


# ----------------------------------------------------------------------------- the types


@dataclasses.dataclass(frozen=True, slots=True)
class WaypointPath:
    """Desired trajectory as timed waypoints ``(t_s, p_m)``; the planner joins them smoothly.

    Attributes
    ----------
    times_s : ndarray, shape (n,)
        Strictly increasing times [s] from the run start (first entry ``>= 0``).
    points_m : ndarray, shape (n, 3)
        Positions [m, ENU].
    """

    times_s: np.ndarray
    points_m: np.ndarray


@dataclasses.dataclass(frozen=True, slots=True)
class CirclePath:
    """Desired circular movement (formation, Assumption 1.3).

    Attributes
    ----------
    phase0_deg : float
        Phase at ``t = 0`` [deg], measured counter-clockwise from east about the centre.
    speed_mps : float
        Path speed [m/s] (> 0; direction from :attr:`Formation.direction`).
    z_m : float
        Height [m]; must be ``z_l`` or ``z_h``.
    """

    phase0_deg: float
    speed_mps: float
    z_m: float


@dataclasses.dataclass(frozen=True, slots=True)
class TrajectoryChange:
    """A change of the stand-on's desired trajectory at ``t_s`` (a swerve, speed or height).

    Exactly one kind applies: ``path`` (relay: new waypoints from ``t_s`` on) or
    ``speed_mps`` / ``z_m`` (formation: new path speed and/or new height).
    """

    t_s: float
    path: WaypointPath | None = None
    speed_mps: float | None = None
    z_m: float | None = None


@dataclasses.dataclass(frozen=True, slots=True)
class AgentLimits:
    """Planning and prediction bounds of one agent (thesis (1.8)-(1.11)).

    Attributes
    ----------
    v_max_mps : float
        Nominal speed cap [m/s] (the give-way's reactive plans may reach 1.5x the
        stand-on's cap, Assumption 1.2).
    a_h_max_mps2 : float
        Horizontal acceleration bound of planned trajectories [m/s^2].
    a_z_min_mps2, a_z_max_mps2 : float
        Vertical acceleration range of planned trajectories [m/s^2, up positive].
    tilt_max_deg : float
        Tilt limit ``phi_max`` [deg] (1.8).
    v_min_mps : float
        Circular movement only: minimum path speed [m/s] (1.11).
    planar : bool
        A ground robot (a ``diff_drive`` vehicle): it moves on its ground plane only; its
        vertical fields are those of :data:`PLANAR_AZ_MPS2`, the tilt stands for its
        horizontal acceleration bound (docs/scenarios.md).
    omega_max_radps : float
        Ground robots: turn-rate bound of planned trajectories [rad/s] (inf for aircraft).
    """

    v_max_mps: float
    a_h_max_mps2: float
    a_z_min_mps2: float
    a_z_max_mps2: float
    tilt_max_deg: float
    v_min_mps: float
    planar: bool = False
    omega_max_radps: float = math.inf


#: Vertical acceleration range [m/s^2] a ground robot's limits carry: the planning limits
#: need a thrust range around g, and the planar check (``onboard.planning.limits``) keeps
#: every plan on the ground plane anyway.
PLANAR_AZ_MPS2 = 0.5


@dataclasses.dataclass(frozen=True, slots=True)
class AgentSpec:
    """One agent: its desired trajectory, changes (stand-on only), vehicle and limits."""

    role: str
    vehicle: str
    limits: AgentLimits
    path: WaypointPath | None
    circle: CirclePath | None
    changes: tuple[TrajectoryChange, ...]


@dataclasses.dataclass(frozen=True, slots=True)
class Separation:
    """Separation band ``s_min <= s(t) <= s_max`` [m], (1.1)-(1.2)."""

    s_min_m: float
    s_max_m: float


@dataclasses.dataclass(frozen=True, slots=True)
class Formation:
    """Circular formation (1.3)-(1.7): opposite within ``gamma``, heights ``z_l``/``z_h``."""

    gamma_deg: float
    z_l_m: float
    z_h_m: float
    radius_m: float
    center_m: np.ndarray
    direction: int


@dataclasses.dataclass(frozen=True, slots=True)
class Outage:
    """A forced loss window ``[t0_s, t1_s)`` with loss probability ``loss`` (a link blackout)."""

    t0_s: float
    t1_s: float
    loss: float


@dataclasses.dataclass(frozen=True, slots=True)
class ChannelSpec:
    """The inter-agent channel.

    Attributes
    ----------
    file : str
        Channel parameter file name (resolved by ``onboard.config.channels.load_channel``).
    overrides : Mapping[str, float]
        Channel-parameter overrides by field name.
    loss : float
        Extra mean loss probability in [0, 0.95] on top of the model (0 = model only).
    burst_len_mean : float
        Mean length [packets] of the extra loss bursts (1 = independent losses).
    extra_delay_s : float
        Fixed delay added to every delivery [s].
    outages : tuple of Outage
        Forced loss windows.
    """

    file: str
    overrides: Mapping[str, float]
    loss: float
    burst_len_mean: float
    extra_delay_s: float
    outages: tuple[Outage, ...]


@dataclasses.dataclass(frozen=True, slots=True)
class WindSpec:
    """Wind disturbance: mean [m/s, ENU] and gust standard deviation [m/s]."""

    mean_mps: np.ndarray
    gust_std_mps: float


@dataclasses.dataclass(frozen=True, slots=True)
class SensorSpec:
    """Position/velocity measurement noise (standard deviations) fed to the filter."""

    position_std_m: float
    velocity_std_mps: float


@dataclasses.dataclass(frozen=True, slots=True)
class PreflightSpec:
    """``[preflight]``: the start confirmation and clock gate (docs/scenarios.md).

    ``clock_bound_max_s`` [s]: the mission does not start while the stand-on's clock
    offset is known worse than this; ``start_tolerance_m`` [m]: largest disagreement of the
    stand-on's answer with the briefed start; ``briefed_standon_start_m``: what the
    give-way was told (``None``: the stand-on's first waypoint); ``clock_sync``: false
    assumes one common clock (no estimate, no gate: to show what the mechanism buys);
    ``required`` false: no check at all (a give-way flown alone, with no stand-on to ask)."""

    clock_bound_max_s: float = 1.0
    start_tolerance_m: float = 1.0
    briefed_standon_start_m: np.ndarray | None = None
    clock_sync: bool = True
    required: bool = True


#: The message flows of ``[messages] flow`` (docs/messages.md compares them).
MESSAGE_FLOWS = ("schedule", "request")


@dataclasses.dataclass(frozen=True, slots=True)
class MessagesSpec:
    """``[messages]``: how the give-way asks for data (docs/scenarios.md).

    ``flow = "schedule"``: the article's flow, each request carries the next
    ``schedule_entries`` communication times and the stand-on sends ``S_S`` at them unasked;
    ``"request"``: the thesis' flow, one request per ``S_S``."""

    flow: str = "schedule"
    schedule_entries: int = 4


@dataclasses.dataclass(frozen=True, slots=True)
class Scenario:
    """A validated scenario. ``raw`` is the normalised source table used by overrides.

    Attributes
    ----------
    name, kind, description : str
        ``kind`` is ``"relay"`` (general movement) or ``"formation"`` (circular movement).
    seed : int
        Default seed of a run.
    duration_s, physics_hz, control_hz : float, int, int
        Run length [s]; physics and control rates [Hz] (``physics_hz`` a multiple of
        ``control_hz``).
    separation : Separation
        ``s_min``/``s_max`` [m]; for a formation derived from ``gamma`` (chord distances).
    formation : Formation or None
    standon, giveway : AgentSpec
    channel : ChannelSpec
    wind : WindSpec
    sensors : SensorSpec
    tracking_error_m : float or None
        Assumed bound of the trajectory tracking error of both agents [m]; ``None`` uses
        each vehicle's declared ``tracking_bound_m``.
    campaign : Mapping[str, tuple[float, float]]
        Parameter ranges ``{"dotted.path": (lo, hi)}``.
    preflight : PreflightSpec
    messages : MessagesSpec
    airspace : Airspace
        ``[[obstacles]]`` and ``[flight_volume]`` (:mod:`onboard.config.airspace`): every
        plan keeps its clearance from them. ``None`` only in a Scenario built by hand.
    """

    name: str
    kind: str
    description: str
    seed: int
    duration_s: float
    physics_hz: int
    control_hz: int
    separation: Separation
    formation: Formation | None
    standon: AgentSpec
    giveway: AgentSpec
    channel: ChannelSpec
    wind: WindSpec
    sensors: SensorSpec
    tracking_error_m: float | None
    campaign: Mapping[str, tuple[float, float]]
    raw: Mapping[str, Any]
    preflight: PreflightSpec = PreflightSpec()
    airspace: Airspace | None = None
    messages: MessagesSpec = MessagesSpec()


# ------------------------------------------------------------------------------- parsing


def _waypoints(v: Any, field: str, t_min: float, t_max: float) -> WaypointPath:
    try:
        a = np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        raise ScenarioError(field, "must be a list of [t_s, x_m, y_m, z_m] rows") from None
    if a.ndim != 2 or a.shape[1] != 4 or a.shape[0] < 2 or not np.all(np.isfinite(a)):
        raise ScenarioError(field, f"must be >= 2 rows of [t_s, x_m, y_m, z_m], got {v!r}")
    t = a[:, 0]
    if np.any(np.diff(t) <= 0.0):
        raise ScenarioError(field, "times (first column) must be strictly increasing")
    if t[0] < t_min or t[-1] > t_max:
        raise ScenarioError(field, f"times must lie in [{t_min}, {t_max}], got "
                                   f"[{t[0]}, {t[-1]}]")
    if np.any(np.abs(a[:, 1:3]) > POS_LIMIT_M):
        raise ScenarioError(field, f"x_m, y_m must be in [-{POS_LIMIT_M}, {POS_LIMIT_M}]")
    if np.any(a[:, 3] < Z_RANGE_M[0]) or np.any(a[:, 3] > Z_RANGE_M[1]):
        raise ScenarioError(field, f"z_m must be in {list(Z_RANGE_M)}")
    times, pts = t.copy(), a[:, 1:].copy()
    times.setflags(write=False)
    pts.setflags(write=False)
    return WaypointPath(times, pts)


def _limits(d: Mapping, path: str) -> AgentLimits:
    _no_extra(d, path, {"v_max_mps", "a_h_max_mps2", "a_z_min_mps2", "a_z_max_mps2",
                        "tilt_max_deg", "v_min_mps"})
    v_max = _num(d, "v_max_mps", path, 0.0, 30.0, lo_open=True)
    lim = AgentLimits(
        v_max_mps=v_max,
        a_h_max_mps2=_num(d, "a_h_max_mps2", path, 0.0, 30.0, lo_open=True),
        a_z_min_mps2=_num(d, "a_z_min_mps2", path, -9.80665, 0.0),
        a_z_max_mps2=_num(d, "a_z_max_mps2", path, 0.0, 30.0, lo_open=True),
        tilt_max_deg=_num(d, "tilt_max_deg", path, 0.0, 60.0, lo_open=True),
        v_min_mps=_num(d, "v_min_mps", path, 0.0, v_max, 0.0),
    )
    return lim


def _robot_limits(d: Mapping, path: str, vehicle: str) -> AgentLimits:
    """A ground robot's limits: speed, acceleration and turn rate, within its wheels'."""
    from onboard.config.vehicles import load_vehicle

    _no_extra(d, path, {"v_max_mps", "a_h_max_mps2", "omega_max_radps", "v_min_mps"})
    v_wheel, w_wheel = load_vehicle(vehicle).body_limits()
    v_max = _num(d, "v_max_mps", path, 0.0, v_wheel, lo_open=True)
    a_h = _num(d, "a_h_max_mps2", path, 0.0, 5.0, lo_open=True)
    return AgentLimits(
        v_max_mps=v_max, a_h_max_mps2=a_h, a_z_min_mps2=-PLANAR_AZ_MPS2,
        a_z_max_mps2=PLANAR_AZ_MPS2,
        tilt_max_deg=math.degrees(math.asin(a_h / (9.80665 + PLANAR_AZ_MPS2))),
        v_min_mps=_num(d, "v_min_mps", path, 0.0, v_max, 0.0), planar=True,
        omega_max_radps=_num(d, "omega_max_radps", path, 0.0, w_wheel, lo_open=True))


def _vehicle_planar(vehicle: str, field: str) -> bool:
    from onboard.config.vehicles import is_planar

    try:
        return is_planar(vehicle)
    except (FileNotFoundError, ValueError) as exc:
        raise ScenarioError(field, str(exc)) from exc


def _circle(d: Mapping, path: str, form: Formation) -> CirclePath:
    _no_extra(d, path, {"phase0_deg", "speed_mps", "z_m"})
    z = _num(d, "z_m", path, *Z_RANGE_M)
    if z not in (form.z_l_m, form.z_h_m):
        raise ScenarioError(f"{path}.z_m", f"must equal formation.z_l_m={form.z_l_m} or "
                                           f"formation.z_h_m={form.z_h_m}, got {z}")
    return CirclePath(_num(d, "phase0_deg", path, -360.0, 360.0),
                      _num(d, "speed_mps", path, 0.0, 30.0, lo_open=True), z)


def _agent(d: Mapping, role: str, kind: str, duration: float, form: Formation | None
           ) -> AgentSpec:
    path = role
    allowed = {"vehicle", "limits", "waypoints", "circle"}
    if role == "standon":
        allowed.add("changes")
    _no_extra(d, path, allowed)
    vehicle = _str(d, "vehicle", path, DEFAULT_VEHICLE)
    planar = _vehicle_planar(vehicle, f"{path}.vehicle")
    lim_table = _table(d, "limits", path)
    limits = (_robot_limits(lim_table, f"{path}.limits", vehicle) if planar
              else _limits(lim_table, f"{path}.limits"))
    wp, circ = None, None
    if kind == "relay":
        wp = _waypoints(_get(d, "waypoints", path), f"{path}.waypoints", 0.0, DURATION_MAX_S)
        if planar:
            _on_one_plane(wp, f"{path}.waypoints")
    else:
        assert form is not None
        circ = _circle(_table(d, "circle", path), f"{path}.circle", form)
        if not (limits.v_min_mps <= circ.speed_mps <= limits.v_max_mps):
            raise ScenarioError(f"{path}.circle.speed_mps",
                                f"must be in [{path}.limits.v_min_mps, v_max_mps] = "
                                f"[{limits.v_min_mps}, {limits.v_max_mps}], got "
                                f"{circ.speed_mps}")
    changes = []
    raw_changes = d.get("changes", [])
    if not isinstance(raw_changes, list):
        raise ScenarioError(f"{path}.changes", "must be an array of tables [[standon.changes]]")
    t_prev = 0.0
    for i, c in enumerate(raw_changes):
        cp = f"{path}.changes.{i}"
        if not isinstance(c, Mapping):
            raise ScenarioError(cp, "must be a table")
        t_c = _num(c, "t_s", cp, t_prev, DURATION_MAX_S, lo_open=i > 0)
        t_prev = t_c
        if kind == "relay":
            _no_extra(c, cp, {"t_s", "waypoints"})
            wpc = _waypoints(_get(c, "waypoints", cp), f"{cp}.waypoints", 0.0, DURATION_MAX_S)
            if planar:
                _on_one_plane(wpc, f"{cp}.waypoints", float(wp.points_m[0, 2]))
            # Waypoints up to t_s are ignored (the stand-on joins the new path from its
            # state at t_s), but one must lie ahead or there is nothing to join.
            if wpc.times_s[-1] <= t_c:
                raise ScenarioError(f"{cp}.waypoints", f"last time must be > t_s={t_c}, got "
                                                       f"{wpc.times_s[-1]}")
            changes.append(TrajectoryChange(t_c, path=wpc))
        else:
            _no_extra(c, cp, {"t_s", "speed_mps", "z_m"})
            if "speed_mps" not in c and "z_m" not in c:
                raise ScenarioError(cp, "needs speed_mps and/or z_m")
            sp = (_num(c, "speed_mps", cp, limits.v_min_mps, limits.v_max_mps)
                  if "speed_mps" in c else None)
            z = _num(c, "z_m", cp, *Z_RANGE_M) if "z_m" in c else None
            if z is not None and z not in (form.z_l_m, form.z_h_m):
                raise ScenarioError(f"{cp}.z_m", f"must equal z_l_m={form.z_l_m} or "
                                                 f"z_h_m={form.z_h_m}, got {z}")
            changes.append(TrajectoryChange(t_c, speed_mps=sp, z_m=z))
    return AgentSpec(role, vehicle, limits, wp, circ, tuple(changes))


def _on_one_plane(wp: WaypointPath, field: str, z_m: float | None = None) -> None:
    """A ground robot's waypoints share one z (its ground plane)."""
    z = wp.points_m[:, 2]
    z0 = float(z[0]) if z_m is None else z_m
    if np.any(z != z0):
        raise ScenarioError(field, f"a ground robot's waypoints must all have z_m = {z0} "
                                   f"(its ground plane), got {sorted(set(z.tolist()))}")


def _formation(d: Mapping) -> Formation:
    p = "formation"
    _no_extra(d, p, {"gamma_deg", "z_l_m", "z_h_m", "radius_m", "center_m", "direction"})
    z_l = _num(d, "z_l_m", p, *Z_RANGE_M)
    # z_h = z_l: one height, for ground robots only (checked once the agents are read).
    z_h = z_l if d.get("z_h_m") == z_l else _num(d, "z_h_m", p, z_l, Z_RANGE_M[1],
                                                  lo_open=True)
    direction = _num(d, "direction", p, -1, 1, 1, integer=True)
    if direction == 0:
        raise ScenarioError(f"{p}.direction", "must be +1 or -1, got 0")
    return Formation(
        gamma_deg=_num(d, "gamma_deg", p, 0.0, 90.0, lo_open=True),
        z_l_m=z_l, z_h_m=z_h,
        radius_m=_num(d, "radius_m", p, 0.0, 1000.0, lo_open=True),
        center_m=_vec(d, "center_m", p, 2, -POS_LIMIT_M, POS_LIMIT_M, [0.0, 0.0]),
        direction=int(direction),
    )


def formation_separation(form: Formation, tracking_m: tuple[float, float] = (0.0, 0.0)
                         ) -> Separation:
    """Distance band the formation's aims (1.3) and (1.7) imply for the flown positions.

    Two points on a circle of radius ``r`` with phase difference ``Phi`` and height
    difference ``z`` are ``sqrt((2 r sin(Phi/2))^2 + z^2)`` apart; ``Phi in
    [180 - gamma, 180 + gamma]`` is ``sin(Phi/2) >= cos(gamma/2)``, i.e. a *minimum*
    distance, with ``z = 0`` the conservative case (during height changes). The agents
    fly within their tracking bounds ``tracking_m = (e_S, e_G)`` [m] of references on the
    circle, so the band is wider by ``e_S + e_G`` on both sides: the distance the method
    guarantees (on the circle alone, two robots at one height 0.6 m out with 0.05-m bounds
    were "below s_min" with the phase 7 degrees from its limit).
    """
    r, e = form.radius_m, float(tracking_m[0]) + float(tracking_m[1])
    s_min = 2.0 * r * math.cos(math.radians(form.gamma_deg) / 2.0) - e
    s_max = math.hypot(2.0 * r, form.z_h_m - form.z_l_m) + e
    return Separation(s_min, s_max)


def _channel(d: Mapping, duration: float) -> ChannelSpec:
    p = "channel"
    _no_extra(d, p, {"file", "overrides", "loss", "burst_len_mean", "extra_delay_s",
                     "outages"})
    over = dict(_table(d, "overrides", p, {}))
    for k, v in over.items():
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise ScenarioError(f"{p}.overrides.{k}", f"must be a finite number, got {v!r}")
    outages = []
    raw = d.get("outages", [])
    if not isinstance(raw, list):
        raise ScenarioError(f"{p}.outages", "must be an array of tables [[channel.outages]]")
    for i, o in enumerate(raw):
        op = f"{p}.outages.{i}"
        if not isinstance(o, Mapping):
            raise ScenarioError(op, "must be a table")
        _no_extra(o, op, {"t0_s", "t1_s", "loss"})
        t0 = _num(o, "t0_s", op, 0.0, DURATION_MAX_S)
        outages.append(Outage(t0, _num(o, "t1_s", op, t0, DURATION_MAX_S, lo_open=True),
                              _num(o, "loss", op, 0.0, 1.0, 1.0)))
    return ChannelSpec(
        file=_str(d, "file", p, "default"),
        overrides={k: float(v) for k, v in over.items()},
        loss=_num(d, "loss", p, 0.0, 0.95, 0.0),
        burst_len_mean=_num(d, "burst_len_mean", p, 1.0, 1000.0, 1.0),
        extra_delay_s=_num(d, "extra_delay_s", p, 0.0, 2.0, 0.0),
        outages=tuple(outages),
    )


TOP_LEVEL = {"name", "kind", "description", "seed", "duration_s", "physics_hz", "control_hz",
             "separation", "formation", "standon", "giveway", "channel", "wind", "sensors",
             "tracking_error_m", "campaign", "preflight", "messages",
             "obstacles", "flight_volume"}


def scenario_from_dict(raw: Mapping[str, Any], *, check_campaign: bool = True) -> Scenario:
    """Validate a scenario table (as read from TOML) and build the :class:`Scenario`.

    ``check_campaign=False`` takes the ``[campaign]`` ranges as given (their own checks,
    every end applied and validated, cost one validation per end).

    Raises
    ------
    ScenarioError
        Naming the first bad field and its allowed range.
    """
    d = copy.deepcopy(dict(raw))
    _no_extra(d, "", TOP_LEVEL)
    name = _str(d, "name", "")
    kind = _str(d, "kind", "", choices=KINDS)
    duration = _num(d, "duration_s", "", 0.0, DURATION_MAX_S, lo_open=True)
    physics_hz = _num(d, "physics_hz", "", 100, 10_000, 1000, integer=True)
    control_hz = _num(d, "control_hz", "", 10, physics_hz, 250, integer=True)
    if physics_hz % control_hz:
        raise ScenarioError("control_hz", f"must divide physics_hz={physics_hz}, got "
                                          f"{control_hz}")
    form = None
    if kind == "formation":
        form = _formation(_table(d, "formation", ""))
        sep = formation_separation(form)
        if "separation" in d:
            raise ScenarioError("separation", "not allowed for kind='formation' (the band "
                                              "follows from formation.gamma_deg)")
    else:
        if "formation" in d:
            raise ScenarioError("formation", "only allowed for kind='formation'")
        sd = _table(d, "separation", "")
        _no_extra(sd, "separation", {"s_min_m", "s_max_m"})
        s_min = _num(sd, "s_min_m", "separation", 0.0, 1000.0, lo_open=True)
        sep = Separation(s_min, _num(sd, "s_max_m", "separation", s_min, 10_000.0,
                                     lo_open=True))
    standon = _agent(_table(d, "standon", ""), "standon", kind, duration, form)
    giveway = _agent(_table(d, "giveway", ""), "giveway", kind, duration, form)
    if form is not None and form.z_h_m == form.z_l_m and not (
            standon.limits.planar and giveway.limits.planar):
        raise ScenarioError("formation.z_h_m", f"must be > z_l_m={form.z_l_m} (one height "
                                               f"is for two ground robots only)")
    # Assumption 1.2: v_S,max < v_G,max (reactive plans at 1.5 v_max): a give-way that
    # cannot outrun the stand-on has no escape the method can rely on.
    if giveway.limits.v_max_mps <= standon.limits.v_max_mps:
        raise ScenarioError("giveway.limits.v_max_mps",
                            f"must be > standon.limits.v_max_mps="
                            f"{standon.limits.v_max_mps} (thesis Assumption 1.2: the give-way "
                            f"is faster), got {giveway.limits.v_max_mps}")
    wd = _table(d, "wind", "", {})
    _no_extra(wd, "wind", {"mean_mps", "gust_std_mps"})
    sn = _table(d, "sensors", "", {})
    _no_extra(sn, "sensors", {"position_std_m", "velocity_std_mps"})
    track = d.get("tracking_error_m")
    track = None if track is None else _num(d, "tracking_error_m", "", 0.0, 10.0)
    scen = Scenario(
        name=name, kind=kind, description=_str(d, "description", "", name),
        seed=_num(d, "seed", "", 0, 2**63 - 1, 0, integer=True),
        duration_s=duration, physics_hz=physics_hz, control_hz=control_hz,
        separation=sep, formation=form, standon=standon, giveway=giveway,
        channel=_channel(_table(d, "channel", "", {}), duration),
        wind=WindSpec(_vec(wd, "mean_mps", "wind", 3, -20.0, 20.0, [0.0, 0.0, 0.0]),
                      _num(wd, "gust_std_mps", "wind", 0.0, 10.0, 0.0)),
        sensors=SensorSpec(_num(sn, "position_std_m", "sensors", 0.0, 1.0, 0.0),
                           _num(sn, "velocity_std_mps", "sensors", 0.0, 1.0, 0.0)),
        tracking_error_m=track,
        campaign={},
        raw=d,
        preflight=_preflight(_table(d, "preflight", "", {})),
        messages=_messages(_table(d, "messages", "", {})),
    )
    if form is not None:
        from onboard.config.vehicles import declared_tracking_bounds_m

        scen = dataclasses.replace(scen, separation=formation_separation(
            form, declared_tracking_bounds_m(scen)))
    scen = dataclasses.replace(scen, airspace=_airspace(d, scen))
    _check_start(scen)
    _check_channel(scen.channel)
    _check_flyable(scen)
    table = _table(d, "campaign", "", {})
    if check_campaign:
        ranges = _campaign(table, scen)
    else:
        ranges = {k: (float(v[0]), float(v[1])) for k, v in table.items()}
    return dataclasses.replace(scen, campaign=ranges)


def _messages(d: Mapping) -> MessagesSpec:
    from onboard.link.messages import MAX_SCHEDULE

    _no_extra(d, "messages", {"flow", "schedule_entries"})
    default = MessagesSpec()
    return MessagesSpec(_str(d, "flow", "messages", default.flow, MESSAGE_FLOWS),
                        _num(d, "schedule_entries", "messages", 1, MAX_SCHEDULE,
                             default.schedule_entries, integer=True))


def _preflight(d: Mapping) -> PreflightSpec:
    _no_extra(d, "preflight", {"clock_bound_max_s", "start_tolerance_m",
                               "briefed_standon_start_m", "clock_sync", "required"})
    sync, required = d.get("clock_sync", True), d.get("required", True)
    for name, v in (("clock_sync", sync), ("required", required)):
        if not isinstance(v, bool):
            raise ScenarioError(f"preflight.{name}", f"must be true or false, got {v!r}")
    brief = d.get("briefed_standon_start_m")
    if brief is not None:
        brief = _vec(d, "briefed_standon_start_m", "preflight", 3, -1e5, 1e5)
    return PreflightSpec(_num(d, "clock_bound_max_s", "preflight", 0.0, 10.0, 1.0,
                              lo_open=True),
                         _num(d, "start_tolerance_m", "preflight", 0.0, 1000.0, 1.0,
                              lo_open=True),
                         brief, sync, required)


def start_positions(scen: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """Both agents' desired positions at their first instant [m, ENU]."""
    if scen.kind == "relay":
        return scen.standon.path.points_m[0], scen.giveway.path.points_m[0]
    form = scen.formation
    out = []
    for circ in (scen.standon.circle, scen.giveway.circle):
        ph = math.radians(circ.phase0_deg)
        out.append(np.array([form.center_m[0] + form.radius_m * math.cos(ph),
                             form.center_m[1] + form.radius_m * math.sin(ph), circ.z_m]))
    return out[0], out[1]


#: Speed [m/s] below which a waypoint path counts as starting at rest (the spawn hover).
START_AT_REST_MPS = 1e-9


def _check_start(scen: Scenario) -> None:
    """The run must begin inside (1.1) and, for waypoints, at rest like the spawned vehicle."""
    p_s, p_g = start_positions(scen)
    d0 = float(np.linalg.norm(np.asarray(p_s) - np.asarray(p_g)))
    s_min = scen.separation.s_min_m
    if d0 < s_min:
        field = "giveway.waypoints" if scen.kind == "relay" else "giveway.circle.phase0_deg"
        raise ScenarioError(field, f"the agents start {d0:.3f} m apart, closer than "
                                   f"separation s_min_m = {s_min} m: (1.1) is broken at t = 0")
    if scen.kind != "relay":
        return
    for role, spec in (("standon", scen.standon), ("giveway", scen.giveway)):
        t, p = spec.path.times_s, spec.path.points_m
        # timed_trajectory starts with the chord velocity of the first two waypoints; every
        # vehicle spawns (and takes off) to a hover, so a moving start is a step in velocity.
        v0 = float(np.linalg.norm(p[1] - p[0]) / (t[1] - t[0]))
        if v0 > START_AT_REST_MPS:
            raise ScenarioError(f"{role}.waypoints",
                                f"the path starts in motion ({v0:.3f} m/s from t = {t[0]} s) "
                                f"but the vehicle spawns at hover: repeat the first point "
                                f"(a hold) before moving")


def _named_points(scen: Scenario) -> np.ndarray:
    """Every position the scenario names (waypoints; the formation circle's extremes)."""
    if scen.kind == "relay":
        paths = [scen.standon.path, scen.giveway.path] + [c.path for c in scen.standon.changes]
        return np.vstack([w.points_m for w in paths])
    form = scen.formation
    c, r = form.center_m, form.radius_m
    return np.array([[c[0] + sx * r, c[1] + sy * r, z] for sx in (-1, 1) for sy in (-1, 1)
                     for z in (form.z_l_m, form.z_h_m)])


def _airspace(d: Mapping, scen: Scenario) -> Airspace:
    """Parse the airspace and refuse a start (or a formation circle) it does not allow."""
    from onboard.config.airspace import check_clear, parse_airspace
    from onboard.control.controller import TRACKING_ERROR_BOUND_M

    track = TRACKING_ERROR_BOUND_M if scen.tracking_error_m is None else scen.tracking_error_m
    space = parse_airspace(d, _named_points(scen), track)
    if scen.kind == "formation":
        if space.obstacles:
            raise ScenarioError("obstacles", "only for kind='relay' (circular plans are not "
                                             "checked against obstacles)")
        for p in _named_points(scen):  # the circle's bounding box at both heights
            check_clear(space, p, "formation", "the formation circle reaches")
        return space
    for role, spec in (("standon", scen.standon), ("giveway", scen.giveway)):
        check_clear(space, spec.path.points_m[0], f"{role}.waypoints", f"the {role} starts")
    return space


def _check_channel(ch: ChannelSpec) -> None:
    """The channel file exists and every override names a valid channel parameter."""
    from onboard.config.channels import load_channel
    from onboard.units.channel_params import ChannelParamsError

    try:
        params = load_channel(ch.file)
    except FileNotFoundError as exc:
        raise ScenarioError("channel.file", str(exc)) from None
    except ChannelParamsError as exc:
        raise ScenarioError("channel.file", f"{ch.file!r}: {exc}") from None
    for key, value in ch.overrides.items():
        try:
            params.replace(**{key: value})
        except (ChannelParamsError, TypeError, ValueError) as exc:
            raise ScenarioError(f"channel.overrides.{key}", str(exc)) from None


def _check_flyable(scen: Scenario) -> None:
    """Build the desired trajectories and replay the stand-on's changes as the units will.

    Without this a waypoint speed over the cap, or a change the stand-on cannot join, shows
    only once the run has started (a traceback in ``sim``, a dead onboard process on the
    bench, a change silently skipped).
    """
    if scen.kind != "relay":
        return
    from onboard.units.build import REACTIVE_FACTOR, planning_limits, standon_spans
    from onboard.units.planning_unit import PlanningT, timed_trajectory

    lim_s = planning_limits(scen.standon.limits, airspace=scen.airspace)
    lim_g = planning_limits(scen.giveway.limits, REACTIVE_FACTOR, airspace=scen.airspace)
    spans = standon_spans(scen)

    def build(path: WaypointPath, lim: Any, field: str, span: Any = None) -> Any:
        try:
            return timed_trajectory(path.times_s, path.points_m, lim, span)
        except ValueError as exc:
            raise ScenarioError(field, str(exc)) from None

    traj = build(scen.standon.path, lim_s, "standon.waypoints", spans[0])
    build(scen.giveway.path, lim_g, "giveway.waypoints")
    planner = PlanningT(lim_s)
    for i, change in enumerate(scen.standon.changes):
        desired = build(change.path, lim_s, f"standon.changes.{i}.waypoints", spans[i + 1])
        # The unit applies a change at the first control step at or after t_s.
        t_apply = math.ceil(change.t_s * scen.control_hz - 1e-9) / scen.control_hz
        joined = planner.rejoin(t_apply, traj, desired)
        if joined is None:
            raise ScenarioError(f"standon.changes.{i}", f"cannot be joined within the "
                                f"stand-on's limits from its trajectory at t = {t_apply} s")
        traj = joined


def _campaign(d: Mapping, scen: Scenario) -> dict[str, tuple[float, float]]:
    out: dict[str, tuple[float, float]] = {}
    for key, v in d.items():
        field = f"campaign.{key}"
        if (not isinstance(v, list) or len(v) != 2
                or not all(isinstance(x, int | float) and not isinstance(x, bool) for x in v)):
            raise ScenarioError(field, f"must be [lo, hi] (two numbers), got {v!r}")
        lo, hi = float(v[0]), float(v[1])
        if not lo <= hi:
            raise ScenarioError(field, f"needs lo <= hi, got [{lo}, {hi}]")
        if key.startswith("campaign"):
            raise ScenarioError(field, "a campaign range cannot target the campaign table")
        # Both ends must make a valid scenario: the campaign can then sample blindly.
        for x in (lo, hi):
            try:
                apply_overrides(scen, {key: x}, _check_campaign=False)
            except ScenarioError as exc:
                raise ScenarioError(field, f"end {x} gives an invalid scenario ({exc})") from None
        out[key] = (lo, hi)
    return out


# ------------------------------------------------------------------------------- helpers


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load a scenario by name (``<repo>/scenarios/NAME.toml``) or by path.

    Raises
    ------
    FileNotFoundError
        Listing the shipped scenario names when a name does not resolve.
    ScenarioError
        For a bad field (the message names it, the source file and the allowed range).
    """
    p = Path(name_or_path)
    if not p.suffix and not p.exists():
        p = SCENARIO_DIR / f"{name_or_path}.toml"
    if not p.is_file():
        shipped = sorted(x.stem for x in SCENARIO_DIR.glob("*.toml"))
        raise FileNotFoundError(f"no scenario {name_or_path!r}; shipped: {shipped}")
    with p.open("rb") as f:
        try:
            raw = tomllib.load(f)
        except tomllib.TOMLDecodeError as exc:
            raise ScenarioError("<file>", f"{p}: not valid TOML ({exc})") from None
    try:
        return scenario_from_dict(raw)
    except ScenarioError as exc:
        raise ScenarioError(exc.field, f"{exc.args[0].split(': ', 1)[1]} (in {p})") from None


def _set_dotted(d: dict, key: str, value: Any) -> None:
    parts = key.split(".")
    node: Any = d
    for i, part in enumerate(parts):
        last = i == len(parts) - 1
        where = ".".join(parts[: i + 1])
        if isinstance(node, list):
            if not part.isdigit() or int(part) >= len(node):
                raise ScenarioError(key, f"{where}: index out of range 0..{len(node) - 1}")
            idx: Any = int(part)
        elif isinstance(node, dict):
            if part not in node and not last and not (i == 0 and part in TOP_LEVEL):
                raise ScenarioError(key, f"{where}: no such field")
            if part not in node and not last:
                node[part] = {}
            idx = part
        else:
            raise ScenarioError(key, f"{'.'.join(parts[:i])} is not a table or array")
        if last:
            node[idx] = value
        else:
            node = node[idx]


def apply_overrides(scenario: Scenario, overrides: Mapping[str, Any], *,
                    _check_campaign: bool = True) -> Scenario:
    """A new scenario with dotted fields replaced, validated like a file.

    Parameters
    ----------
    overrides : Mapping[str, Any]
        ``{"dotted.path": value}``; list entries by index (``"standon.changes.0.t_s"``,
        ``"wind.mean_mps.0"``). New leaves may be added to existing tables (defaults).
        The ``[campaign]`` ranges are re-validated only if an override touches them.
    """
    raw = copy.deepcopy(dict(scenario.raw))
    for key, value in overrides.items():
        if not isinstance(key, str) or not key:
            raise ScenarioError(str(key), "override keys must be dotted field names")
        if isinstance(value, np.generic):
            value = value.item()
        _set_dotted(raw, key, value)
    if not _check_campaign:
        raw.pop("campaign", None)
    # The campaign ranges were validated with the scenario; re-checking every end on every
    # sample would cost ten validations per sample. They are re-checked only when changed.
    touched = any(str(k).split(".")[0] == "campaign" for k in overrides)
    return scenario_from_dict(raw, check_campaign=touched)


def campaign_ranges(scenario: Scenario) -> dict[str, tuple[float, float]]:
    """The scenario's ``[campaign]`` ranges ``{"dotted.path": (lo, hi)}`` (validated)."""
    return dict(scenario.campaign)


def shipped_scenarios() -> list[str]:
    """Names of the scenarios in ``<repo>/scenarios``."""
    return sorted(x.stem for x in SCENARIO_DIR.glob("*.toml"))
