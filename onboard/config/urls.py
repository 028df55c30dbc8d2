"""Autopilot link URLs (``udp://:14540``, ``udpout://host:port``,
``serial:///dev/ttyACM0:921600``): parsed and checked, nothing opened."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class LinkUrl:
    """A parsed autopilot URL: ``kind`` is ``udpin``, ``udpout``, ``tcp`` or ``serial``."""

    kind: str
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 0


#: Baud rates a serial autopilot link may use (the rates termios names on Linux).
SERIAL_BAUDS = (9600, 19200, 38400, 57600, 115200, 230400, 460800, 921600, 1500000, 3000000)


def parse_link_url(url: str) -> LinkUrl:
    """Parse an autopilot URL.

    ``udp://[host]:port`` (also ``udpin://``) listens on the port and answers the address
    the autopilot's frames come from (PX4 SITL and the bench vehicles send first);
    ``udpout://host:port`` sends to a fixed
    address; ``tcp://host:port`` connects to a TCP server (ArduPilot SITL listens on
    tcp:5760, 5762, 5763); ``serial:///dev/ttyACM0:921600`` opens a serial device at that baud rate.
    """
    scheme, sep, rest = url.partition("://")
    if not sep:
        raise ValueError(f"autopilot url {url!r}: expected scheme://..., e.g. udp://:14540")
    if scheme == "serial":
        device, colon, baud_text = rest.rpartition(":")
        if not colon or not device.startswith("/"):
            raise ValueError(f"autopilot url {url!r}: expected serial:///dev/DEVICE:BAUD")
        if not baud_text.isdigit() or int(baud_text) not in SERIAL_BAUDS:
            raise ValueError(f"autopilot url {url!r}: baud must be one of {sorted(SERIAL_BAUDS)}")
        return LinkUrl("serial", device=device, baud=int(baud_text))
    if scheme not in ("udp", "udpin", "udpout", "tcp"):
        raise ValueError(f"autopilot url {url!r}: scheme must be udp, udpin, udpout, tcp or "
                         f"serial")
    host, colon, port_text = rest.rpartition(":")
    if not colon or not port_text.isdigit() or not 1 <= int(port_text) <= 65535:
        raise ValueError(f"autopilot url {url!r}: port must be in 1..65535")
    if scheme in ("udpout", "tcp") and not host:
        raise ValueError(f"autopilot url {url!r}: {scheme} needs a host")
    if scheme == "tcp":
        return LinkUrl("tcp", host=host, port=int(port_text))
    kind = "udpout" if scheme == "udpout" else "udpin"
    return LinkUrl(kind, host=host or ("0.0.0.0" if kind == "udpin" else ""), port=int(port_text))


