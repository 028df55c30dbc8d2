"""``giveway sim-bridge``: the software quadrotor as a MAVLink 2 vehicle, PX4 or ArduCopter.

This is the socket shell around :class:`sim_bridge.px4.vehicle.Px4Vehicle`: it owns the UDP
socket, the wall clock, MAVLink 2 framing and signing, and the process lifetime; every
decision is in the pure core. See docs/sim-bridge.md for what a client sees.

Ports as PX4 SITL: the vehicle with sysid ``N`` sends to ``127.0.0.1:(14539 + N)`` (so
sysid 1 talks to 14540, where MAVSDK, pymavlink and ``giveway onboard`` listen) from an
ephemeral port, and answers whoever talks to it. ``--mavlink`` overrides:

* ``udpout:HOST:PORT`` / ``udpout://HOST:PORT``: send to HOST:PORT (the default form);
* ``udpin:HOST:PORT`` / ``udpin://HOST:PORT`` / ``udp://HOST:PORT``: bind HOST:PORT and
  talk to whoever sends to it.

``--personality ardupilot`` makes it an ArduCopter
(:class:`sim_bridge.ardupilot.vehicle.CopterVehicle`) listening as ArduPilot SITL does:
TCP 5760 (SERIAL0), 5762 and 5763, plus 10 per ``-I/--instance`` (default sysid - 1);
``tcpin:HOST:PORT`` listens on one port of one's choice.

A ``type = "diff_drive"`` vehicle file runs as a PX4 rover
(:class:`sim_bridge.rover.vehicle.RoverVehicle`, ``--personality px4_rover``, the default for
such a file) on the PX4 ports.

For tests and the bench, :func:`sim_bridge.vehicle_launcher.start_vehicle` (import it from
there) runs the vehicle as a real subprocess in a context manager
(``python -m sim_bridge.vehicle`` is ``giveway sim-bridge`` without the dispatcher).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import select
import signal
import socket
import sys
import time
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from onboard.autopilot.signing import signature_ok, signing_timestamp
from onboard.config.vehicles import DEFAULT_VEHICLE, load_vehicle
from sim_bridge.ardupilot.vehicle import CopterVehicle
from sim_bridge.gcs_mirror import GcsMirror, parse_gcs_url
from sim_bridge.mocap.emulator import MocapEmulatorConfig
from sim_bridge.mocap.sender import MocapSender
from sim_bridge.physics.quadrotor import (
    AttitudeCommand,
    Quadrotor,
    QuadState,
    RotorCommand,
    SensorNoise,
)
from sim_bridge.physics.wind import wind_model
from sim_bridge.px4.mavlink_io import GeoOrigin, split_frames, split_stream
from sim_bridge.px4.vehicle import UNSIGNED_ALLOWED_MSG_IDS, Px4Vehicle
from sim_bridge.vehicle_launcher import READY_PREFIX, default_url

__all__ = [
    "LinkSpec",
    "SITL_BASE_PORT",
    "sitl_link",
    "parse_mavlink_url",
    "LinkCounters",
    "MavlinkShell",
    "APPLIED_PREFIX",
    "applied_environment",
    "add_cli",
    "run",
    "main",
]

_TRUTH_RATE_HZ = 50.0
_MAX_PEERS = 8  # clients remembered; the oldest is forgotten first
_MAX_CATCH_UP_S = 0.1  # at most this much vehicle time per loop turn, so input is served
_MAX_DATAGRAMS_PER_TURN = 256
_RCVBUF_BYTES = 1 << 20
_MAX_LOGGED_ERRORS = 20  # handler errors written to stderr; all are counted
#: What a ``telemetry_freeze`` fault withholds: the vehicle's state streams (the onboard
#: filter's position and the attitude); heartbeats, acks and status still flow, as when a
#: host stall froze the estimator's output but not the link (issue 12).
FROZEN_TELEMETRY = frozenset({"LOCAL_POSITION_NED", "ATTITUDE_QUATERNION", "ATTITUDE",
                              "GLOBAL_POSITION_INT", "ODOMETRY"})


@dataclass(frozen=True, slots=True)
class LinkSpec:
    """A parsed ``--mavlink`` URL: ``mode`` "udpout" (send to host:port), "udpin" (bind) or
    "tcpin" (listen on ``port`` and ``extra_ports``, as ArduPilot SITL's SERIAL0..2)."""

    mode: str
    host: str
    port: int
    extra_ports: tuple[int, ...] = ()


SITL_BASE_PORT = 5760  # ArduPilot SITL: SERIAL0 tcp:5760, SERIAL1 5762, SERIAL2 5763
SITL_PORT_OFFSETS = (0, 2, 3)
SITL_INSTANCE_STRIDE = 10  # sim_vehicle.py -I N adds 10 * N to every port


def sitl_link(instance: int, host: str = "0.0.0.0") -> LinkSpec:
    """The TCP ports ArduPilot SITL instance ``instance`` (``-I N``) listens on."""
    if not 0 <= instance <= 500:
        raise ValueError(f"--instance must be in 0..500, got {instance}")
    ports = tuple(SITL_BASE_PORT + SITL_INSTANCE_STRIDE * instance + k for k in SITL_PORT_OFFSETS)
    return LinkSpec("tcpin", host, ports[0], ports[1:])


def parse_mavlink_url(url: str) -> LinkSpec:
    """Parse ``udpout:H:P``, ``udpin:H:P``, ``udp://H:P`` (= udpin), ``udpout://H:P``.

    Raises
    ------
    ValueError
        Unknown scheme, missing host for udpout, or a port outside 0..65535 (0 = any, udpin).
    """
    scheme, sep, rest = url.partition("://")
    if not sep:
        scheme, sep, rest = url.partition(":")
    if not sep or scheme not in ("udp", "udpin", "udpout", "tcpin"):
        raise ValueError(
            f"--mavlink {url!r}: expected udpout:HOST:PORT, udpin:HOST:PORT, udp://HOST:PORT "
            f"or tcpin:HOST:PORT"
        )
    host, _, port_text = rest.rpartition(":")
    try:
        port = int(port_text)
    except ValueError:
        raise ValueError(f"--mavlink {url!r}: port {port_text!r} is not an integer") from None
    mode = scheme if scheme in ("udpout", "tcpin") else "udpin"
    if not 0 <= port <= 65535 or (mode == "udpout" and port == 0):
        raise ValueError(f"--mavlink {url!r}: port must be in 1..65535, got {port}")
    if mode == "udpout" and not host:
        raise ValueError(f"--mavlink {url!r}: udpout needs a host")
    return LinkSpec(mode, host or "0.0.0.0", port)


@dataclass(slots=True)
class LinkCounters:
    """What arrived on the link (statistics of the shell, printed at exit)."""

    datagrams: int = 0
    frames: int = 0
    garbage_bytes: int = 0
    bad_frames: int = 0
    unsigned_rejected: int = 0
    bad_signatures: int = 0
    unknown_messages: int = 0
    handler_errors: int = 0
    sent: int = 0
    send_errors: int = 0


class MavlinkShell:
    """UDP + MAVLink 2 around a :class:`Px4Vehicle`, paced by an injected clock.

    Parameters
    ----------
    vehicle : Px4Vehicle
    link : LinkSpec
    signing_key : bytes or None
        32-byte MAVLink 2 key: outgoing frames are signed and incoming signatures checked.
    require_signing : bool
        Drop unsigned messages except HEARTBEAT, RADIO_STATUS, ADSB_VEHICLE, COLLISION (PX4).
    speed : float
        Vehicle seconds per wall second (> 0).
    truth_to : (host, port) or None
        Where to send true position/velocity datagrams at 50 Hz
        (``sim_bridge.radio.emulator.pack_truth``).
    clock : callable
        Monotonic wall clock (s); the shell is the only place that reads it.

    Nothing is opened in ``__init__``; :meth:`open` binds the socket.
    """

    def __init__(
        self,
        vehicle: Px4Vehicle,
        link: LinkSpec,
        signing_key: bytes | None = None,
        require_signing: bool = False,
        speed: float = 1.0,
        truth_to: tuple[str, int] | None = None,
        clock: Callable[[], float] = time.monotonic,
        frozen: Callable[[], bool] | None = None,
        mirror: GcsMirror | None = None,
        mocap: MocapSender | None = None,
        extra_peers: Sequence[tuple[str, int]] = (),
    ) -> None:
        if not (math.isfinite(speed) and 0.0 < speed <= 1000.0):
            raise ValueError(f"speed must be in (0, 1000], got {speed}")
        if signing_key is not None and len(signing_key) != 32:
            raise ValueError(f"signing key must be 32 bytes, got {len(signing_key)}")
        if require_signing and signing_key is None:
            raise ValueError("require_signing needs a signing key")
        self.vehicle = vehicle
        self.link = link
        self.speed = float(speed)
        self.truth_to = truth_to
        self.clock = clock
        self.counters = LinkCounters()
        self.mav = mavlink2.MAVLink(None, srcSystem=vehicle.sysid, srcComponent=1)
        if signing_key is not None:
            sg = self.mav.signing
            sg.secret_key = signing_key
            sg.sign_outgoing = True
            sg.link_id = 0
            sg.timestamp = signing_timestamp(time.time())
            if require_signing:
                sg.allow_unsigned_callback = _allow_unsigned_px4
            else:
                sg.allow_unsigned_callback = _allow_any
        self.peers: OrderedDict[tuple[str, int], None] = OrderedDict()
        self.sock: socket.socket | None = None
        self.listeners: list[socket.socket] = []
        self.streams: dict[socket.socket, bytearray] = {}  # TCP clients and their unread bytes
        self.truth_sock: socket.socket | None = None
        self._pack_truth: Callable | None = None
        self._next_truth_s = 0.0
        self._wall0 = 0.0
        # telemetry_freeze (onboard.config.faults): True while the state streams are withheld.
        self._frozen = frozen
        self.withheld = 0
        self.mirror = mirror  # ground-station copy of every frame sent (sim_bridge.gcs_mirror)
        self.mocap = mocap  # the bench's emulated motion capture (--mocap-to)
        self.extra_peers = tuple(extra_peers)  # --mavlink-peer: more udpout destinations

    # --- lifetime -----------------------------------------------------------------------------
    def open(self) -> tuple[str, int]:
        """Bind the socket(s); returns the local address. ``OSError`` if the port is taken."""
        if self.mirror is not None:
            self.mirror.open()
        if self.link.mode == "tcpin":
            return self._open_tcp()
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        # A large receive buffer rides out bursts while a control period runs (the kernel
        # caps it at net.core.rmem_max).
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, _RCVBUF_BYTES)
        if self.link.mode == "udpin":
            sock.bind((self.link.host, self.link.port))
        else:
            sock.bind(("0.0.0.0" if self.link.host not in ("127.0.0.1", "localhost")
                       else "127.0.0.1", 0))
            self.peers[(self.link.host, self.link.port)] = None
        for peer in self.extra_peers:
            self.peers[peer] = None
        sock.setblocking(False)
        self.sock = sock
        if self.truth_to is not None:
            from sim_bridge.radio.emulator import pack_truth

            self._pack_truth = pack_truth
            self.truth_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._wall0 = self.clock()
        if self.mocap is not None:
            self.mocap.open()
        return sock.getsockname()

    def _open_tcp(self) -> tuple[str, int]:
        for port in (self.link.port, *self.link.extra_ports):
            lsock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            lsock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                lsock.bind((self.link.host, port))
                lsock.listen(4)
            except OSError:
                lsock.close()
                for other in self.listeners:
                    other.close()
                self.listeners = []
                raise
            lsock.setblocking(False)
            self.listeners.append(lsock)
        self._wall0 = self.clock()
        return self.listeners[0].getsockname()

    def _drop_stream(self, conn: socket.socket) -> None:
        self.streams.pop(conn, None)
        conn.close()

    def close(self) -> None:
        """Say goodbye on the link and close the sockets (idempotent)."""
        if self.sock is not None or self.streams:
            self._send([self.vehicle.goodbye(), self.vehicle.build("HEARTBEAT")])
        for conn in list(self.streams):
            self._drop_stream(conn)
        for lsock in self.listeners:
            lsock.close()
        self.listeners = []
        if self.sock is not None:
            self.sock.close()
            self.sock = None
        if self.truth_sock is not None:
            self.truth_sock.close()
            self.truth_sock = None
        if self.mirror is not None:
            self.mirror.close()
        if self.mocap is not None:
            self.mocap.close()

    # --- bytes --------------------------------------------------------------------------------
    def _send(self, msgs: Sequence[mavlink2.MAVLink_message]) -> None:
        if not msgs or (self.sock is None and not self.streams):
            return
        if self._frozen is not None and self._frozen():
            kept = [m for m in msgs if m.get_type() not in FROZEN_TELEMETRY]
            self.withheld += len(msgs) - len(kept)
            msgs = kept
        for msg in msgs:
            buf = msg.pack(self.mav)
            self.mav.seq = (self.mav.seq + 1) % 256
            if self.mirror is not None:
                self.mirror.send(buf)
            for conn in list(self.streams):
                try:
                    conn.send(buf)  # a full send buffer drops this message, as a UART would
                    self.counters.sent += 1
                except BlockingIOError:
                    self.counters.send_errors += 1
                except OSError:
                    self._drop_stream(conn)
            for peer in self.peers:
                try:
                    self.sock.sendto(buf, peer)
                    self.counters.sent += 1
                except OSError:
                    # Nobody listening yet (ICMP port unreachable) is normal before a client.
                    self.counters.send_errors += 1

    def handle_datagram(self, data: bytes, addr: tuple[str, int]) -> None:
        """Decode one datagram, feed its messages to the vehicle, send the replies."""
        self.counters.datagrams += 1
        frames, skipped = split_frames(data)
        self._handle_frames(frames, skipped, addr)

    def handle_stream(self, conn: socket.socket, data: bytes) -> None:
        """Feed bytes read from TCP client ``conn``; a frame cut by the read waits for the rest."""
        buf = self.streams[conn]
        buf += data
        frames, skipped, tail = split_stream(bytes(buf))
        del buf[:tail]
        self._handle_frames(frames, skipped, None)

    def _handle_frames(self, frames: list[bytearray], skipped: int,
                       addr: tuple[str, int] | None) -> None:
        """Decode frames, feed their messages to the vehicle, send the replies; ``addr``
        is the UDP sender to remember as a peer (None on TCP: every client is one)."""
        c = self.counters
        c.garbage_bytes += skipped
        t = self.vehicle.t_s
        valid = False
        key = self.mav.signing.secret_key
        for frame in frames:
            c.frames += 1
            signed = frame[0] == 0xFD and frame[2] & 0x01
            if signed and key is not None and not signature_ok(key, frame):
                # Checked before pymavlink sees it: pymavlink records a frame's timestamp
                # before verifying its signature, so a forged frame with a future timestamp
                # would make every genuine frame after it look like a replay.
                c.bad_signatures += 1
                continue
            try:
                msg = self.mav.decode(frame)
            except mavlink2.MAVError as exc:
                if "signature" in str(exc):
                    c.unsigned_rejected += 1
                else:
                    c.bad_frames += 1
                continue
            except Exception:  # noqa: BLE001 - a hostile frame must never stop the vehicle
                c.bad_frames += 1
                continue
            if isinstance(msg, mavlink2.MAVLink_unknown):
                c.unknown_messages += 1
                continue
            if signed and key is not None and not msg._signed:
                # A correct signature pymavlink refused (old timestamp: a replay) would
                # otherwise pass through the unsigned-allowed callback.
                c.bad_signatures += 1
                continue
            valid = True
            try:
                replies = self.vehicle.receive(msg, t)
            except Exception as exc:  # noqa: BLE001 - same: count it, keep flying
                c.handler_errors += 1
                if c.handler_errors <= _MAX_LOGGED_ERRORS:
                    print(f"sim-bridge: error handling {msg.get_type()}: {exc!r}",
                          file=sys.stderr, flush=True)
                continue
            if addr is not None and addr not in self.peers:
                self.peers[addr] = None
                while len(self.peers) > _MAX_PEERS:
                    self.peers.popitem(last=False)
            self._send(replies)
        if valid and addr is not None and addr in self.peers:
            self.peers.move_to_end(addr)

    def _send_truth(self) -> None:
        v = self.vehicle
        if self.truth_sock is None or v.t_s < self._next_truth_s:
            return
        self._next_truth_s = v.t_s + 1.0 / _TRUTH_RATE_HZ
        try:
            data = self._pack_truth(v.sysid, v.t_s, v.state.p_m, v.state.v_mps)
            self.truth_sock.sendto(data, self.truth_to)
        except OSError:
            self.counters.send_errors += 1

    # --- the loop -----------------------------------------------------------------------------
    def vehicle_time_now(self) -> float:
        """Vehicle time the wall clock asks for (s)."""
        return (self.clock() - self._wall0) * self.speed

    def turn(self) -> None:
        """One loop turn: catch the vehicle up with the wall clock, then serve the socket
        until the next control period is due."""
        v = self.vehicle
        target = min(self.vehicle_time_now(), v.t_s + _MAX_CATCH_UP_S)
        while v.next_step_time() <= target + 1e-12:
            self._send(v.control_step())
            self._send_truth()
            if self.mocap is not None:
                self.mocap.step(v.t_s, v.state.p_m, v.state.q_wxyz)
            if v.vision is not None and self.sock is not None and v.next_step_time() <= target:
                # Catching up on a loaded host: poses are fused when they came, not at the
                # end of up to 0.1 s of vehicle time (they would be that much older than
                # EKF2_EV_DELAY says, and the estimate would lag the truth).
                self._read_datagrams()
        wait = (v.next_step_time() / self.speed + self._wall0) - self.clock()
        if self.mirror is not None:
            self.mirror.drain()
        if self.listeners:
            self._serve_tcp(max(0.0, wait))
            return
        ready, _, _ = select.select([self.sock], [], [], max(0.0, wait))
        if ready:
            self._read_datagrams()

    def _read_datagrams(self) -> None:
        """Handle the datagrams waiting on the UDP socket (at most a turn's worth)."""
        for _ in range(_MAX_DATAGRAMS_PER_TURN):
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                # Linux reports an earlier ICMP "port unreachable" on the next recvfrom.
                continue
            self.handle_datagram(data, addr)

    def _serve_tcp(self, wait_s: float) -> None:
        ready, _, _ = select.select([*self.listeners, *self.streams], [], [], wait_s)
        for sock in ready:
            if sock in self.listeners:
                try:
                    conn, _ = sock.accept()
                except OSError:
                    continue
                conn.setblocking(False)
                conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                self.streams[conn] = bytearray()
                continue
            try:
                data = sock.recv(65536)
            except (BlockingIOError, InterruptedError):
                continue
            except OSError:
                data = b""
            if not data:
                self._drop_stream(sock)  # the client hung up
                continue
            self.handle_stream(sock, data)

    def serve(self, should_stop: Callable[[], bool]) -> None:
        """Run turns until ``should_stop()``."""
        while not should_stop():
            self.turn()


