"""PX4 ULog files of a flight, read (pyulog) and aligned in time to the run's log.

A ULog's clock is the autopilot's boot time, not the run's common time base: the offset is
found by cross-correlating the altitude histories (the ULog's ``vehicle_local_position``
against an agent's ``/state``), and the PX4 topics Flight Review plots are returned on the
run's time base for ``offboard.analysis.metrics`` to overlay in the report (``giveway analyze
--ulog``). ``pyulog`` is imported only when a ULog is read.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from onboard.logs.flightlog import AgentLog

__all__ = ["ULOG_TOPICS", "align_ulog", "estimate_time_offset"]

#: PX4 topics overlaid on the run (mavlink-vehicle.md: Flight Review's standard plots).
ULOG_TOPICS = ("vehicle_local_position", "vehicle_attitude", "vehicle_attitude_setpoint",
               "vehicle_rates_setpoint")
_ALIGN_GRID_S = 0.05  # 20 Hz: finer than the altitude dynamics the alignment uses


def estimate_time_offset(
    t_ref: np.ndarray, x_ref: np.ndarray, t_other: np.ndarray, x_other: np.ndarray,
    grid_s: float = _ALIGN_GRID_S, min_overlap: float = 0.5,
) -> tuple[float, float]:
    """Offset ``d`` [s] with ``t_ref = t_other + d``, by windowed cross-correlation.

    Both signals are resampled on a uniform grid of ``grid_s``; for every lag whose overlap
    covers at least ``min_overlap`` of the shorter signal, the Pearson correlation over the
    overlap is computed (cross terms by FFT, window sums by cumulative sums: O(N log N)),
    and the best lag wins. Returns ``(d, r)``; ``r`` near 0 means the signals share no
    shape (e.g. a constant altitude) and ``d`` is then only the offset of the starts.
    """
    a = np.interp(np.arange(t_ref[0], t_ref[-1], grid_s), t_ref, x_ref)
    b = np.interp(np.arange(t_other[0], t_other[-1], grid_s), t_other, x_other)
    start_offset = float(t_ref[0] - t_other[0])
    if len(a) < 3 or len(b) < 3:
        return start_offset, 0.0
    na, nb = len(a), len(b)
    lags = np.arange(-(nb - 1), na)  # a[n + lag] pairs with b[n]
    a_lo, a_hi = np.maximum(0, lags), np.minimum(na, nb + lags)
    b_lo, b_hi = np.maximum(0, -lags), np.minimum(nb, na - lags)
    n = (a_hi - a_lo).astype(float)
    ca, ca2 = np.concatenate([[0], np.cumsum(a)]), np.concatenate([[0], np.cumsum(a * a)])
    cb, cb2 = np.concatenate([[0], np.cumsum(b)]), np.concatenate([[0], np.cumsum(b * b)])
    sa, saa = ca[a_hi] - ca[a_lo], ca2[a_hi] - ca2[a_lo]
    sb, sbb = cb[b_hi] - cb[b_lo], cb2[b_hi] - cb2[b_lo]
    # Full cross-correlation sum_n a[n + lag] b[n] by FFT (scipy.signal would cost its
    # import, slower than the whole alignment): negative lags wrap to the end.
    size = 1 << (na + nb - 2).bit_length()
    c = np.fft.irfft(np.fft.rfft(a, size) * np.conj(np.fft.rfft(b, size)), size)
    sab = np.concatenate([c[size - (nb - 1):], c[:na]])
    with np.errstate(invalid="ignore", divide="ignore"):
        r = (sab - sa * sb / n) / np.sqrt((saa - sa**2 / n) * (sbb - sb**2 / n))
    r[(n < max(3.0, min_overlap * min(na, nb))) | ~np.isfinite(r)] = -np.inf
    k = int(np.argmax(r))
    if not np.isfinite(r[k]):
        return start_offset, 0.0
    return start_offset + float(lags[k]) * grid_s, float(r[k])


def align_ulog(path: str | Path, log: AgentLog | None, notes: list[str]) -> dict[str, Any]:
    """Read a PX4 ULog and align its clock to the run by the altitude history.

    The ULog's ``vehicle_local_position.z`` (NED, down) is matched against the agent's
    ``/state`` ``p[2]`` (ENU, up). Returns the offset, its correlation and the overlaid
    series (ULog topics on the run's time base, ENU positions, quaternions as logged).
    """
    from pyulog import ULog  # only when asked for

    path = Path(path)
    out: dict[str, Any] = {"path": str(path), "topics": [], "offset_s": None}
    try:
        ulog = ULog(str(path), list(ULOG_TOPICS))
    except Exception as exc:  # noqa: BLE001 - pyulog raises many types on a bad file
        notes.append(f"{path.name}: not a readable ULog ({type(exc).__name__}: {exc})")
        return out
    data = {d.name: d.data for d in ulog.data_list if d.multi_id == 0}
    out["topics"] = sorted(data)
    for name in ULOG_TOPICS:
        if name not in data:
            notes.append(f"{path.name}: ULog topic {name} missing")
    if "vehicle_local_position" not in data or log is None or not log.has("/state"):
        notes.append(f"{path.name}: cannot align (needs vehicle_local_position and /state)")
        return out
    lp = data["vehicle_local_position"]
    t_u = lp["timestamp"] * 1e-6
    t_s, p = log.column("/state", "t"), log.column("/state", "p")
    offset, corr = estimate_time_offset(t_s, p[:, 2], t_u, -lp["z"].astype(float))
    out |= {"offset_s": offset, "correlation": corr, "agent": log.agent}
    if corr < 0.5:
        notes.append(f"{path.name}: weak time alignment (correlation {corr:.2f})")
    series: dict[str, Any] = {
        # NED -> ENU: (x_e, y_n, z_u) = (y, x, -z)
        "position": {"t_s": t_u + offset,
                     "p_enu_m": np.column_stack([lp["y"], lp["x"], -lp["z"]]).astype(float)},
    }
    for name, fields in (("vehicle_attitude", "q"), ("vehicle_attitude_setpoint", "q_d")):
        if name in data and f"{fields}[0]" in data[name]:
            d = data[name]
            series[name] = {"t_s": d["timestamp"] * 1e-6 + offset,
                            "q_ned_frd": np.column_stack([d[f"{fields}[{i}]"] for i in range(4)])}
    out["series"] = series
    return out
