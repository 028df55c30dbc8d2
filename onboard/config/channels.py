"""Channel files: TOML -> validated :class:`ChannelParams` (every field in ``docs/channel.md``)."""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path

from onboard.units.channel_params import CHANNEL_FORMAT_VERSION, ChannelParams, ChannelParamsError

CHANNEL_DIR = Path(__file__).resolve().parents[1] / "data"


def _channel_path(path_or_name: str | Path | None) -> Path:
    if path_or_name is None:
        return CHANNEL_DIR / "channel_default.toml"
    text = str(path_or_name)
    if isinstance(path_or_name, str) and "/" not in text and not text.endswith(".toml"):
        return CHANNEL_DIR / f"channel_{text}.toml"
    return Path(path_or_name)


def load_channel(path_or_name: str | Path | None = None) -> ChannelParams:
    """Read and validate a channel file (TOML; ``docs/channel.md`` lists every field).

    Parameters
    ----------
    path_or_name : str or Path, optional
        A file path, or a name ``X`` for ``onboard/data/channel_X.toml``; default
        ``onboard/data/channel_default.toml``. Missing fields take the defaults of
        :class:`ChannelParams`; unknown fields are refused (a typo would otherwise be silently
        ignored).

    Raises
    ------
    FileNotFoundError
        No such file.
    ChannelParamsError
        Bad TOML, unknown or out-of-range field; the message names the field and the range.
    """
    path = _channel_path(path_or_name)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ChannelParamsError("<file>", f"not valid TOML: {exc}", str(path)) from exc
    version = data.pop("format_version", CHANNEL_FORMAT_VERSION)
    if version != CHANNEL_FORMAT_VERSION:
        raise ChannelParamsError(
            "format_version", f"must be {CHANNEL_FORMAT_VERSION}, got {version!r}", str(path))
    known = {f.name for f in dataclasses.fields(ChannelParams)}
    for key in data:
        if key not in known:
            raise ChannelParamsError(key, "is not a channel parameter", str(path))
    for key in ("rates_bps", "rate_sensitivities_dbm"):
        if key in data and isinstance(data[key], list):
            data[key] = tuple(data[key])
    try:
        return ChannelParams(**data)
    except ChannelParamsError as exc:
        raise ChannelParamsError(exc.field, str(exc).split(": ", 1)[1], str(path)) from exc


