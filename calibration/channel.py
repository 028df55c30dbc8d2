"""Channel calibration: the link model's parameters from logged packet traces.

``giveway calibrate channel LOGS... --out FILE`` reads packet traces (JSON Lines, or the
``/radio`` topic of run folders / MCAP logs), fits

- the path-loss exponent ``n``, the excess loss ``L_x`` and the Rice factor ``K`` by maximum
  likelihood over every record (a lost packet contributes ``pi_B(d)``, a delivered one with an
  RSSI the Rice density of that RSSI, one without ``1 - pi_B(d)``): unbiased although RSSI is
  only seen on delivered packets, which a regression on mean RSSI per distance bin is not;
- the Gilbert-Elliott chain of the trace by counting, ``p = n_GB / n_G``, ``r = n_BG / n_B``
  (``r`` = 1 / mean loss-burst length), and Gilbert's (1960) three-parameter model from
  ``P(1)``, ``P(1|1)`` and ``P(111) / (P(101) + P(111))`` (adds ``h``, the chance that a
  packet gets through in Bad),

and writes a channel file that :func:`onboard.config.channels.load_channel` reads. The trace
format is in ``docs/channel.md``; so are the recovery tolerances and trace lengths that
``tests/test_calibration_channel.py`` shows on synthetic traces of known parameters.

Offline tooling: it reads files. The fitting functions themselves are pure.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy import optimize, signal, special, stats

from onboard.config.channels import load_channel
from onboard.units.channel_model import (
    GilbertElliott,
    doppler_hz,
    fade_margin_db,
    pi_bad,
    received_power_dbm,
    rho_threshold,
)
from onboard.units.channel_params import SPEED_OF_LIGHT_MPS, ChannelParams

__all__ = [
    "ChannelCalibration",
    "GEFit",
    "Gilbert3Fit",
    "LinkFit",
    "TraceFormatError",
    "TraceRecord",
    "add_cli",
    "calibrate_channel",
    "distance_table",
    "fit_ge_counting",
    "fit_gilbert3",
    "fit_link_budget",
    "read_run_radio",
    "read_trace",
    "read_traces",
    "run",
    "synthetic_trace",
    "write_trace",
]


# ---------------------------------------------------------------------------------------------
# Traces
# ---------------------------------------------------------------------------------------------


class TraceFormatError(ValueError):
    """A trace file or record is malformed; the message names file, line and field."""


@dataclass(frozen=True, slots=True)
class TraceRecord:
    """One transmission attempt (or one packet, for a link without retries).

    Attributes
    ----------
    t : float
        Send time [s].
    d_m : float
        Antenna distance [m].
    delivered : bool
        Whether it got through (the receiver saw it / the sender got the ACK).
    delay_s : float or None
        One-way delay [s], when measured.
    rssi_dbm : float or None
        Received signal strength [dBm] of a delivered packet, when the radio reports it.
    """

    t: float
    d_m: float
    delivered: bool
    delay_s: float | None = None
    rssi_dbm: float | None = None

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"t": self.t, "d_m": self.d_m, "delivered": self.delivered}
        if self.delay_s is not None:
            out["delay_s"] = self.delay_s
        if self.rssi_dbm is not None:
            out["rssi_dbm"] = self.rssi_dbm
        return out


def _number(rec: dict[str, Any], key: str, where: str, optional: bool = False) -> float | None:
    v = rec.get(key)
    if v is None and optional:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise TraceFormatError(f"{where}: field {key!r} must be a finite number, got {v!r}")
    return float(v)


def _record(rec: Any, where: str) -> TraceRecord:
    if not isinstance(rec, dict):
        raise TraceFormatError(f"{where}: a record must be a JSON object, got {rec!r}")
    delivered = rec.get("delivered")
    if not isinstance(delivered, bool):
        raise TraceFormatError(f"{where}: field 'delivered' must be true or false, "
                               f"got {delivered!r}")
    d = _number(rec, "d_m", where)
    assert d is not None
    if d < 0.0:
        raise TraceFormatError(f"{where}: field 'd_m' must be >= 0 m, got {d!r}")
    t = _number(rec, "t", where)
    assert t is not None
    return TraceRecord(t, d, delivered, _number(rec, "delay_s", where, True),
                       _number(rec, "rssi_dbm", where, True))


def read_trace(path: str | Path) -> list[TraceRecord]:
    """Read a JSON Lines packet trace (one record per line; blank lines and ``#`` skipped)."""
    path = Path(path)
    out = []
    with open(path, encoding="utf-8") as f:
        for i, line in enumerate(f, 1):
            s = line.strip()
            if not s or s.startswith("#"):
                continue
            try:
                rec = json.loads(s)
            except json.JSONDecodeError as exc:
                raise TraceFormatError(f"{path}:{i}: not JSON: {exc}") from exc
            out.append(_record(rec, f"{path}:{i}"))
    return out


def write_trace(path: str | Path, records: Iterable[TraceRecord]) -> None:
    """Write records as JSON Lines (the format :func:`read_trace` reads)."""
    with open(path, "w", encoding="utf-8") as f:
        for r in records:
            f.write(json.dumps(r.to_json()) + "\n")


def read_run_radio(path: str | Path) -> list[TraceRecord]:
    """Trace records from the ``/radio`` tx records of a run folder or one agent's MCAP log.

    Only records whose ``delivered`` is known (lockstep, emulator) are used. The distance is
    the record's ``d_m`` if present, else, in a run folder with two agents, the distance of
    their ``/state`` positions interpolated at the send time.
    """
    from onboard.logs.flightlog import read_agent_log

    path = Path(path)
    logs = [read_agent_log(p) for p in sorted(path.glob("*.mcap"))] if path.is_dir() else [
        read_agent_log(path)]
    tracks = {}
    for log in logs:
        states = log.topics.get("/state") or []
        if states:
            t = np.array([s["t"] for s in states], dtype=float)
            p = np.array([s["p"] for s in states], dtype=float)
            tracks[log.agent] = (t, p)
    out = []
    for log in logs:
        others = [a for a in tracks if a != log.agent]
        for rec in log.topics.get("/radio") or []:
            if rec.get("direction") != "tx" or not isinstance(rec.get("delivered"), bool):
                continue
            if "d_m" not in rec:
                if log.agent not in tracks or len(others) != 1:
                    raise TraceFormatError(
                        f"{log.path}: /radio record at t={rec.get('t')!r} has no d_m and the "
                        "run does not hold exactly two agents' /state to compute it")
                rec = {**rec, "d_m": _distance_at(float(rec["t"]), tracks[log.agent],
                                                   tracks[others[0]])}
            out.append(_record(rec, f"{log.path} /radio"))
    out.sort(key=lambda r: r.t)
    return out


def _distance_at(t: float, a: tuple[NDArray, NDArray], b: tuple[NDArray, NDArray]) -> float:
    pa = np.array([np.interp(t, a[0], a[1][:, i]) for i in range(3)])
    pb = np.array([np.interp(t, b[0], b[1][:, i]) for i in range(3)])
    return float(np.linalg.norm(pa - pb))


def read_traces(paths: Sequence[str | Path]) -> list[list[TraceRecord]]:
    """One record list per input: ``.jsonl`` files, run folders or ``.mcap`` logs."""
    out = []
    for p in map(Path, paths):
        if p.is_dir() or p.suffix == ".mcap":
            out.append(read_run_radio(p))
        else:
            out.append(read_trace(p))
    return out


def synthetic_trace(
    params: ChannelParams,
    d_m: NDArray | Sequence[float],
    v_rel_mps: float,
    dt_s: float,
    rng: np.random.Generator,
    rssi: bool = True,
    t0: float = 0.0,
) -> list[TraceRecord]:
    """A trace from the physical model itself: Rice fading with Jakes' one-step correlation.

    The scattered part is the AR(1) complex Gaussian process ``z_{k+1} = rho_c z_k +
    sqrt(1 - rho_c^2) w_k``, ``rho_c = J0(2 pi f_D dt)``: its one-step joint law is the one
    :func:`onboard.units.channel_model.ge_params_exact` integrates, so counting on a trace at fixed
    distance recovers that chain. A record is delivered iff ``|h| >= rho(d)``; its RSSI is
    ``P_r(d) + 20 log10 |h|``.

    Parameters
    ----------
    params : ChannelParams
    d_m : array_like, shape (n,)
        Distance of each record [m].
    v_rel_mps : float
        Relative speed [m/s] (Doppler).
    dt_s : float
        Record spacing [s].
    rng : numpy.random.Generator
    rssi : bool
        Include ``rssi_dbm`` on delivered records.
    t0 : float
        Time of the first record [s].
    """
    d = np.asarray(d_m, dtype=float)
    n = d.size
    k = params.rice_k
    mu, s = math.sqrt(k / (k + 1.0)), math.sqrt(1.0 / (2.0 * (k + 1.0)))
    rc = float(special.j0(2.0 * math.pi * doppler_hz(v_rel_mps, params.carrier_hz) * dt_s))
    w = s * (rng.standard_normal(n) + 1j * rng.standard_normal(n))
    z0 = s * complex(rng.standard_normal(), rng.standard_normal())
    z, _ = signal.lfilter([math.sqrt(1.0 - rc * rc)], [1.0, -rc], w, zi=[rc * z0])
    env = np.abs(mu + z)
    rho = rho_threshold(fade_margin_db(d, params))
    ok = env >= rho
    p_r = received_power_dbm(d, params)
    level = p_r + 20.0 * np.log10(env)
    return [TraceRecord(t0 + i * dt_s, float(d[i]), bool(ok[i]), None,
                        float(level[i]) if (rssi and ok[i]) else None) for i in range(n)]


# ---------------------------------------------------------------------------------------------
# Fits
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class GEFit:
    """Two-parameter Gilbert-Elliott fit by counting, per record interval.

    Attributes
    ----------
    p_gb, p_bg : float
        ``p = n_GB / n_G``, ``r = n_BG / n_B`` over consecutive record pairs.
    loss_rate : float
        Share of records lost.
    n_pairs_good, n_pairs_bad : int
        Pairs starting delivered / lost (the denominators).
    """

    p_gb: float
    p_bg: float
    loss_rate: float
    n_pairs_good: int
    n_pairs_bad: int

    @property
    def chain(self) -> GilbertElliott:
        s = self.p_gb + self.p_bg
        return GilbertElliott(self.p_gb, self.p_bg, self.p_gb / s if s > 0 else self.loss_rate)


@dataclass(frozen=True, slots=True)
class Gilbert3Fit:
    """Gilbert's three-parameter model: Good loses nothing, Bad loses with ``1 - h``.

    Attributes
    ----------
    p_gb, p_bg : float
        Transition probabilities per record interval.
    h : float
        Probability that a record gets through in Bad.
    a, b, c : float
        The statistics fitted: ``P(1)``, ``P(1|1)``, ``P(111) / (P(101) + P(111))``.
    """

    p_gb: float
    p_bg: float
    h: float
    a: float
    b: float
    c: float


def _pairs(lost: NDArray[np.bool_], segment: NDArray | None) -> tuple[NDArray, NDArray]:
    same = np.ones(lost.size - 1, dtype=bool) if segment is None else segment[1:] == segment[:-1]
    return lost[:-1][same], lost[1:][same]


def fit_ge_counting(lost: Sequence[bool] | NDArray, segment: NDArray | None = None) -> GEFit:
    """Count transitions of the loss sequence (``segment``: pairs across a change not counted).

    Raises
    ------
    ValueError
        Fewer than two records, or no pair starting in one of the states.
    """
    x = np.asarray(lost, dtype=bool)
    if x.size < 2:
        raise ValueError(f"need at least 2 records to count transitions, got {x.size}")
    a, b = _pairs(x, None if segment is None else np.asarray(segment))
    n_g, n_b = int(np.sum(~a)), int(np.sum(a))
    if n_g == 0 or n_b == 0:
        raise ValueError(f"the trace has {n_g} pairs starting delivered and {n_b} starting "
                         "lost: both are needed to fit a two-state chain")
    p = float(np.sum(~a & b)) / n_g
    r = float(np.sum(a & ~b)) / n_b
    return GEFit(p, r, float(x.mean()), n_g, n_b)


def fit_gilbert3(lost: Sequence[bool] | NDArray, segment: NDArray | None = None) -> Gilbert3Fit:
    """Gilbert's (1960) three-parameter fit.

    With ``a = P(1)``, ``b = P(1|1)``, ``c = P(111) / (P(101) + P(111))`` (1 = lost):
    ``1 - r = (a c - b^2) / (2 a c - b (a + c))``, ``h = 1 - b / (1 - r)``,
    ``p = a r / (1 - h - a)`` (from ``a = pi_B (1 - h)``, ``b = (1 - r)(1 - h)`` and
    ``c = (1 - r)^2 (1 - h) / ((1 - r)^2 + r p)``).

    Raises
    ------
    ValueError
        Too few bursts for the statistics, or statistics no Gilbert model produces.
    """
    x = np.asarray(lost, dtype=bool)
    seg = None if segment is None else np.asarray(segment)
    if x.size < 3:
        raise ValueError(f"need at least 3 records, got {x.size}")
    a = float(x.mean())
    first, second = _pairs(x, seg)
    n1 = int(first.sum())
    same3 = np.ones(x.size - 2, dtype=bool) if seg is None else (
        (seg[2:] == seg[1:-1]) & (seg[1:-1] == seg[:-2]))
    x0, x1, x2 = x[:-2][same3], x[1:-1][same3], x[2:][same3]
    n111 = int(np.sum(x0 & x1 & x2))
    n101 = int(np.sum(x0 & ~x1 & x2))
    if n1 == 0 or n111 + n101 == 0:
        raise ValueError("the trace has too few loss bursts for Gilbert's statistics")
    b = float(np.sum(first & second)) / n1
    c = n111 / (n111 + n101)
    den = 2.0 * a * c - b * (a + c)
    if den == 0.0:
        raise ValueError(f"Gilbert statistics degenerate (a={a:g}, b={b:g}, c={c:g})")
    one_minus_r = (a * c - b * b) / den
    r = 1.0 - one_minus_r
    h = 1.0 - b / one_minus_r if one_minus_r > 0 else math.nan
    p = a * r / (1.0 - h - a) if (1.0 - h - a) > 0 else math.nan
    if not all(math.isfinite(v) and 0.0 <= v <= 1.0 for v in (p, r, h)):
        raise ValueError(f"no Gilbert model fits a={a:g}, b={b:g}, c={c:g} "
                         f"(p={p:g}, r={r:g}, h={h:g})")
    return Gilbert3Fit(p, r, h, a, b, c)


@dataclass(frozen=True, slots=True)
class LinkFit:
    """Maximum-likelihood link budget: path loss and Rice factor.

    Attributes
    ----------
    path_loss_exponent, path_loss_excess_db, rice_k_db : float
        The fitted values (or the base values of those not fitted).
    fitted : tuple of str
        Which of them were fitted.
    n_records, n_rssi, n_lost : int
    neg_log_likelihood : float
        At the optimum.
    """

    path_loss_exponent: float
    path_loss_excess_db: float
    rice_k_db: float
    fitted: tuple[str, ...]
    n_records: int
    n_rssi: int
    n_lost: int
    neg_log_likelihood: float


_LINK_FIELDS = ("path_loss_exponent", "path_loss_excess_db", "rice_k_db")
_LINK_BOUNDS = {"path_loss_exponent": (1.5, 6.0), "path_loss_excess_db": (-20.0, 80.0),
                "rice_k_db": (-30.0, 30.0)}


def _link_nll(
    theta: dict[str, float], d: NDArray, lost: NDArray, rssi: NDArray, base: ChannelParams
) -> float:
    d0 = base.path_loss_ref_m
    fspl_d0 = 20.0 * math.log10(4.0 * math.pi * d0 * base.carrier_hz / SPEED_OF_LIGHT_MPS)
    pl = fspl_d0 + theta["path_loss_excess_db"] + 10.0 * theta["path_loss_exponent"] * np.log10(
        np.maximum(d, d0) / d0)
    p_r = base.tx_power_dbm - pl
    k = 10.0 ** (theta["rice_k_db"] / 10.0)
    rho = 10.0 ** ((base.sensitivity_dbm - p_r) / 20.0)
    cdf = special.chndtr(2.0 * (k + 1.0) * rho * rho, 2.0, 2.0 * k)
    tiny = 1e-300
    nll = -np.sum(np.log(np.maximum(cdf[lost], tiny)))
    has = ~lost & np.isfinite(rssi)
    nll -= np.sum(np.log(np.maximum(1.0 - cdf[~lost & ~np.isfinite(rssi)], tiny)))
    if np.any(has):
        env = 10.0 ** ((rssi[has] - p_r[has]) / 20.0)
        sigma = math.sqrt(1.0 / (2.0 * (k + 1.0)))
        # density of the RSSI in dB: Rice density of the envelope times d|h|/dRSSI
        logpdf = stats.rice.logpdf(env, math.sqrt(2.0 * k), scale=sigma)
        nll -= np.sum(np.maximum(logpdf, -700.0) + np.log(env * math.log(10.0) / 20.0))
    return float(nll)


def fit_link_budget(
    records: Sequence[TraceRecord], base: ChannelParams, fit: Sequence[str] | None = None
) -> LinkFit:
    """Fit path-loss exponent, excess loss and Rice factor by maximum likelihood.

    Parameters
    ----------
    records : sequence of TraceRecord
    base : ChannelParams
        Fixed parameters (transmit power, sensitivity, carrier, d0) and the starting point.
    fit : sequence of str, optional
        Which of ``path_loss_exponent``, ``path_loss_excess_db``, ``rice_k_db`` to fit.
        Default: all three when some records carry an RSSI, else ``rice_k_db`` only (from
        losses alone the level and the spread of the fading cannot be told apart), and none
        when there is no RSSI and no loss (or only losses): nothing is identifiable then.

    Notes
    -----
    Records are treated as independent (a pseudo-likelihood: correlated fading leaves the
    estimate consistent and widens its spread; space records by more than the coherence time
    for the tolerances of docs/channel.md).
    """
    if not records:
        raise ValueError("no records to fit")
    d = np.array([r.d_m for r in records])
    lost = np.array([not r.delivered for r in records])
    rssi = np.array([np.nan if r.rssi_dbm is None else r.rssi_dbm for r in records])
    n_rssi = int(np.isfinite(rssi).sum())
    n_lost = int(lost.sum())
    if fit is None:
        if n_rssi:
            fit = _LINK_FIELDS
        elif 0 < n_lost < len(records):
            fit = ("rice_k_db",)
        else:
            # All delivered (or all lost) and no RSSI: the likelihood is flat in every
            # parameter near the data; a "fit" would only report where the optimiser stopped.
            fit = ()
    fit = tuple(fit)
    for name in fit:
        if name not in _LINK_FIELDS:
            raise ValueError(f"cannot fit {name!r}; choose from {_LINK_FIELDS}")
    start = {name: float(getattr(base, name)) for name in _LINK_FIELDS}

    def nll(x: NDArray) -> float:
        theta = dict(start)
        theta.update(zip(fit, (float(v) for v in x), strict=True))
        return _link_nll(theta, d, lost, rssi, base)

    out = dict(start)
    if fit:
        res = optimize.minimize(nll, np.array([start[n] for n in fit]), method="Nelder-Mead",
                                bounds=[_LINK_BOUNDS[n] for n in fit],
                                options={"xatol": 1e-4, "fatol": 1e-6, "maxiter": 4000})
        out.update(zip(fit, (float(v) for v in res.x), strict=True))
        value = float(res.fun)
    else:
        value = nll(np.array([]))
    return LinkFit(out["path_loss_exponent"], out["path_loss_excess_db"], out["rice_k_db"],
                   fit, len(records), n_rssi, n_lost, value)


def distance_table(
    records: Sequence[TraceRecord], params: ChannelParams, bin_m: float = 50.0
) -> list[dict[str, Any]]:
    """Per distance bin: records, loss share, model ``pi_B`` at the bin centre, mean RSSI."""
    if not bin_m > 0:
        raise ValueError(f"bin_m must be > 0 m, got {bin_m!r}")
    d = np.array([r.d_m for r in records])
    lost = np.array([not r.delivered for r in records])
    rssi = np.array([np.nan if r.rssi_dbm is None else r.rssi_dbm for r in records])
    idx = np.floor(d / bin_m).astype(int)
    rows = []
    for i in np.unique(idx):
        m = idx == i
        centre = (i + 0.5) * bin_m
        rho = rho_threshold(float(fade_margin_db(centre, params)))
        rows.append({
            "d_lo_m": float(i * bin_m), "d_hi_m": float((i + 1) * bin_m), "n": int(m.sum()),
            "loss_rate": float(lost[m].mean()),
            "model_pi_b": float(pi_bad(params.rice_k, rho)),
            "mean_rssi_dbm": float(np.nanmean(rssi[m])) if np.isfinite(rssi[m]).any() else None,
        })
    return rows


@dataclass(frozen=True, slots=True)
class ChannelCalibration:
    """Result of :func:`calibrate_channel`.

    Attributes
    ----------
    params : ChannelParams
        The base parameters with the fitted link budget: what ``--out`` writes.
    link : LinkFit
    ge : GEFit or None
        Counting fit over consecutive records (None if the traces have no bursts).
    gilbert : Gilbert3Fit or None
    record_spacing_s : float
        Median spacing of consecutive records: the step of ``ge`` and ``gilbert``.
    bins : tuple of dict
        :func:`distance_table` with the fitted parameters.
    """

    params: ChannelParams
    link: LinkFit
    ge: GEFit | None
    gilbert: Gilbert3Fit | None
    record_spacing_s: float
    bins: tuple[dict[str, Any], ...]

    def report(self) -> dict[str, Any]:
        """JSON-ready summary."""
        def d(x: Any) -> Any:
            return None if x is None else {f: getattr(x, f) for f in x.__slots__}
        return {"link": d(self.link), "ge_counting": d(self.ge), "gilbert": d(self.gilbert),
                "record_spacing_s": self.record_spacing_s, "bins": list(self.bins)}


def calibrate_channel(
    traces: Sequence[Sequence[TraceRecord]],
    base: ChannelParams,
    *,
    max_gap_factor: float = 10.0,
    bin_m: float = 50.0,
    name: str | None = None,
) -> ChannelCalibration:
    """Fit the link budget and the loss process from one or more traces.

    Consecutive records of one trace closer than ``max_gap_factor`` times the median spacing
    form a segment; transitions are counted within segments only.
    """
    records = [r for tr in traces for r in tr]
    if not records:
        raise ValueError("the traces hold no records")
    link = fit_link_budget(records, base)
    params = base.replace(
        path_loss_exponent=link.path_loss_exponent,
        path_loss_excess_db=link.path_loss_excess_db, rice_k_db=link.rice_k_db,
        name=name or base.name,
        source=(f"giveway calibrate channel: {link.n_records} records ({link.n_rssi} with RSSI, "
                f"{link.n_lost} lost); fitted {', '.join(link.fitted) or 'nothing'}"),
    )
    lost_parts, seg_parts, spacings = [], [], []
    seg_id = 0
    for tr in traces:
        if len(tr) < 2:
            continue
        t = np.array([r.t for r in tr])
        dt = np.diff(t)
        spacings.append(dt)
        med = float(np.median(dt)) if dt.size else 0.0
        breaks = np.concatenate(([0], np.cumsum(dt > max_gap_factor * med)))
        seg_parts.append(seg_id + breaks)
        seg_id += int(breaks[-1]) + 1
        lost_parts.append(np.array([not r.delivered for r in tr]))
    ge = gilbert = None
    spacing = float(np.median(np.concatenate(spacings))) if spacings else math.nan
    if lost_parts:
        lost, seg = np.concatenate(lost_parts), np.concatenate(seg_parts)
        try:
            ge = fit_ge_counting(lost, seg)
        except ValueError:
            ge = None
        try:
            gilbert = fit_gilbert3(lost, seg)
        except ValueError:
            gilbert = None
    return ChannelCalibration(params, link, ge, gilbert, spacing,
                              tuple(distance_table(records, params, bin_m)))


# ---------------------------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------------------------


def add_cli(sub: argparse._SubParsersAction) -> None:
    """Add ``channel`` to the ``giveway calibrate`` kinds."""
    p = sub.add_parser(
        "channel", help="fit path loss, Rice K and Gilbert-Elliott statistics from packet traces",
        description=__doc__.split("\n\n")[0],
    )
    p.add_argument("logs", nargs="+", metavar="LOGS",
                   help="packet traces: .jsonl files (docs/channel.md), run folders or .mcap logs")
    p.add_argument("--out", required=True, help="channel file (TOML) to write")
    p.add_argument("--base", default=None,
                   help="channel name or file giving the fixed parameters (default: default)")
    p.add_argument("--name", default=None, help="name stored in the channel file")
    p.add_argument("--report", default=None, help="also write the fit report (JSON) here")
    p.add_argument("--bin-m", type=float, default=50.0, help="distance bin of the table [m]")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        base = load_channel(args.base)
        traces = read_traces(args.logs)
        cal = calibrate_channel(traces, base, bin_m=args.bin_m,
                                name=args.name or Path(args.out).stem)
    except (OSError, ValueError) as exc:
        print(f"giveway calibrate channel: {exc}", file=sys.stderr)
        return 1
    Path(args.out).write_text(cal.params.to_toml(), encoding="utf-8")
    if args.report:
        Path(args.report).write_text(json.dumps(cal.report(), indent=2, sort_keys=True) + "\n",
                                     encoding="utf-8")
    lk = cal.link
    print(f"{lk.n_records} records ({lk.n_rssi} with RSSI, {lk.n_lost} lost)")
    print(f"path loss exponent {lk.path_loss_exponent:.3f}, excess {lk.path_loss_excess_db:.2f} "
          f"dB, Rice K {lk.rice_k_db:.2f} dB (fitted: {', '.join(lk.fitted) or 'nothing'})")
    if not lk.fitted:
        print("no RSSI and no mixture of losses and deliveries: link budget kept from the base "
              "channel", file=sys.stderr)
    if cal.ge is not None:
        print(f"Gilbert-Elliott per {cal.record_spacing_s:.4g} s: p_GB {cal.ge.p_gb:.4g}, "
              f"p_BG {cal.ge.p_bg:.4g} (mean burst {1 / max(cal.ge.p_bg, 1e-300):.3g}), "
              f"loss {cal.ge.loss_rate:.4g}")
    if cal.gilbert is not None:
        g = cal.gilbert
        print(f"Gilbert 3-parameter: p {g.p_gb:.4g}, r {g.p_bg:.4g}, h {g.h:.4g}")
    print(f"wrote {args.out}")
    return 0
