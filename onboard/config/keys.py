"""Key files: the inter-agent pre-shared key and the MAVLink 2 signing keys (one format,
32 bytes as hex): generate, write (mode 0600), load (refused when others can read it), and
``giveway keygen`` for a fleet."""

from __future__ import annotations

import argparse
import base64
import binascii
import os
import secrets
import stat
import sys
from pathlib import Path
from typing import Any

from onboard.link.crypto import KEY_BYTES


class KeyFileError(ValueError):
    """A key file is missing, unreadable by policy, or does not hold a usable key."""


def generate_psk() -> bytes:
    """A fresh 32-byte pre-shared key from the operating system's CSPRNG."""
    return secrets.token_bytes(KEY_BYTES)


def _parse_key_text(text: str, where: str) -> bytes:
    lines = [ln.split("#", 1)[0].strip() for ln in text.splitlines()]
    body = "".join(ln for ln in lines if ln)
    try:
        key = bytes.fromhex(body) if len(body) == 2 * KEY_BYTES else base64.b64decode(
            body, validate=True)
    except (ValueError, binascii.Error) as exc:
        raise KeyFileError(f"{where}: not hex or base64") from exc
    if len(key) != KEY_BYTES:
        raise KeyFileError(f"{where}: key must be {KEY_BYTES} bytes, got {len(key)}")
    if not any(key):
        raise KeyFileError(f"{where}: key is all zero (refused, fail closed)")
    return key


def load_psk(path: str | os.PathLike[str], *, allow_insecure_permissions: bool = False) -> bytes:
    """Read a pre-shared key file: 64 hex digits or base64 of 32 bytes; ``#`` comments.

    The file must not be readable or writable by group or others (like ssh keys), unless
    ``allow_insecure_permissions`` is set. Raises :class:`KeyFileError` naming the path.
    """
    p = Path(path)
    try:
        st = p.stat()
        text = p.read_text(encoding="ascii")
    except (OSError, UnicodeDecodeError) as exc:
        raise KeyFileError(f"{p}: cannot read key file ({exc})") from exc
    if not allow_insecure_permissions and os.name == "posix" and st.st_mode & 0o077:
        raise KeyFileError(
            f"{p}: permissions {stat.filemode(st.st_mode)} let others read the key; "
            f"run chmod 600 {p}"
        )
    return _parse_key_text(text, str(p))


def write_psk(path: str | os.PathLike[str], psk: bytes) -> None:
    """Write ``psk`` as hex to a new file with mode 0600 (refuses to overwrite)."""
    _parse_key_text(psk.hex(), "psk")  # same checks as on loading
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w", encoding="ascii") as f:
        f.write("# giveway inter-agent pre-shared key (32 bytes, hex)\n" + psk.hex() + "\n")



def fleet_key_paths(out_dir: str | os.PathLike[str], sysids: list[int]) -> dict[str, Path]:
    """Where ``giveway keygen`` puts a fleet's keys: ``link.psk`` (the inter-agent PSK) and
    ``mavlink_<sysid>.key`` (the MAVLink 2 signing key of each vehicle's autopilot link)."""
    out = Path(out_dir)
    return {"psk": out / "link.psk", **{f"mavlink_{s}": out / f"mavlink_{s}.key"
                                        for s in sysids}}


def write_fleet_keys(out_dir: str | os.PathLike[str], sysids: list[int]) -> dict[str, Path]:
    """Generate every key of a fleet into ``out_dir`` (created with mode 0700), each file
    mode 0600; refuses (KeyFileError) to overwrite any of them, writing nothing then."""
    paths = fleet_key_paths(out_dir, sysids)
    taken = [str(p) for p in paths.values() if p.exists()]
    if taken:
        raise KeyFileError(f"{taken[0]}: exists; keygen never overwrites a key (move the old "
                           f"keys away to rotate them)")
    Path(out_dir).mkdir(mode=0o700, parents=True, exist_ok=True)
    for path in paths.values():
        write_psk(path, generate_psk())
    return paths


def add_cli(sub: Any) -> None:
    """``giveway keygen DIR --sysids 1,2``: the fleet's keys (docs/deploy.md, section 4)."""
    p = sub.add_parser("keygen", help="write a fleet's keys: inter-agent PSK and one MAVLink "
                       "signing key per vehicle (mode 0600)",
                       description="Write DIR/link.psk (inter-agent pre-shared key) and "
                       "DIR/mavlink_<sysid>.key (MAVLink 2 signing key) for each vehicle.")
    p.add_argument("out_dir", type=Path, help="folder for the keys (created with mode 0700)")
    p.add_argument("--sysids", default="1,2",
                   help="comma-separated MAVLink system ids of the vehicles (default 1,2)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        sysids = [int(s) for s in args.sysids.split(",")]
    except ValueError:
        sysids = []
    if not sysids or not all(1 <= s <= 254 for s in sysids) or len(set(sysids)) != len(sysids):
        print(f"giveway keygen: --sysids must be distinct integers in 1..254, got "
              f"{args.sysids!r}", file=sys.stderr)
        return 2
    try:
        paths = write_fleet_keys(args.out_dir, sysids)
    except (KeyFileError, OSError) as exc:
        print(f"giveway keygen: {exc}", file=sys.stderr)
        return 2
    for name, path in paths.items():
        print(f"{name}: {path}")
    return 0
