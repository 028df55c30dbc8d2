"""``giveway mocap-forward``: motion-capture poses to the autopilot as ODOMETRY (shell).

A small companion service next to ``giveway onboard``: it reads one rigid body's poses
from a source (``onboard.mocap.sources``), converts them to the autopilot's local NED frame
(``onboard.mocap.frames``), sends the newest as ODOMETRY (MAV_FRAME_LOCAL_FRD, with
covariance) at ``--rate-hz``, and logs every pose with its latency to
``RUN/mocap/<agent>.mcap`` (topic ``/mocap``, docs/run-folder.md). With
``--tune-ev-delay`` it sets EKF2_EV_DELAY to the measured median latency once, before the
vehicle arms (PX4 reads it at boot: on real PX4 set it from the log instead, docs/deploy.md).

MAVLink identity: the vehicle's sysid, component 197 (MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY),
signed with the vehicle's key when one is given. All decisions are in
``onboard.mocap.forward``; this module owns the clock, the sockets and the log.
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
import time
from pathlib import Path

__all__ = ["add_cli", "run", "MOCAP_COMPID", "LOG_DIR"]

MOCAP_COMPID = 197  # MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY
LOG_DIR = "mocap"   # RUN/mocap/<agent>.mcap: not an agent log, so not in RUN/*.mcap
_TUNE_AFTER = 100   # poses measured before EKF2_EV_DELAY is set (2 s at 50 Hz)


def _floats3(text: str, what: str) -> tuple[float, float, float]:
    try:
        vals = tuple(float(x) for x in text.split(","))
    except ValueError:
        vals = ()
    if len(vals) != 3 or not all(math.isfinite(v) for v in vals):
        raise ValueError(f"{what}: expected 3 comma-separated finite numbers, got {text!r}")
    return vals


def add_cli(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "mocap-forward", help="forward motion-capture poses to the autopilot as ODOMETRY",
        description="Read one rigid body from a motion-capture source, convert it to the "
                    "autopilot's local NED frame and send ODOMETRY at a fixed rate; log every "
                    "pose's latency (docs/deploy.md, 'Motion capture'). Exit 2 on bad input.")
    p.add_argument("--source", required=True, metavar="URL",
                   help="mocap://SYSTEM/HOST (vicon, optitrack, qualisys, vrpn, ...; needs the "
                        "[mocap] extra) or emulated://HOST:PORT (the bench emulator)")
    p.add_argument("--body", required=True,
                   help="rigid body name (mocap://) or the vehicle's sysid (emulated://)")
    p.add_argument("--frame", default="z_up", metavar="AXES",
                   help="mocap axes as 3 letters of N/S/E/W/U/D for x, y, z, or z_up (ENU), "
                        "y_up (EUS: OptiTrack's default with x east), ned (default z_up)")
    p.add_argument("--home-ned", default="0,0,0", metavar="N,E,D",
                   help="the autopilot's home in the mocap frame's NED axes, m (subtracted)")
    p.add_argument("--autopilot", required=True, metavar="URL",
                   help="udpout://HOST:PORT, udp://[HOST]:PORT, tcp://HOST:PORT or "
                        "serial:///dev/DEVICE:BAUD (as the onboard config's autopilot.url)")
    p.add_argument("--sysid", type=int, required=True, help="the vehicle's MAVLink sysid")
    p.add_argument("--signing-key", default=None, metavar="FILE",
                   help="the vehicle's MAVLink 2 signing key (64 hex digits, mode 0600)")
    p.add_argument("--rate-hz", type=float, default=50.0,
                   help="ODOMETRY rate (PX4: 30-50, ArduPilot: >= 4; default 50)")
    p.add_argument("--pos-sigma-m", type=float, default=0.01,
                   help="position standard deviation in the covariance (default 0.01)")
    p.add_argument("--att-sigma-rad", type=float, default=0.02,
                   help="attitude standard deviation in the covariance (default 0.02)")
    p.add_argument("--source-latency-ms", type=float, default=0.0,
                   help="latency before the pose reaches this machine that the source does "
                        "not stamp (the mocap's own, from its SDK; default 0)")
    p.add_argument("--tune-ev-delay", action="store_true",
                   help="set EKF2_EV_DELAY to the measured median latency once, before arming")
    p.add_argument("--run-dir", type=Path, default=None, help="run folder for the /mocap log")
    p.add_argument("--agent", default="mocap", help="log name: RUN/mocap/AGENT.mcap")
    p.add_argument("--epoch", type=float, default=None, metavar="UNIX_S",
                   help="UNIX time of the mission's t = 0 (log time base; default: start)")
    p.add_argument("--duration", type=float, default=None,
                   help="stop after this many seconds of mission time (default: until SIGTERM)")
    p.set_defaults(func=run)


def _connection(url: str, sysid: int, key: bytes | None):
    """A pymavlink connection for an onboard-style autopilot URL, signed with ``key``."""
    import os

    os.environ["MAVLINK20"] = "1"  # ODOMETRY and signing are MAVLink 2 only
    from pymavlink import mavutil

    from onboard.config.urls import parse_link_url

    u = parse_link_url(url)
    if u.kind == "serial":
        conn = mavutil.mavlink_connection(u.device, baud=u.baud, source_system=sysid,
                                          source_component=MOCAP_COMPID, dialect="common")
    else:
        kind = {"udpin": "udpin", "udpout": "udpout", "tcp": "tcp"}[u.kind]
        conn = mavutil.mavlink_connection(f"{kind}:{u.host or '0.0.0.0'}:{u.port}",
                                          source_system=sysid, source_component=MOCAP_COMPID,
                                          dialect="common")
    if key is not None:
        from onboard.autopilot.signing import signing_timestamp

        conn.setup_signing(key, sign_outgoing=True, link_id=3,
                           initial_timestamp=signing_timestamp(time.time()))
    return conn


def _send(conn, pose, frame, args: argparse.Namespace) -> float:
    """Send ``pose`` as ODOMETRY (LOCAL_FRD pose of BODY_FRD, velocity unknown, estimator
    MOCAP); returns the UNIX time it left."""
    from onboard.mocap.forward import odometry_of

    o = odometry_of(pose, frame, args.pos_sigma_m, args.att_sigma_rad)
    nan = math.nan
    conn.mav.odometry_send(o.time_usec, 20, 12, *o.p_ned_m, list(o.q_ned_frd_wxyz),
                           nan, nan, nan, nan, nan, nan, list(o.pose_covariance),
                           [nan] * 21, o.reset_counter, 6, 100)
    return time.time()


def run(args: argparse.Namespace) -> int:
    from onboard.mocap.forward import LatencyWindow, RateGate, ev_delay_ms
    from onboard.mocap.frames import MocapFrame
    from onboard.mocap.sources import open_source

    try:
        if not 1 <= args.sysid <= 254:
            raise ValueError(f"--sysid must be in 1..254, got {args.sysid}")
        try:
            frame = MocapFrame(args.frame, _floats3(args.home_ned, "--home-ned"))
        except ValueError as exc:
            raise ValueError(f"--frame/--home-ned: {exc}") from None
        gate = RateGate(args.rate_hz)
        if not (0 < args.pos_sigma_m < 10 and 0 < args.att_sigma_rad < 3):
            raise ValueError("--pos-sigma-m must be in (0, 10) and --att-sigma-rad in (0, 3)")
        if not (math.isfinite(args.source_latency_ms) and 0 <= args.source_latency_ms <= 300):
            raise ValueError("--source-latency-ms must be in [0, 300]")
        key = None
        if args.signing_key:
            from onboard.config.keys import load_psk

            key = load_psk(args.signing_key)
        # The link first: pymavlink's import takes seconds, and a source opened before it
        # would queue that long a backlog of stale poses.
        conn = _connection(args.autopilot, args.sysid, key)
        source = open_source(args.source, args.body, time.time)
    except (ValueError, OSError, KeyError) as exc:
        print(f"giveway mocap-forward: {exc}", file=sys.stderr)
        return 2
    epoch = time.time() if args.epoch is None else float(args.epoch)
    logger = None
    if args.run_dir is not None:
        from onboard.logs.flightlog import RunLogger

        logger = RunLogger(Path(args.run_dir) / LOG_DIR, args.agent,
                           metadata={"source": args.source, "frame": args.frame,
                                     "rate_hz": repr(args.rate_hz)})
    stop = {"sig": None}

    def _on_signal(signum: int, _frame: object) -> None:
        stop["sig"] = signum

    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, _on_signal)
    extra_s = args.source_latency_ms / 1e3
    window = LatencyWindow()
    tuned = not args.tune_ev_delay
    sent = received = 0
    heard = streaming = False  # an autopilot message arrived / "streaming" was printed
    print(f"mocap-forward: {args.source} body {args.body} -> {args.autopilot} sysid "
          f"{args.sysid} at {args.rate_hz:g} Hz", flush=True)
    try:
        while stop["sig"] is None:
            if args.duration is not None and time.time() - epoch > args.duration:
                break
            poses = source.read(0.1)
            if poses:
                # Only the newest of a batch goes out: an older one is a worse estimate of now.
                gate, go = gate.due(poses[-1].t_rx_s)
                t_sent = math.nan
                if go:
                    t_sent = _send(conn, poses[-1], frame, args)
                    sent += 1
                    if heard and not streaming:
                        streaming = True  # sent after the vehicle was heard: it arrives
                        print("mocap-forward: streaming", flush=True)
            for n, pose in enumerate(poses):
                received += 1
                out = go and n == len(poses) - 1
                t_cap = pose.t_capture_s - extra_s
                latency = (t_sent if out else pose.t_rx_s) - t_cap
                if out:
                    window = window.add(latency)
                if logger is not None:
                    logger.log("/mocap", max(pose.t_rx_s - epoch, 0.0), {
                        "t_capture": t_cap - epoch, "t_rx": pose.t_rx_s - epoch,
                        "t_sent": (t_sent if out else math.nan) - epoch, "latency_s": latency,
                        "sent": out, "frame": pose.frame,
                        "p_ned_m": frame.position_ned_m(pose.p_mocap_m)})
            if not tuned and len(window.values_s) >= _TUNE_AFTER:
                tuned = True
                delay = ev_delay_ms(window)
                conn.mav.param_set_send(args.sysid, 1, b"EKF2_EV_DELAY", delay, 9)
                print(f"mocap-forward: EKF2_EV_DELAY = {delay:.1f} ms (median of "
                      f"{len(window.values_s)} latencies)", flush=True)
                if logger is not None:
                    logger.log("/mocap/tuning", max(time.time() - epoch, 0.0),
                               {"ev_delay_ms": delay, "p50_s": window.quantile(0.5),
                                "p99_s": window.quantile(0.99), "n": len(window.values_s)})
            # The telemetry the vehicle sends every peer is drained unparsed: decoding and
            # verifying ~300 signed messages a second would cost the companion a third of
            # a core for nothing. Reading it is what tells a listening link the address.
            while conn.recv():
                heard = True
    finally:
        source.close()
        conn.close()
        if logger is not None:
            logger.close()
    print(f"mocap-forward stopped received={received} sent={sent} "
          f"latency_p50_ms={1e3 * window.quantile(0.5):.1f} "
          f"latency_p99_ms={1e3 * window.quantile(0.99):.1f}", flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m onboard.mocap.service ARGS`` = ``giveway mocap-forward ARGS``, without
    importing every other subcommand (a companion service starts in a second, not ten)."""
    parser = argparse.ArgumentParser(prog="giveway")
    add_cli(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["mocap-forward", *(sys.argv[1:] if argv is None else argv)])
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
