"""Pre-shared key files of the inter-agent link: generate, write (mode 0600) and load them."""

from __future__ import annotations

import base64
import binascii
import os
import secrets
import stat
from pathlib import Path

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