def _allow_unsigned_px4(_mav: object, msg_id: int) -> bool:
    return msg_id in UNSIGNED_ALLOWED_MSG_IDS


def _allow_any(_mav: object, _msg_id: int) -> bool:
    return True


# --- command line -----------------------------------------------------------------------------
def _floats(text: str, n: int, what: str) -> tuple[float, ...]:
    try:
        values = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{what}: expected {n} comma-separated numbers") from None
    if len(values) != n or not all(math.isfinite(x) for x in values):
        raise argparse.ArgumentTypeError(f"{what}: expected {n} finite comma-separated numbers")
    return values


def _param(text: str) -> tuple[str, float]:
    name, eq, value = text.partition("=")
    try:
        number = float(value)
    except ValueError:
        number = math.nan
    if not eq or not name.strip() or not math.isfinite(number):
        raise argparse.ArgumentTypeError(f"--param: expected NAME=NUMBER, got {text!r}")
    return name.strip(), number


def _host_port(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT with port 1..65535, got {text!r}")
    return host, int(port)


APPLIED_PREFIX = "sim-bridge applied"  # second stdout line: the environment in use


def applied_environment(vehicle: Px4Vehicle) -> dict[str, object]:
    """Wind, gusts, telemetry noise and physics rate as the vehicle's objects hold them."""
    wind = vehicle.quad.wind
    mean = getattr(wind, "mean_mps", getattr(wind, "velocity_mps", np.zeros(3)))
    sigma = getattr(wind, "sigma_mps", np.zeros(3))
    noise = vehicle.noise
    return {
        "wind_model": None if wind is None else type(wind).__name__,
        "wind_mean_mps": [float(x) for x in mean],
        "gust_sigma_mps": [float(x) for x in sigma],
        "wind_drag_n_per_mps": None if wind is None else float(wind.drag_n_per_mps),
        "wind_seed": getattr(wind, "seed", None),
        "pos_noise_m": 0.0 if noise is None else noise.pos_sigma_m,
        "vel_noise_mps": 0.0 if noise is None else noise.vel_sigma_mps,
        "physics_hz": 1.0 / vehicle.quad.dt_s,
        "geofence_box_enu_m": None if getattr(vehicle, "fence_box_enu_m", None) is None
        else [list(c) for c in vehicle.fence_box_enu_m],
    }


def add_cli(subparsers: argparse._SubParsersAction) -> None:
    """Add ``giveway sim-bridge``."""
    p = subparsers.add_parser(
        "sim-bridge",
        help="run a software quadrotor (PX4 or ArduCopter personality) or ground robot (PX4 "
             "rover) as a MAVLink vehicle",
        description=(
            "A MAVLink 2 vehicle with a PX4 (default) or ArduCopter personality around the "
            "software quadrotor, in real time (or --speed X). PX4: sends to "
            "127.0.0.1:(14539+SYSID) like PX4 SITL and answers whoever talks to it. ArduPilot: "
            "listens on tcp:5760/5762/5763 + 10*INSTANCE like ArduPilot SITL. "
            "Stop with Ctrl-C / SIGTERM."
        ),
    )
    p.add_argument("--sysid", type=int, required=True, help="MAVLink system id, 1..254")
    p.add_argument("--personality", choices=PERSONALITIES, default=None,
                   help="autopilot the vehicle behaves as: px4, ardupilot (ArduCopter) or "
                        "px4_rover (PX4 rover offboard); default by the vehicle file's type "
                        "(px4 for a quadrotor, px4_rover for a diff_drive robot)")
    p.add_argument("-I", "--instance", type=int, default=None, metavar="N",
                   help="ArduPilot SITL instance: listen on tcp 5760/5762/5763 + 10*N "
                        "(default SYSID-1, so sysid 1 is on 5760); ignored with --mavlink")
    p.add_argument("--vehicle", default=DEFAULT_VEHICLE,
                   help="vehicle file: px4_sih_quad (default), crazyflie or a TOML path")
    p.add_argument("--mavlink", default=None, metavar="URL",
                   help="udpout:HOST:PORT (px4 default udpout:127.0.0.1:14539+SYSID), "
                        "udpin:HOST:PORT, udp://HOST:PORT or tcpin:HOST:PORT (ardupilot "
                        "default: tcpin on the SITL ports of --instance)")
    p.add_argument("--home", default="47.397742,8.545594,488.0", metavar="LAT,LON,ALT",
                   help="geodetic position (deg, deg, m AMSL) of the vehicle's home/local origin "
                        "(default PX4 SITL's Zurich home)")
    p.add_argument("--spawn-enu", default="0,0", metavar="E,N",
                   help="home in the shared world ENU frame, m (for --truth-to and multi-vehicle "
                        "benches; the onboard's autopilot.origin_enu_m)")
    p.add_argument("--spawn-yaw-deg", type=float, default=0.0, metavar="DEG",
                   help="px4_rover: heading at power-on, degrees ENU (from east, counter-"
                        "clockwise; default 0)")
    p.add_argument("--geofence-box", default=None, metavar="E0,N0,U0,E1,N1,U1",
                   help="px4, px4_rover: inclusion fence, the box from (E0,N0,U0) to "
                        "(E1,N1,U1) in the "
                        "world ENU frame of --spawn-enu, m (a scenario's flight volume); "
                        "leaving it triggers GF_ACTION (default 2: HOLD)")
    p.add_argument("--signing-key", default=None, metavar="FILE",
                   help="32-byte MAVLink 2 signing key file (64 hex digits, mode 0600)")
    p.add_argument("--require-signing", action="store_true",
                   help="ignore unsigned messages except HEARTBEAT/RADIO_STATUS/ADSB/COLLISION")
    p.add_argument("--param", action="append", default=[], type=_param, metavar="NAME=VALUE",
                   help="set a parameter of the personality before flight (repeatable), e.g. "
                        "COM_OF_LOSS_T=0.5 (px4) or GUID_OPTIONS=8 (ardupilot)")
    p.add_argument("--gcs", default=None, metavar="udpout:HOST:PORT",
                   help="mirror every frame sent to a ground station's UDP port too "
                        "(QGroundControl 14550; watch-only: what it sends is dropped)")
    p.add_argument("--truth-to", default=None, type=_host_port, metavar="HOST:PORT",
                   help="send true position/velocity at 50 Hz (radio emulator's truth datagrams)")
    p.add_argument("--speed", type=float, default=1.0,
                   help="vehicle seconds per wall second, (0, 1000] (default 1)")
    p.add_argument("--wind-mps", default=None, metavar="E,N,U",
                   help="steady wind, m/s ENU (a scenario's wind.mean_mps); default none")
    p.add_argument("--gust-std-mps", type=float, default=0.0,
                   help="Dryden-like turbulence standard deviation per horizontal axis, m/s "
                        "(a scenario's wind.gust_std_mps; vertical gets half)")
    p.add_argument("--wind-drag", type=float, default=None, metavar="N_PER_MPS",
                   help="linear drag on the airspeed, N/(m/s) (default: the vehicle file's "
                        "mean drag_n_per_mps)")
    p.add_argument("--pos-noise-m", type=float, default=0.0,
                   help="white noise sigma on reported positions, m (default 0: truth)")
    p.add_argument("--vel-noise-mps", type=float, default=0.0,
                   help="white noise sigma on reported velocities, m/s (default 0: truth)")
    p.add_argument("--seed", type=int, default=0,
                   help="seed of the turbulence and the telemetry noise (default 0)")
    p.add_argument("--mavlink-peer", action="append", default=[], type=_host_port,
                   metavar="HOST:PORT",
                   help="also send to HOST:PORT from the start (repeatable), as PX4 SITL's "
                        "second MAVLink instance: a companion service such as giveway "
                        "mocap-forward listening there finds the vehicle by its telemetry")
    add_mocap_cli(p)
    p.add_argument("--fault", action="append", default=[], metavar="SPEC",
                   help="bench fault injection (docs/faults.md): telemetry_freeze or "
                        "tracking_disturbance specs of this vehicle, on the mission time of "
                        "--epoch")
    p.add_argument("--epoch", type=float, default=None, metavar="UNIX_S",
                   help="UNIX time of the mission start t = 0 (needed with --fault)")
    p.add_argument("--push-toward", default=None, metavar="E,N",
                   help="horizontal direction of tracking_disturbance pushes (ENU, m)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run the vehicle until SIGINT/SIGTERM; exit code 0 on a clean stop, 2 on bad arguments."""
    try:
        if not 1 <= args.sysid <= 254:
            raise ValueError(f"--sysid must be in 1..254, got {args.sysid}")
        lat, lon, alt = _floats(args.home, 3, "--home")
        east, north = _floats(args.spawn_enu, 2, "--spawn-enu")
        if args.mavlink:
            link = parse_mavlink_url(args.mavlink)
        elif args.personality == "ardupilot":
            link = sitl_link(args.sysid - 1 if args.instance is None else args.instance)
        else:
            link = parse_mavlink_url(default_url(args.sysid))
        key = None
        if args.signing_key:
            from onboard.config.keys import load_psk

            key = load_psk(args.signing_key)
        params = load_vehicle(args.vehicle)
        personality = resolve_personality(args.personality, params, args.vehicle)
        args.personality = personality
        boot_unix_s = time.time()
        if personality == "px4_rover":
            vehicle, faults, frozen = _rover_vehicle(args, params, GeoOrigin(lat, lon, alt),
                                                     (east, north), boot_unix_s)
        else:
            vehicle, faults, frozen = _quad_vehicle(args, params, GeoOrigin(lat, lon, alt),
                                                    (east, north), boot_unix_s)
        for name, value in args.param:
            try:
                vehicle.set_param(name, value)
            except KeyError as exc:
                raise ValueError(f"--param {name}: {exc.args[0]}") from None
        if args.geofence_box:
            if args.personality == "ardupilot":
                raise ValueError("--geofence-box: the ardupilot personality has no fence")
            box = _floats(args.geofence_box, 6, "--geofence-box")
            try:
                vehicle.set_fence_box(box[:3], box[3:])
            except ValueError as exc:
                raise ValueError(f"--geofence-box: {exc}") from None
        mirror = GcsMirror(parse_gcs_url(args.gcs)) if args.gcs else None
        shell = MavlinkShell(vehicle, link, key, args.require_signing, args.speed, args.truth_to,
                             frozen=frozen, mirror=mirror, mocap=mocap_sender(args),
                             extra_peers=args.mavlink_peer)
    except (ValueError, OSError, argparse.ArgumentTypeError) as exc:
        print(f"giveway sim-bridge: {exc}", file=sys.stderr)
        return 2
    return _serve(args, vehicle, link, shell, faults, params)


def _quad_vehicle(args: argparse.Namespace, params: object, origin: GeoOrigin,
                  spawn: tuple[float, float], boot_unix_s: float) -> tuple[Px4Vehicle, list,
                                                                            object]:
    """The quadrotor of ``params`` with the PX4 or ArduCopter personality, in its wind."""
    wind = wind_model(
        _floats(args.wind_mps, 3, "--wind-mps") if args.wind_mps else (0.0, 0.0, 0.0),
        args.gust_std_mps, args.seed,
        float(np.mean(params.drag_n_per_mps)) if args.wind_drag is None else args.wind_drag,
    )
    faults, frozen, wind = _vehicle_faults(args, params, wind, boot_unix_s)
    noise = None
    if args.pos_noise_m or args.vel_noise_mps:
        noise = SensorNoise(args.pos_noise_m, args.vel_noise_mps)
    kind = CopterVehicle if args.personality == "ardupilot" else Px4Vehicle
    quad = Quadrotor(params, wind=wind)
    # The physics kernels compiled (a fresh install) or loaded now, on a throwaway state,
    # with both command types: not in the first steps the autopilot owes its clients.
    rest = QuadState.hover_at(np.array([0.0, 0.0, 1.0]), params)
    quad.step(rest, RotorCommand(rest.rotor_radps), 0.0)
    quad.step(rest, AttitudeCommand(rest.q_wxyz, 0.5), 0.0)
    vehicle = kind(args.sysid, params, origin, spawn, unix_time_at_boot_s=boot_unix_s,
                   quadrotor=quad, noise=noise,
                   rng=np.random.default_rng([args.seed, args.sysid]))
    return vehicle, faults, frozen


def _serve(args: argparse.Namespace, vehicle: Px4Vehicle, link: LinkSpec,
           shell: MavlinkShell, faults: list, params: object) -> int:
    """Open the link and serve ``vehicle`` until SIGINT/SIGTERM (exit 0; 2 for a port
    that cannot be opened)."""
    stop = {"signal": None}

    def _on_signal(signum: int, _frame: object) -> None:
        stop["signal"] = signum

    # The handlers stay installed until exit: a second Ctrl-C during shutdown must not kill
    # the process between the goodbye and the socket close.
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, _on_signal)
    try:
        try:
            host, port = shell.open()
        except OSError as exc:
            ports = ",".join(str(x) for x in (link.port, *link.extra_ports))
            print(f"giveway sim-bridge: cannot open {link.mode} {link.host}:{ports}: {exc}",
                  file=sys.stderr)
            return 2
        print(f"{READY_PREFIX} sysid={vehicle.sysid} local={host}:{port} "
              f"mode={link.mode} remote={link.host}:{link.port} vehicle={params.name} "
              f"personality={args.personality}"
              + (f" ports={','.join(str(x) for x in (port, *link.extra_ports))}"
                 if link.mode == "tcpin" else "")
              + (f" gcs={args.gcs}" if args.gcs else ""),
              flush=True)
        # Read back from the objects the physics and telemetry use, so a launcher (the
        # bench) can check what was applied rather than what it asked for.
        print(f"{APPLIED_PREFIX} {json.dumps(applied_environment(vehicle))}", flush=True)
        shell.serve(lambda: stop["signal"] is not None)
    finally:
        shell.close()
    counts = dataclasses.asdict(shell.counters) | dataclasses.asdict(vehicle.counters)
    if faults:
        counts["telemetry_withheld"] = shell.withheld
    mirror, mocap = shell.mirror, shell.mocap
    if mirror is not None:
        counts.update(gcs_sent=mirror.sent, gcs_ignored_in=mirror.ignored_in)
    if mocap is not None:
        counts |= {"mocap_captured": mocap.state.captured, "mocap_dropped": mocap.state.dropped,
                   "mocap_sent": mocap.sent}
    print("sim-bridge stopped " + " ".join(f"{k}={v}" for k, v in counts.items()), flush=True)
    return 0


def add_mocap_cli(p: argparse.ArgumentParser) -> None:
    """The emulated motion capture's flags (``sim_bridge.mocap``, docs/sim-bridge.md)."""
    d = MocapEmulatorConfig()
    p.add_argument("--mocap-to", default=None, type=_host_port, metavar="HOST:PORT",
                   help="emulate a motion-capture system: send this vehicle's poses there "
                        "(giveway mocap-forward --source emulated://HOST:PORT)")
    p.add_argument("--mocap-rate-hz", type=float, default=d.rate_hz,
                   help=f"capture rate (default {d.rate_hz:g})")
    p.add_argument("--mocap-latency-ms", type=float, default=1e3 * d.latency_mean_s,
                   help=f"mean capture-to-delivery latency (default {1e3 * d.latency_mean_s:g})")
    p.add_argument("--mocap-jitter-ms", type=float, default=1e3 * d.latency_jitter_s,
                   help=f"latency standard deviation (default {1e3 * d.latency_jitter_s:g})")
    p.add_argument("--mocap-noise-m", type=float, default=d.pos_noise_m,
                   help=f"position noise sigma per axis (default {d.pos_noise_m:g})")
    p.add_argument("--mocap-dropout", type=float, default=d.dropout,
                   help=f"long-run fraction of lost frames (default {d.dropout:g})")
    p.add_argument("--mocap-frame", default=d.frame.axes, metavar="AXES",
                   help="mocap axes: 3 letters of N/S/E/W/U/D for x, y, z, or z_up, y_up, ned "
                        f"(default {d.frame.axes}: OptiTrack's Y-up with x east)")


def mocap_sender(args: argparse.Namespace) -> MocapSender | None:
    """The emulated mocap of ``--mocap-to`` (None without it); ValueError names the flag."""
    if args.mocap_to is None:
        return None
    from onboard.mocap.frames import MocapFrame

    try:
        frame = MocapFrame(args.mocap_frame)
    except ValueError as exc:
        raise ValueError(f"--mocap-frame: {exc}") from None
    cfg = MocapEmulatorConfig(args.mocap_rate_hz, args.mocap_latency_ms / 1e3,
                              args.mocap_jitter_ms / 1e3, min(0.002, args.mocap_latency_ms / 1e3),
                              args.mocap_noise_m, args.mocap_dropout, frame=frame)
    return MocapSender(cfg, args.mocap_to, args.sysid, args.seed)


PERSONALITIES = ("px4", "ardupilot", "px4_rover")


def resolve_personality(asked: str | None, params: object, vehicle: str) -> str:
    """The personality for ``--personality`` (None: by vehicle type) and the loaded vehicle
    file; a rover personality with a quadrotor (or the reverse) is a clear error."""
    planar = bool(getattr(params, "planar", False))
    if asked is None:
        return "px4_rover" if planar else "px4"
    if planar and asked != "px4_rover":
        raise ValueError(f"--vehicle {vehicle} is a diff_drive robot: it needs --personality "
                         f"px4_rover, not {asked}")
    if not planar and asked == "px4_rover":
        raise ValueError(f"--vehicle {vehicle} is a quadrotor: --personality px4_rover needs "
                         f"a diff_drive robot file")
    return asked


def _rover_vehicle(args: argparse.Namespace, params: object, origin: GeoOrigin,
                   spawn: tuple[float, float], boot_unix_s: float) -> tuple[Px4Vehicle, list,
                                                                             object]:
    """The PX4 rover around the robot of ``params``: no wind; telemetry noise and the
    telemetry-freeze fault as for the quadrotor (a tracking-disturbance push is a wind gust,
    which a ground robot does not feel here)."""
    from sim_bridge.rover.vehicle import RoverPhysics, RoverVehicle, drive_params

    faults, frozen = [], None
    if args.fault:
        if any(f.startswith("tracking_disturbance") for f in args.fault):
            raise ValueError("--fault tracking_disturbance: not available for a rover")
        faults, frozen, _ = _vehicle_faults(args, params, None, boot_unix_s)
    noise = None
    if args.pos_noise_m or args.vel_noise_mps:
        noise = SensorNoise(args.pos_noise_m, args.vel_noise_mps)
    drive = drive_params(params)
    physics = RoverPhysics(drive, rng=np.random.default_rng([args.seed, args.sysid, 1]))
    vehicle = RoverVehicle(args.sysid, drive, origin, spawn, unix_time_at_boot_s=boot_unix_s,
                           physics=physics, noise=noise,
                           rng=np.random.default_rng([args.seed, args.sysid]),
                           spawn_yaw_rad=math.radians(args.spawn_yaw_deg))
    return vehicle, faults, frozen


def _vehicle_faults(args: argparse.Namespace, params: object, wind: object,
                    boot_unix_s: float) -> tuple[list, Callable[[], bool] | None, object]:
    """The vehicle's ``--fault`` specs: a telemetry-freeze test on the wall clock and the
    wind with the pushes added (on the vehicle's clock, which starts at ``boot_unix_s``)."""
    from onboard.config.faults import any_active, of_agent, parse_faults
    from sim_bridge.faults import PushWind

    faults = parse_faults(args.fault)
    if not faults:
        return [], None, wind
    other = [f.spec for f in faults if f.kind not in ("telemetry_freeze", "tracking_disturbance")]
    if other:
        raise ValueError(f"--fault {other[0]!r}: a vehicle injects telemetry_freeze and "
                         f"tracking_disturbance only")
    if args.epoch is None:
        raise ValueError("--fault needs --epoch (the UNIX time of mission time 0)")
    # Normalised to one agent: the bench passes each vehicle its own faults only.
    faults = [dataclasses.replace(f, agent="stand_on") for f in faults]
    epoch = float(args.epoch)
    freezes = of_agent(faults, "stand_on", ("telemetry_freeze",))
    frozen = (lambda: any_active(freezes, "telemetry_freeze", "stand_on", time.time() - epoch)
              ) if freezes else None
    pushes = of_agent(faults, "stand_on", ("tracking_disturbance",))
    if pushes:
        e, n = _floats(args.push_toward or "1,0", 2, "--push-toward")
        wind = PushWind(wind, pushes, np.array([e, n, 0.0]), params.mass_kg,
                        float(np.mean(params.drag_n_per_mps)) if args.wind_drag is None
                        else args.wind_drag, t_offset_s=boot_unix_s - epoch)
    return faults, frozen, wind


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m sim_bridge.vehicle ARGS`` = ``giveway sim-bridge ARGS``."""
    parser = argparse.ArgumentParser(prog="giveway")
    add_cli(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["sim-bridge", *(sys.argv[1:] if argv is None else argv)])
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
