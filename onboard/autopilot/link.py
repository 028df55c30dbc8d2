"""MAVLink link from the companion computer to a PX4 autopilot.

Three layers, from pure to I/O, in three modules of :mod:`onboard.autopilot`; import each name
from the module that defines it:

1. Pure translation at the frame boundary (:mod:`onboard.autopilot.translate`): PX4 mode
   words, telemetry messages -> frozen ENU/FLU dataclasses,
   :class:`onboard.control.controller.ControlOutput`-like setpoints -> NED/FRD
   ``SET_ATTITUDE_TARGET`` fields.  No sockets, no clock.
2. :func:`onboard.autopilot.supervisor.supervise`, a pure, time-explicit state machine
   that takes the vehicle from "nothing heard" through arming, setpoint pre-streaming and
   the OFFBOARD request to OFFBOARD, and detects the failsafes: autopilot heartbeat lost,
   OFFBOARD taken away by someone else (it never grabs control back), a rejected or
   unanswered mode change.
3. :class:`AutopilotLink` (this module), the socket/serial shell: URL adapters
   (``udp://:14540`` listen, ``udpout://host:port``, ``serial:///dev/ttyACM0:921600``; parsed
   by :func:`onboard.config.urls.parse_link_url`),
   companion source id (vehicle sysid, compid 191), non-blocking reads and writes.  It
   opens nothing in ``__init__``.

PX4 facts used here are collected in ``design/mavlink-vehicle.md``: custom_mode is
``(main << 16) | (sub << 24)``; DO_SET_MODE takes the main/sub modes as small floats in
p2/p3 (packing the word into p2 silently does nothing); OFFBOARD is accepted only after
setpoints have been arriving; clients declare a link lost after ~3 s without heartbeat.
"""

from __future__ import annotations

import os
import socket
import struct
import termios
import tty
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import common as mavlink

from onboard.autopilot.rover import VelocityTarget, setpoint_message
from onboard.autopilot.signing import VerifyFirstMAVLink, signing_timestamp
from onboard.autopilot.translate import (
    AUTOPILOT_COMPID,
    COMPANION_COMPID,
    AttitudeTarget,
    CommandRequest,
    ParamSetRequest,
    Telemetry,
    attitude_target_message,
    companion_heartbeat_message,
    parse_message,
    request_message,
)
from onboard.config.urls import LinkUrl, parse_link_url

__all__ = [
    "LinkCounters",
    "AutopilotLink",
]









# termios speed constants of the baud rates config.urls accepts
_BAUDS = {9600: termios.B9600, 19200: termios.B19200, 38400: termios.B38400,
          57600: termios.B57600, 115200: termios.B115200, 230400: termios.B230400,
          460800: termios.B460800, 921600: termios.B921600, 1500000: termios.B1500000,
          3000000: termios.B3000000}


class _Transport:
    """One non-blocking transport: subclasses give ``_recv`` (one chunk, or None when
    nothing more is waiting), the read loop is shared."""

    datagrams: bool

    def fileno(self) -> int:
        raise NotImplementedError

    def _recv(self) -> tuple[bytes, object] | None:
        raise NotImplementedError

    def read(self, max_chunks: int) -> list[tuple[bytes, object]]:
        chunks: list[tuple[bytes, object]] = []
        while len(chunks) < max_chunks:
            try:
                chunk = self._recv()
            except (BlockingIOError, InterruptedError):
                return chunks
            if chunk is None or not chunk[0]:
                return chunks  # an empty read is a hang-up on a stream: silence from now on
            chunks.append(chunk)
        return chunks

    def reply_to(self, source: object) -> None:
        pass  # a connection or a serial line has one peer

    def write(self, data: bytes) -> None:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError


