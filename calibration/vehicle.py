"""Vehicle calibration from flight logs (``giveway calibrate vehicle LOGS``).

Fits, from logged velocity, attitude and the collective-thrust command:

* the **hover thrust** ``u_h``: the SET_ATTITUDE_TARGET thrust that holds the weight, i.e.
  the normalisation ``thrust_norm = T / T_max`` (``T_max = 4 k_eta n_max^2``), ``u_h = g / K``
  with ``K = T_max / m`` [m/s^2];
* the **thrust coefficient** ``k_eta = K m / (4 n_max^2)`` (needs the mass and ``n_max`` of a
  base vehicle file: a log of accelerations only sees ``T / m``);
* the **motor time constant** ``tau_m`` of the rotor-speed lag;
* the **linear drag** ``diag(c) = drag_n_per_mps / m`` along body x, y, z.

Model (``sim_bridge.physics.quadrotor``'s, and PX4's to first order): the rotor-speed command is
``n_cmd = n_max sqrt(u)`` for a collective command ``u`` (the allocation of
``onboard.control.vehicle`` with no differential thrust); the speeds follow
``dn/dt = (n_cmd - n) / tau_m``; the body-frame specific force is

    f_b = R^T (a + g e3) = (0, 0, K nhat^2) - diag(c) R^T v ,     nhat = n / n_max .

Over each log interval ``[t_k, t_k+1)`` the command is held (zero-order hold), so the mean
of ``nhat^2`` is integrated exactly, and the mean specific force is the velocity
difference. Horizontal body axes give ``c_x, c_y`` by least squares; for each ``tau_m``,
``(K, c_z)`` are linear least squares on the body z axis, and ``tau_m`` is the 1-D minimiser
of that residual (coarse log grid, then bounded Brent).

Inputs: our run logs (``/state`` with ``v`` and ``q``, ``/setpoint`` with ``thrust_norm``,
and ``rotor_radps`` when the vehicle was flown by rotor speeds: then the per-rotor commands
are the lag's input and ``T / T_max`` is the rotor mean of ``nhat^2``) or PX4 ULogs
(``vehicle_local_position`` v, ``vehicle_attitude`` q, ``vehicle_attitude_setpoint``
``thrust_body[2]``). The result is written as a vehicle
parameter file in ``onboard.control.vehicle``' format, the base vehicle's other fields kept.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import minimize_scalar

from onboard.config.vehicles import load_vehicle
from onboard.control.vehicle import GRAVITY_MPS2, VehicleParams
from onboard.logs.flightlog import AgentLog, MissingTopicError, read_agent_log

__all__ = [
    "FlightData",
    "VehicleFit",
    "add_cli",
    "fit_vehicle",
    "flight_data_from_log",
    "flight_data_from_ulog",
    "load_flight_data",
    "updated_params",
    "write_vehicle_toml",
]

TAU_BOUNDS_S = (1e-3, 1.0)  # rotor time constants of real multirotors lie well inside
_TAU_GRID = np.geomspace(*TAU_BOUNDS_S, 61)  # ratio 1.12 between neighbours
_CHI2_1_95 = 3.841  # 95 % quantile of chi-square with one degree of freedom
MIN_SAMPLES = 50
_FLOAT = NDArray[np.float64]


@dataclass(frozen=True, slots=True, eq=False)
class FlightData:
    """Samples of one continuous flight segment, on its own time base.

    Attributes
    ----------
    t_s : (n,)
        Sample times [s], strictly increasing.
    v_mps : (n, 3)
        Velocity [m/s, world ENU].
    q_wxyz : (n, 4)
        Attitude, body FLU -> world ENU.
    thrust_norm : (n,)
        Collective command in [0, 1] applied from ``t_s[k]`` until the next sample.
    source : str
        Where it came from (file, agent).
    rotor_cmd_norm : (n, 4) or None
        Rotor-speed commands ``n_cmd / n_max``, when the vehicle was flown by rotor speeds
        (the lockstep simulator, a bench mixer): then they, not ``thrust_norm``, are the
        input of the rotor lag (a controller may shape them, e.g. lead on the lag).
    """

    t_s: _FLOAT
    v_mps: _FLOAT
    q_wxyz: _FLOAT
    thrust_norm: _FLOAT
    source: str = ""
    rotor_cmd_norm: _FLOAT | None = None

    def __post_init__(self) -> None:
        n = len(self.t_s)
        shapes = {"v_mps": (n, 3), "q_wxyz": (n, 4), "thrust_norm": (n,)}
        if self.rotor_cmd_norm is not None:
            shapes["rotor_cmd_norm"] = (n, 4)
        for name, shape in shapes.items():
            got = np.shape(getattr(self, name))
            if got != shape:
                raise ValueError(f"{name} must have shape {shape}, got {got}")
        if n >= 2 and not np.all(np.diff(self.t_s) > 0):
            raise ValueError("t_s must be strictly increasing")


@dataclass(frozen=True, slots=True, eq=False)
class VehicleFit:
    """Fitted vehicle parameters (see the module docstring for the model).

    Attributes
    ----------
    hover_thrust_norm : float
        ``u_h = g / K`` [-].
    thrust_max_per_mass_mps2 : float
        ``K = T_max / m`` [m/s^2].
    tau_m_s : float
        Rotor time constant [s].
    drag_per_mass_1ps : (3,)
        ``c = drag / m`` along body x, y, z [1/s].
    residual_rms_mps2 : (3,)
        RMS residual of the specific force per body axis [m/s^2].
    n_samples : int
        Intervals used.
    hover_thrust_std : float
        Standard error of ``u_h`` (at the fitted ``tau_m``).
    tau_m_interval_s : (2,)
        Approximate 95 % profile interval of ``tau_m`` [s]: where the residual sum of
        squares stays within ``chi2_1(0.95) = 3.84`` residual variances of its minimum,
        widened to the grid (ratio 1.12 between points); an end at ``TAU_BOUNDS_S`` means
        "not bounded by the data".
    drag_std_1ps : (3,)
        Standard errors of ``drag_per_mass_1ps``.

    Notes
    -----
    The uncertainties assume white residuals; model error makes residuals coloured, so
    read them as lower bounds: they flag a poorly excited log, they do not certify a good one.
    """

    hover_thrust_norm: float
    thrust_max_per_mass_mps2: float
    tau_m_s: float
    drag_per_mass_1ps: _FLOAT
    residual_rms_mps2: _FLOAT
    n_samples: int
    hover_thrust_std: float
    tau_m_interval_s: tuple[float, float]
    drag_std_1ps: _FLOAT

    def poorly_identified(self) -> list[str]:
        """What the log did not pin down (tau_m within a factor 2, drag within 25 %)."""
        out = []
        lo, hi = self.tau_m_interval_s
        if hi / lo > 2.0:
            out.append(f"tau_m only known within [{lo * 1e3:.1f}, {hi * 1e3:.1f}] ms")
        for axis, c, sd in zip("xyz", self.drag_per_mass_1ps, self.drag_std_1ps, strict=True):
            if sd > 0.25 * abs(c):
                out.append(f"drag {axis} = {c:.3g} +- {sd:.2g} 1/s")
        return out

    def k_eta(self, mass_kg: float, rotor_max_radps: float) -> float:
        """Thrust coefficient [N/(rad/s)^2] given the mass and ``n_max``."""
        return self.thrust_max_per_mass_mps2 * mass_kg / (4.0 * rotor_max_radps**2)

    def drag_n_per_mps(self, mass_kg: float) -> _FLOAT:
        return self.drag_per_mass_1ps * mass_kg


# --------------------------------------------------------------------------- inputs


def flight_data_from_log(log: AgentLog, rotor_max_radps: float | None = None) -> FlightData:
    """Our log: ``/state`` (``v``, ``q``) and ``/setpoint`` (``thrust_norm``, held).

    With ``rotor_max_radps`` and ``/setpoint`` ``rotor_radps`` present, the rotor-speed
    commands are taken as the input (see :class:`FlightData`).

    Raises
    ------
    MissingTopicError, KeyError
        Naming the topic or field absent.
    """
    t = log.column("/state", "t")
    v, q = log.column("/state", "v"), log.column("/state", "q")
    ts, u = log.column("/setpoint", "t"), log.column("/setpoint", "thrust_norm")
    # The command in force at t_k is the last one logged at or before t_k (zero-order hold).
    k = np.searchsorted(ts, t, side="right") - 1
    kk = np.clip(k, 0, None)
    u_at = np.where(k >= 0, u[kk], np.nan)
    rotors = None
    if rotor_max_radps is not None and any("rotor_radps" in r
                                           for r in log.topics["/setpoint"][:10]):
        rotors = log.column("/setpoint", "rotor_radps")[kk] / float(rotor_max_radps)
    keep = ((k >= 0) & np.isfinite(u_at) & np.all(np.isfinite(v), axis=1)
            & np.all(np.isfinite(q), axis=1))
    if rotors is not None:
        keep &= np.all(np.isfinite(rotors), axis=1)
        rotors = rotors[keep]
    return FlightData(t[keep], v[keep], q[keep], u_at[keep], f"{log.path.name}", rotors)


def flight_data_from_ulog(path: str | Path) -> FlightData:
    """PX4 ULog: velocity (NED), attitude (NED/FRD) and ``-thrust_body[2]``, put in ENU/FLU."""
    from pyulog import ULog

    from onboard.control.frames import ned_to_enu, quat_ned_frd_to_enu_flu

    topics = ("vehicle_local_position", "vehicle_attitude", "vehicle_attitude_setpoint")
    ulog = ULog(str(path), list(topics))
    data = {d.name: d.data for d in ulog.data_list if d.multi_id == 0}
    for name in topics:
        if name not in data:
            raise MissingTopicError(Path(path), name, data)
    lp, att, sp = (data[n] for n in topics)
    t = lp["timestamp"] * 1e-6
    v = ned_to_enu(np.column_stack([lp["vx"], lp["vy"], lp["vz"]]).astype(float))
    ta = att["timestamp"] * 1e-6
    qa = np.column_stack([att[f"q[{i}]"] for i in range(4)]).astype(float)
    qa = np.array([quat_ned_frd_to_enu_flu(x) for x in qa])
    qa[qa[:, 0] < 0] *= -1.0  # one hemisphere so that interpolation is meaningful
    q = np.column_stack([np.interp(t, ta, qa[:, i]) for i in range(4)])
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    tsp = sp["timestamp"] * 1e-6
    k = np.searchsorted(tsp, t, side="right") - 1
    keep = k >= 0
    u = -sp["thrust_body[2]"].astype(float)[np.clip(k, 0, None)]
    return FlightData(t[keep], v[keep], q[keep], u[keep], Path(path).name)


def load_flight_data(path: str | Path, agent: str | None = None,
                     rotor_max_radps: float | None = None) -> list[FlightData]:
    """Flight segments from a run folder (every agent, or ``agent``), an .mcap or a .ulg."""
    p = Path(path)
    if p.suffix == ".ulg":
        return [flight_data_from_ulog(p)]
    if p.is_dir():
        files = sorted(p.glob(f"{agent}.mcap" if agent else "*.mcap"))
        if not files:
            raise FileNotFoundError(f"no {agent or '*'}.mcap in {p}")
    else:
        files = [p]
    return [flight_data_from_log(read_agent_log(f), rotor_max_radps) for f in files]


# --------------------------------------------------------------------------- the fit


@dataclass(frozen=True, slots=True, eq=False)
class _Intervals:
    """Per-interval quantities of one segment: body-frame mean specific force and velocity."""

    dt: _FLOAT
    f_body: _FLOAT  # (m, 3) [m/s^2]
    v_body: _FLOAT  # (m, 3) [m/s]
    u: _FLOAT  # (m, c) normalised rotor-speed commands: 4 rotors, or 1 = sqrt(thrust_norm)
    u0: _FLOAT  # (c,) steady-state guess for the initial normalised rotor speeds


def _intervals(d: FlightData) -> _Intervals:
    dt = np.diff(d.t_s)
    f = np.diff(d.v_mps, axis=0) / dt[:, None] + np.array([0.0, 0.0, GRAVITY_MPS2])
    q0, q1 = d.q_wxyz[:-1], d.q_wxyz[1:]
    sign = np.where(np.sum(q0 * q1, axis=1) < 0, -1.0, 1.0)[:, None]
    qm = q0 + sign * q1  # the attitude in the middle of the interval (normalised chord)
    qm /= np.linalg.norm(qm, axis=1, keepdims=True)
    rot = _rotmats(qm)
    v_mid = 0.5 * (d.v_mps[:-1] + d.v_mps[1:])
    f_body = np.einsum("kji,kj->ki", rot, f)  # R^T f
    v_body = np.einsum("kji,kj->ki", rot, v_mid)
    if d.rotor_cmd_norm is not None:
        u = np.clip(d.rotor_cmd_norm[:-1], 0.0, 1.0)
    else:  # n_cmd = n_max sqrt(u) on every rotor: the allocation with no differential thrust
        u = np.sqrt(np.clip(d.thrust_norm[:-1], 0.0, 1.0))[:, None]
    return _Intervals(dt, f_body, v_body, u, u[0].copy())


def _rotmats(q: _FLOAT) -> _FLOAT:
    w, x, y, z = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], axis=1)


def _mean_nhat_sq(iv: _Intervals, tau: float) -> _FLOAT:
    """Exact interval mean of ``nhat(t)^2`` under held commands, averaged over the rotors.

    ``nhat(s) = u + (n_k - u) e^{-s/tau}`` on ``[0, dt]``, so the mean of its square is
    ``u^2 + 2 u (n_k - u) tau (1 - e^{-dt/tau}) / dt``
    ``+ (n_k - u)^2 tau (1 - e^{-2 dt/tau}) / (2 dt)``; ``T / T_max`` is its rotor average.
    """
    e1 = np.exp(-iv.dt / tau)
    e2 = e1 * e1
    n = np.empty((len(iv.u) + 1, iv.u.shape[1]))
    n[0] = iv.u0
    # A first-order recursion: a Python loop is clear and fast enough for minutes of log.
    for k, (uk, ek) in enumerate(zip(iv.u, e1, strict=True)):
        n[k + 1] = uk + (n[k] - uk) * ek
    d = n[:-1] - iv.u
    dt, e1c, e2c = iv.dt[:, None], e1[:, None], e2[:, None]
    mean_sq = (iv.u**2 + 2 * iv.u * d * tau * (1 - e1c) / dt
               + d**2 * tau * (1 - e2c) / (2 * dt))
    return mean_sq.mean(axis=1)


def _z_system(ivs: Sequence[_Intervals], tau: float) -> tuple[_FLOAT, _FLOAT]:
    """Regressors ``[mean(nhat^2), -v_bz]`` and targets ``f_bz`` for a given ``tau``."""
    a = np.concatenate([np.column_stack([_mean_nhat_sq(iv, tau), -iv.v_body[:, 2]])
                        for iv in ivs])
    return a, np.concatenate([iv.f_body[:, 2] for iv in ivs])


def _z_fit(ivs: Sequence[_Intervals], tau: float) -> tuple[float, float, float]:
    """``(K, c_z, rss)`` of ``f_bz = K mean(nhat^2) - c_z v_bz`` for a given ``tau``."""
    a, b = _z_system(ivs, tau)
    sol, *_ = np.linalg.lstsq(a, b, rcond=None)
    r = b - a @ sol
    return float(sol[0]), float(sol[1]), float(r @ r)


def fit_vehicle(segments: Sequence[FlightData]) -> VehicleFit:
    """Fit ``K``, ``tau_m`` and the drag from flight segments (module docstring).

    Raises
    ------
    ValueError
        Fewer than ``MIN_SAMPLES`` intervals, or a command that never varies (then
        ``tau_m`` and ``K`` cannot be told apart from the drag).
    """
    ivs = [_intervals(s) for s in segments if len(s.t_s) >= 3]
    n = sum(len(iv.dt) for iv in ivs)
    if n < MIN_SAMPLES:
        raise ValueError(f"need at least {MIN_SAMPLES} log intervals to calibrate, got {n}")
    if np.ptp(np.concatenate([iv.u for iv in ivs])) == 0.0:
        raise ValueError("thrust_norm never changes in these logs: tau_m is not identifiable")
    drag, drag_sd, res = [], [], []
    for axis in (0, 1):
        vb = np.concatenate([iv.v_body[:, axis] for iv in ivs])
        fb = np.concatenate([iv.f_body[:, axis] for iv in ivs])
        vv = float(vb @ vb)
        c = float(-(fb @ vb) / vv) if vv > 0 else 0.0
        r = fb + c * vb
        drag.append(c)
        drag_sd.append(math.sqrt(float(r @ r) / (n - 1) / vv) if vv > 0 else math.inf)
        res.append(float(np.sqrt(np.mean(r**2))))
    rss = np.array([_z_fit(ivs, t)[2] for t in _TAU_GRID])
    i = int(np.argmin(rss))
    log_tau = np.log(_TAU_GRID)
    lo, hi = log_tau[max(i - 1, 0)], log_tau[min(i + 1, len(log_tau) - 1)]
    best = minimize_scalar(lambda s: _z_fit(ivs, math.exp(s))[2], bounds=(lo, hi),
                           method="bounded", options={"xatol": 1e-4})
    tau = math.exp(best.x)
    a, b = _z_system(ivs, tau)
    sol, *_ = np.linalg.lstsq(a, b, rcond=None)
    k, c_z = float(sol[0]), float(sol[1])
    r = b - a @ sol
    rss_z = float(r @ r)
    if not k > 0:
        raise ValueError(f"fitted T_max/m = {k:.3g} m/s^2 is not positive: logs unusable")
    sigma2 = rss_z / (n - 3)  # K, c_z and tau_m were fitted
    cov = sigma2 * np.linalg.inv(a.T @ a)
    # The interval is bracketed by the nearest grid points outside the threshold on either
    # side (conservative to the grid's resolution; the search bound if none is outside).
    outside = rss > rss_z + _CHI2_1_95 * sigma2
    below, above = _TAU_GRID[outside & (_TAU_GRID < tau)], _TAU_GRID[outside & (_TAU_GRID > tau)]
    interval = (float(below.max()) if len(below) else TAU_BOUNDS_S[0],
                float(above.min()) if len(above) else TAU_BOUNDS_S[1])
    res.append(math.sqrt(rss_z / n))
    return VehicleFit(
        hover_thrust_norm=GRAVITY_MPS2 / k,
        thrust_max_per_mass_mps2=k,
        tau_m_s=tau,
        drag_per_mass_1ps=np.array([*drag, c_z]),
        residual_rms_mps2=np.array(res),
        n_samples=n,
        # u_h = g / K: its standard error is g sd(K) / K^2 (first order).
        hover_thrust_std=GRAVITY_MPS2 * math.sqrt(cov[0, 0]) / k**2,
        tau_m_interval_s=interval,
        drag_std_1ps=np.array([*drag_sd, math.sqrt(cov[1, 1])]),
    )


# --------------------------------------------------------------------------- output


def updated_params(base: VehicleParams, fit: VehicleFit, source: str) -> VehicleParams:
    """``base`` with ``k_eta``, ``tau_m_s`` and ``drag_n_per_mps`` from ``fit``.

    The mass, inertia, arm and rotor limits are the base's: the fit sees ``T_max / m``.
    """
    drag = np.clip(fit.drag_n_per_mps(base.mass_kg), 0.0, None)
    return dataclasses.replace(
        base,
        k_eta=fit.k_eta(base.mass_kg, base.rotor_max_radps),
        tau_m_s=fit.tau_m_s,
        drag_n_per_mps=drag,
        source=f"{base.source}; calibrated by giveway calibrate vehicle from {source}",
    )


def _toml_value(v: Any) -> str:
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(float(v))


def write_vehicle_toml(params: VehicleParams, path: str | Path, fit: VehicleFit) -> Path:
    """Write ``params`` as a vehicle file (``[vehicle]`` table) with the fit as comments."""
    path = Path(path)
    lines = [
        f"# Vehicle {params.name}, calibrated from flight logs (giveway calibrate vehicle).",
        f"# hover_thrust_norm = {fit.hover_thrust_norm:.5f}  (SET_ATTITUDE_TARGET thrust at hover)",
        f"# tau_m 95 % interval [{fit.tau_m_interval_s[0] * 1e3:.1f}, "
        f"{fit.tau_m_interval_s[1] * 1e3:.1f}] ms; drag std (per mass) "
        f"{np.array2string(fit.drag_std_1ps, precision=3)} 1/s; poorly identified: "
        f"{'; '.join(fit.poorly_identified()) or 'none'}",
        f"# T_max/m = {fit.thrust_max_per_mass_mps2:.4f} m/s^2; residual RMS per body axis "
        f"{np.array2string(fit.residual_rms_mps2, precision=4)} m/s^2 over {fit.n_samples} "
        "intervals",
        "[vehicle]",
    ]
    for key, value in params.to_dict().items():
        lines.append(f"{key} = {_toml_value(value)}")
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    load_vehicle(path)  # what we write must load: fail here, not in the next simulation
    return path


# --------------------------------------------------------------------------- CLI


def add_cli(kinds: argparse._SubParsersAction) -> None:
    p = kinds.add_parser("vehicle", help="hover thrust, k_eta, tau_m, drag from flight logs")
    p.add_argument("logs", nargs="+", type=Path, metavar="LOGS",
                   help="run folders, .mcap agent logs or PX4 .ulg files")
    p.add_argument("--base", default="crazyflie",
                   help="vehicle file (name or path) giving mass, inertia, n_max (default "
                        "crazyflie)")
    p.add_argument("--agent", default=None, help="only this agent's log in run folders")
    p.add_argument("--out", type=Path, default=None,
                   help="vehicle TOML to write (default <base name>_calibrated.toml)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        base = load_vehicle(args.base)
        segments = [seg for path in args.logs
                    for seg in load_flight_data(path, args.agent, base.rotor_max_radps)]
        fit = fit_vehicle(segments)
        params = updated_params(base, fit, ", ".join(str(p) for p in args.logs))
    except (FileNotFoundError, KeyError, ValueError) as exc:
        print(f"giveway calibrate vehicle: {exc}", file=sys.stderr)
        return 2
    out = args.out or Path(f"{base.name}_calibrated.toml")
    write_vehicle_toml(params, out, fit)
    print(f"hover thrust {fit.hover_thrust_norm:.4f} +- {fit.hover_thrust_std:.1g}, k_eta "
          f"{params.k_eta:.4g} N/(rad/s)^2, tau_m {fit.tau_m_s * 1e3:.1f} ms, drag "
          f"{np.round(params.drag_n_per_mps, 5)} N/(m/s) -> {out}")
    for warning in fit.poorly_identified():
        print(f"warning: {warning}: the log does not excite it enough (thrust steps, tilts, "
              "vertical speed)", file=sys.stderr)
    return 0
