"""``giveway bench --position-source mocap``: the vehicles fly on emulated motion capture.

Each vehicle runs its emulated mocap (``giveway sim-bridge --mocap-to``, OptiTrack-style
Y-up frame, latency, noise, dropouts) and fuses external vision instead of the truth
(EKF2_EV_CTRL = 3, EKF2_HGT_REF = 3 vision); one ``giveway mocap-forward`` per vehicle reads
the poses, converts them to the vehicle's local NED frame and sends ODOMETRY, signed with the
vehicle's key, logging every pose in ``RUN/mocap/<agent>.mcap``. The forwarder listens on a
port of its own that the vehicle also sends to (``--mavlink-peer``, as PX4 SITL's second
MAVLink instance), so it starts with the vehicles and streams before the onboard arms.

The measured latency feeds the estimator: each forwarder sets EKF2_EV_DELAY to the median
latency it measured (``--tune-ev-delay``) before the onboard process arms, so the vehicle
fuses each pose at the time it was captured. What remains is the spread of the latency;
:func:`latency_summary` reports it as ``residual_lag_m = v_max * (p99 - p50)``, the position
error it can cause at the agent's speed cap, next to the vehicle's declared tracking bound,
which has to hold it (docs/bench.md).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

__all__ = ["POSITION_SOURCES", "MOCAP_FRAME", "mocap_ports", "mocap_vehicle_args",
           "wait_for_line", "forwarder_argv", "latency_summary", "STREAMING_PREFIX"]

POSITION_SOURCES = ("truth", "mocap")
MOCAP_FRAME = "y_up"  # what the emulator streams and the forwarders convert
MOCAP_VEHICLE_PARAMS = (("EKF2_EV_CTRL", 3), ("EKF2_HGT_REF", 3))
FORWARD_RATE_HZ = 50.0  # PX4's 30-50 Hz
STREAMING_PREFIX = "mocap-forward: streaming"


def mocap_ports(radio_base: int) -> tuple[tuple[int, int], tuple[int, int]]:
    """UDP ports after the 5 radio ports: the emulated mocap streams (stand-on, give-way)
    and the forwarders' MAVLink ports (stand-on, give-way)."""
    return (radio_base + 5, radio_base + 6), (radio_base + 7, radio_base + 8)


def mocap_vehicle_args(mocap_port: int, forwarder_port: int) -> list[str]:
    """What a bench vehicle adds in mocap mode: its emulator, EKF2's vision fusion and its
    forwarder as a second MAVLink peer."""
    params = [a for name, value in MOCAP_VEHICLE_PARAMS for a in ("--param", f"{name}={value}")]
    return ["--mocap-to", f"127.0.0.1:{mocap_port}", "--mocap-frame", MOCAP_FRAME,
            "--mavlink-peer", f"127.0.0.1:{forwarder_port}", *params]


def wait_for_line(path: Path, prefix: str, proc: Any, timeout_s: float = 60.0) -> str:
    """The first line of ``path`` (a child's log) starting with ``prefix``; RuntimeError if
    the child exits or ``timeout_s`` passes first."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.exists():
            for line in path.read_text(errors="replace").splitlines():
                if line.startswith(prefix):
                    return line
        if proc.poll() is not None:
            raise RuntimeError(f"{path.stem} exited with code {proc.returncode} before "
                               f"'{prefix}'; see {path}")
        time.sleep(0.1)
    raise RuntimeError(f"{path.stem} did not print '{prefix}' within {timeout_s:g} s; "
                       f"see {path}")


def forwarder_argv(*, mocap_port: int, forwarder_port: int, sysid: int, start_enu_m: Any,
                   signing_key: Path, run_dir: Path, role: str, epoch: float) -> list[str]:
    """``giveway mocap-forward`` of one vehicle (its home is its spawn point, in NED),
    listening on ``forwarder_port``, which the vehicle sends its telemetry to."""
    e, n = float(start_enu_m[0]), float(start_enu_m[1])
    return ["mocap-forward", "--source", f"emulated://127.0.0.1:{mocap_port}",
            "--body", str(sysid), "--frame", MOCAP_FRAME, f"--home-ned={n!r},{e!r},0",
            "--autopilot", f"udp://127.0.0.1:{forwarder_port}", "--sysid", str(sysid),
            "--signing-key", str(signing_key), "--rate-hz", f"{FORWARD_RATE_HZ:g}",
            "--tune-ev-delay", "--run-dir", str(run_dir), "--agent", role,
            "--epoch", repr(float(epoch))]


def latency_summary(run_dir: Path, scenario: Any) -> dict[str, Any]:
    """Per agent, from ``RUN/mocap/<agent>.mcap``: poses received and sent, latency
    quantiles (s), the EKF2_EV_DELAY the forwarder set (ms) and ``residual_lag_m``."""
    import numpy as np

    from onboard.config.vehicles import declared_tracking_bounds_m
    from onboard.logs.flightlog import read_agent_log
    from onboard.mocap.service import LOG_DIR

    out: dict[str, Any] = {}
    bounds = dict(zip(("stand_on", "give_way"), declared_tracking_bounds_m(scenario),
                      strict=True))
    for role, which in (("stand_on", "standon"), ("give_way", "giveway")):
        path = Path(run_dir) / LOG_DIR / f"{role}.mcap"
        if not path.exists():
            out[role] = {"missing": str(path)}
            continue
        log = read_agent_log(path)
        recs = log.records("/mocap") if log.has("/mocap") else []
        lat = np.array([r["latency_s"] for r in recs if r.get("sent")
                        and r.get("latency_s") is not None], dtype=float)
        tuning = log.records("/mocap/tuning") if log.has("/mocap/tuning") else []
        v_max = float(getattr(scenario, which).limits.v_max_mps)
        p50, p99 = (float(np.quantile(lat, q)) for q in (0.5, 0.99)) if lat.size else (
            float("nan"), float("nan"))
        out[role] = {
            "received": len(recs), "sent": int(lat.size),
            "latency_p50_s": p50, "latency_p99_s": p99,
            "latency_max_s": float(lat.max()) if lat.size else None,
            "ev_delay_ms": tuning[-1]["ev_delay_ms"] if tuning else None,
            "residual_lag_m": v_max * (p99 - p50) if lat.size else None,
            "tracking_bound_m": bounds[role],
        }
    return out