class _UdpTransport(_Transport):
    """Non-blocking UDP; in listen mode replies go to the autopilot's address, learnt
    from the last datagram that carried a valid frame of our autopilot (never from
    garbage: a datagram from anyone must not redirect our setpoints)."""

    datagrams = True

    def __init__(self, url: LinkUrl) -> None:
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._peer: tuple[str, int] | None = None
        try:
            self._sock.setblocking(False)
            if url.kind == "udpin":
                self._sock.bind((url.host, url.port))
            else:
                self._peer = (url.host, url.port)
        except OSError as exc:
            self._sock.close()
            raise OSError(exc.errno, f"autopilot link udp {url.host}:{url.port}: "
                          f"{exc.strerror}") from None
        self._fixed_peer = url.kind == "udpout"
        self.send_errors = 0

    def fileno(self) -> int:
        return self._sock.fileno()

    def _recv(self) -> tuple[bytes, object] | None:
        try:
            return self._sock.recvfrom(65535)
        except (BlockingIOError, InterruptedError):
            raise  # nothing waiting: the read loop stops here
        except OSError:  # e.g. ECONNREFUSED surfaced by an ICMP error: nothing to read
            return None

    def reply_to(self, source: object) -> None:
        if not self._fixed_peer:
            self._peer = source  # type: ignore[assignment]

    def write(self, data: bytes) -> None:
        if self._peer is None:
            return  # nobody has talked to us yet: PX4 SITL and the bench vehicle start it
        try:
            self._sock.sendto(data, self._peer)
        except OSError:
            self.send_errors += 1  # full buffer or ICMP unreachable: the stream is lossy anyway

    def close(self) -> None:
        self._sock.close()


class _TcpTransport(_Transport):
    """TCP client (ArduPilot SITL's tcp:5760/5762/5763, a mavlink-router TCP server): a
    byte stream like the serial line. A hang-up reads as silence, so the heartbeat timeout
    reports the link lost."""

    datagrams = False
    _CONNECT_TIMEOUT_S = 5.0

    def __init__(self, url: LinkUrl) -> None:
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            self._sock.settimeout(self._CONNECT_TIMEOUT_S)
            self._sock.connect((url.host, url.port))
            self._sock.setblocking(False)
            self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        except OSError as exc:
            self._sock.close()
            raise OSError(exc.errno, f"autopilot link tcp {url.host}:{url.port}: "
                          f"{exc.strerror or exc}") from None
        self.send_errors = 0

    def fileno(self) -> int:
        return self._sock.fileno()

    def _recv(self) -> tuple[bytes, object] | None:
        try:
            return self._sock.recv(65536), None
        except (BlockingIOError, InterruptedError):
            raise  # nothing waiting: the read loop stops here
        except OSError:  # reset or hang-up: silence, which the heartbeat timeout reports
            return None

    def write(self, data: bytes) -> None:
        try:
            self._sock.send(data)
        except OSError:
            self.send_errors += 1  # full buffer or hang-up: drop, as on the other links

    def close(self) -> None:
        self._sock.close()


class _SerialTransport(_Transport):
    """Raw non-blocking serial port configured with termios (no pyserial needed)."""

    datagrams = False

    def __init__(self, url: LinkUrl) -> None:
        self._fd = os.open(url.device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        try:
            tty.setraw(self._fd)
            attrs = termios.tcgetattr(self._fd)
            attrs[4] = attrs[5] = _BAUDS[url.baud]
            termios.tcsetattr(self._fd, termios.TCSANOW, attrs)
        except termios.error:
            pass  # a pty (tests, socat) has no baud rate; a real UART accepts it
        self.send_errors = 0

    def fileno(self) -> int:
        return self._fd

    def _recv(self) -> tuple[bytes, object] | None:
        return os.read(self._fd, 4096), None

    def write(self, data: bytes) -> None:
        try:
            os.write(self._fd, data)
        except (BlockingIOError, InterruptedError):
            self.send_errors += 1  # UART full: drop this frame rather than stall the loop

    def close(self) -> None:
        os.close(self._fd)


@dataclass(slots=True)
class LinkCounters:
    """Traffic counters of an :class:`AutopilotLink` (for the /loop topic)."""

    chunks_in: int = 0
    frames_in: int = 0
    malformed_in: int = 0
    foreign_in: int = 0
    unpinned_in: int = 0
    frames_out: int = 0
    extra: dict = field(default_factory=dict)


class _Sink:
    """File-like object pymavlink writes packed frames to."""

    def __init__(self) -> None:
        self.transport: _Transport | None = None

    def write(self, data: bytes) -> None:
        if self.transport is not None:
            self.transport.write(bytes(data))


class AutopilotLink:
    """MAVLink 2 link to one autopilot, as a companion computer (compid 191).

    Parameters
    ----------
    url : str
        See :func:`onboard.config.urls.parse_link_url`.
    sysid : int
        The vehicle's MAVLink system id (1..254); the companion uses it as its own sysid
        and only listens to the autopilot (compid 1) of that system.
    signing_key : bytes, optional
        32-byte MAVLink 2 signing key: outgoing frames are signed (PX4 with signing
        enabled ignores unsigned commands) and incoming frames must carry a valid signature
        (checked by :class:`onboard.autopilot.signing.VerifyFirstMAVLink`). Required on a
        network (udp) link unless ``insecure``.
    insecure : bool
        Allow a network link without signing (PX4 SITL): anyone who can reach the port can
        then fake telemetry until the link pins the first sender.

    The first frame of the autopilot (our sysid, compid 1) that authenticates pins the
    link: from then on only datagrams from that address are read, and replies go there.
    Serial links need no key: the wire has one peer (docs/deploy.md, section 2).

    Nothing is opened in ``__init__``; call :meth:`open`.
    """

    def __init__(self, url: str, sysid: int, signing_key: bytes | None = None, *,
                 insecure: bool = False) -> None:
        if not 1 <= sysid <= 254:
            raise ValueError(f"sysid must be in 1..254, got {sysid}")
        if signing_key is not None and len(signing_key) != 32:
            raise ValueError(f"signing_key must be 32 bytes, got {len(signing_key)}")
        self.url = parse_link_url(url)
        if self.url.kind != "serial" and signing_key is None and not insecure:
            raise ValueError(f"autopilot link {url}: a network link needs a MAVLink 2 "
                             f"signing key (or insecure=True)")
        self.pinned_source: object = None
        self._pinned = False
        self.sysid = sysid
        self._signing_key = signing_key
        self._sink = _Sink()
        self._tx = mavlink.MAVLink(self._sink, srcSystem=sysid, srcComponent=COMPANION_COMPID)
        self._rx = VerifyFirstMAVLink(None, srcSystem=sysid, srcComponent=COMPANION_COMPID)
        self._rx.robust_parsing = True
        self._transport: _Transport | None = None
        self.counters = LinkCounters()
        # A flood (or a fuzzer) must not hold the control loop: at most this many
        # datagrams are read per poll; the kernel buffer drops the excess.
        self.max_chunks_per_poll = 512

    def open(self, unix_time_s: float) -> None:
        """Open the socket or device; ``unix_time_s`` seeds the signing timestamp."""
        kinds = {"serial": _SerialTransport, "tcp": _TcpTransport}
        self._transport = kinds.get(self.url.kind, _UdpTransport)(self.url)
        self._sink.transport = self._transport
        if self._signing_key is not None:
            self._tx.signing.secret_key = self._signing_key
            self._tx.signing.sign_outgoing = True
            self._tx.signing.link_id = 0
            self._tx.signing.timestamp = signing_timestamp(unix_time_s)
            # With a key, telemetry must authenticate too (PX4 signs everything it sends
            # once signing is set up): unsigned or forged frames are dropped as malformed,
            # so a spoofed HEARTBEAT cannot fake a mode change or keep a dead link alive.
            self._rx.signing.secret_key = self._signing_key
            self._rx.signing.timestamp = self._tx.signing.timestamp
            self._rx.signing.allow_unsigned_callback = None

    def fileno(self) -> int:
        if self._transport is None:
            raise RuntimeError("AutopilotLink.open() has not been called")
        return self._transport.fileno()

    def poll(self, t: float) -> list[Telemetry]:
        """Read everything waiting (never blocks) and return it converted, stamped ``t``."""
        if self._transport is None:
            raise RuntimeError("AutopilotLink.open() has not been called")
        out: list[Telemetry] = []
        for chunk, source in self._transport.read(self.max_chunks_per_poll):
            if self._pinned and source != self.pinned_source:
                # Not the autopilot's address: dropped unparsed (a spoofer on another port
                # can neither feed telemetry nor redirect our setpoints).
                self.counters.unpinned_in += 1
                continue
            ours = False
            for msg in self._decode(chunk):
                if msg.get_srcSystem() != self.sysid or msg.get_srcComponent() != AUTOPILOT_COMPID:
                    self.counters.foreign_in += 1
                    continue
                ours = True
                if msg.get_type() == "COMMAND_ACK" and getattr(msg, "target_system", 0) not in (
                        0, self.sysid):
                    continue
                item = parse_message(msg, t)
                if item is not None:
                    out.append(item)
            if ours and not self._pinned:
                self._pinned = True
                self.pinned_source = source
                self._transport.reply_to(source)
        return out

    def _decode(self, chunk: bytes) -> list[mavlink.MAVLink_message]:
        self.counters.chunks_in += 1
        if self._transport is not None and self._transport.datagrams and (
                not chunk or chunk[0] not in (mavlink.PROTOCOL_MARKER_V2,
                                              mavlink.PROTOCOL_MARKER_V1)):
            # A MAVLink datagram starts with a frame: anything else is garbage, dropped
            # before the (slow, pure-Python) parser sees it.
            self.counters.malformed_in += 1
            return []
        try:
            msgs = self._rx.parse_buffer(chunk) or []
        except (mavlink.MAVError, struct.error, ValueError, TypeError, IndexError) as exc:
            self.counters.malformed_in += 1
            self.counters.extra["last_error"] = str(exc)[:200]
            msgs = []
        if self._transport is not None and self._transport.datagrams:
            # A UDP datagram carries whole frames: a truncated tail is garbage and must
            # not glue onto the next datagram.
            self._rx.buf = bytearray()
            self._rx.buf_index = 0
            self._rx.expected_length = mavlink.HEADER_LEN_V1 + 2
        good = []
        for msg in msgs:
            if isinstance(msg, mavlink.MAVLink_bad_data | mavlink.MAVLink_unknown):
                self.counters.malformed_in += 1
            else:
                self.counters.frames_in += 1
                good.append(msg)
        return good

    # -- sending ------------------------------------------------------------------

    def _send(self, msg: mavlink.MAVLink_message) -> None:
        if self._transport is None:
            raise RuntimeError("AutopilotLink.open() has not been called")
        self._tx.send(msg)
        self.counters.frames_out += 1

    def send_heartbeat(self) -> None:
        """Companion HEARTBEAT, sent at 1 Hz by the runtime."""
        self._send(companion_heartbeat_message())

    def send_attitude_target(self, time_boot_ms: int, target: AttitudeTarget) -> None:
        self._send(attitude_target_message(time_boot_ms, self.sysid, target))

    def send_setpoint(self, time_boot_ms: int, target: AttitudeTarget | VelocityTarget) -> None:
        """SET_ATTITUDE_TARGET for a multicopter, SET_POSITION_TARGET_LOCAL_NED velocity
        for a rover (:mod:`onboard.autopilot.rover`)."""
        self._send(setpoint_message(time_boot_ms, self.sysid, target))

    def send_command(self, request: CommandRequest | ParamSetRequest) -> None:
        self._send(request_message(self.sysid, request))

    def send_param_read(self, name: str) -> None:
        """PARAM_REQUEST_READ of ``name``; the autopilot answers with PARAM_VALUE
        (``giveway fleet check`` reads the required parameters so)."""
        self._send(mavlink.MAVLink_param_request_read_message(
            self.sysid, AUTOPILOT_COMPID, name.encode("ascii"), -1))

    def close(self) -> None:
        if self._transport is not None:
            self._transport.close()
            self._transport = None
            self._sink.transport = None
