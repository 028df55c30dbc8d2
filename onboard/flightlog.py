"""The run folder's flight log: one MCAP file per agent, JSON messages with JSON schemas.

This is the shell-side logger used by the lockstep simulator, the bench and the onboard
runtime, and the reader used by the analysis, campaigns and calibration. The format is
documented field by field, with its version, in ``docs/run-folder.md``.

Writing
-------
``RunLogger(run_dir, agent)`` writes ``run_dir/<agent>.mcap``. Every message carries
``t`` (seconds on the run's common time base, passed in by the caller: the logger never
reads a clock) and its MCAP ``log_time`` is ``round(t * 1e9)`` ns. The chunk in progress
lives in memory and is lost if the process is killed, so the logger closes (writes,
compresses and flushes to the OS) the chunk as soon as a message arrives at least
``chunk_close_s`` of log time after the previous close: a SIGKILL loses at most about
``chunk_close_s`` of log (``/work/shared/design/reliability.md``, "Logs that survive a
crash"). Non-finite floats are written as JSON ``null`` and counted
(``RunLogger.nonfinite_count``), never raised: a NaN in an estimate must not stop a flight.

Reading
-------
``read_agent_log(path)`` reads the file sequentially, record by record and chunk by chunk
(the ``NonSeekingReader(log_time_order=False)`` way of reliability.md, parsed directly so
that byte offsets and each chunk's CRC are visible): a truncated or corrupt file yields
every intact chunk before the damage, and a ``LossReport`` says what was lost.
``read_run(run_dir)`` reads ``summary.json`` and every agent.

Both ends speak MCAP themselves (``_McapWriter``, ``_iter_records``): the ``mcap``
package's record objects cost ~10 us per message each way, which at 250 Hz on three
topics and two agents was most of a lockstep run's time. Files are checked against the
``mcap`` package's readers in the tests.
"""

from __future__ import annotations

import contextlib
import dataclasses
import gc
import json
import math
import os
import re
import struct
import threading
import zlib
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import orjson
import zstandard

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "TOPIC_SCHEMAS",
    "AgentLog",
    "LossReport",
    "MissingTopicError",
    "Run",
    "RunLogger",
    "UnsupportedFormatError",
    "read_agent_log",
    "read_run",
    "gc_paused",
    "jsonable",
    "write_summary",
]

FORMAT_NAME = "giveway-run"
#: Major version of the run-folder format (docs/run-folder.md). A reader refuses a newer
#: major version; fields may be added without a bump (readers ignore unknown fields).
FORMAT_VERSION = 1

SUMMARY_FILE = "summary.json"
#: Name of the MCAP metadata record written right after the header (so that even a file
#: truncated after its first bytes says what it is) and of the one written by ``close``.
META_FORMAT = "giveway.format"
META_CLOSE = "giveway.close"

# A corrupt length field must not make the reader allocate gigabytes: no record we write
# comes near this (chunks are closed at ~1 MiB).
_RECORD_SIZE_LIMIT_BYTES = 256 * 2**20
_TOPIC_RE = re.compile(r"^/[a-z0-9_]+(/[a-z0-9_]+)*$")
_AGENT_RE = re.compile(r"^[A-Za-z0-9_-]+$")
_RADIO_DIRECTIONS = ("tx", "rx")

# --------------------------------------------------------------------------- schemas

_NUM = {"type": ["number", "null"]}  # null: a non-finite value, see module docstring
_VEC3 = {"type": "array", "items": _NUM, "minItems": 3, "maxItems": 3}
_MAT3 = {"type": "array", "items": _VEC3, "minItems": 3, "maxItems": 3}
_T = {"type": "number", "description": "time on the run's common base [s]"}


def _object(title: str, properties: dict[str, Any], required: Iterable[str]) -> dict[str, Any]:
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "type": "object",
        "properties": {"t": _T, **properties},
        "required": ["t", *required],
        "additionalProperties": True,
    }


#: JSON schema per documented topic (docs/run-folder.md). Other topics matching
#: ``/[a-z0-9_]+(/...)*`` may be logged with ``RunLogger.log``; they get a permissive schema.
TOPIC_SCHEMAS: dict[str, dict[str, Any]] = {
    "/state": _object(
        "giveway.State",
        {
            "p": {**_VEC3, "description": "true position, ENU [m]"},
            "v": {**_VEC3, "description": "true velocity, ENU [m/s]"},
            "p_est": {**_VEC3, "description": "estimated position, ENU [m]"},
            "v_est": {**_VEC3, "description": "estimated velocity, ENU [m/s]"},
        },
        ["p", "v", "p_est", "v_est"],
    ),
    "/setpoint": _object("giveway.Setpoint", {}, []),
    "/trajectory": _object(
        "giveway.Trajectory",
        {
            "segments": {
                "type": "array",
                "items": {
                    "type": "object",
                    "properties": {
                        "t0": {"type": "number"},
                        "t1": {"type": "number"},
                        "points": {"type": "array", "items": {"type": "array", "items": _NUM}},
                    },
                    "required": ["t0", "t1", "points"],
                },
            }
        },
        ["segments"],
    ),
    "/events": _object(
        "giveway.Event",
        {"type": {"type": "string"}, "details": {"type": "object"}},
        ["type", "details"],
    ),
    "/radio": _object(
        "giveway.Radio",
        {
            "direction": {"enum": list(_RADIO_DIRECTIONS)},
            "kind": {"type": "string"},
            "seq": {"type": "integer"},
            "bytes": {"type": "integer", "minimum": 0},
            "delivered": {"type": ["boolean", "null"]},
        },
        ["direction", "kind", "seq", "bytes"],
    ),
    "/prediction": _object(
        "giveway.Prediction",
        {
            "ellipsoids": {
                "type": "array",
                "description": "P_S(t) is the intersection of {x: (x-c)^T Q^-1 (x-c) <= 1}",
                "items": {
                    "type": "object",
                    "properties": {"center": _VEC3, "shape": _MAT3},
                    "required": ["center", "shape"],
                },
            }
        },
        ["ellipsoids"],
    ),
    "/delay": _object("giveway.Delay", {"tau_max_s": _NUM}, []),
    "/loop": _object("giveway.Loop", {}, []),
    "/estimate": _object("giveway.Estimate", {}, []),
}
_GENERIC_SCHEMA = _object("giveway.Record", {}, [])


# --------------------------------------------------------------------------- encoding


def _json_default(obj: Any) -> Any:
    """Convert what ``json`` does not know; called only for such objects (fast path)."""
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"cannot log a value of type {type(obj).__name__}")


def _sanitize(obj: Any) -> tuple[Any, int]:
    """Return ``obj`` as plain JSON values with non-finite floats as ``None``, and their count."""
    if isinstance(obj, float):
        return (obj, 0) if math.isfinite(obj) else (None, 1)
    if isinstance(obj, str | int | bool) or obj is None:
        return obj, 0
    if isinstance(obj, Mapping):
        out: dict[str, Any] = {}
        n = 0
        for k, v in obj.items():
            out[str(k)], m = _sanitize(v)
            n += m
        return out, n
    if isinstance(obj, list | tuple):
        items = [_sanitize(v) for v in obj]
        return [v for v, _ in items], sum(m for _, m in items)
    return _sanitize(_json_default(obj))


def jsonable(obj: Any) -> Any:
    """``obj`` as plain JSON values: numpy arrays/scalars and dataclasses converted,
    non-finite floats as ``None`` (the run folder's rule, shared by summaries and results)."""
    return _sanitize(obj)[0]


# orjson: ~10x the stdlib's speed on float-heavy records (its shortest round-trip float
# format is Python's repr), numpy arrays natively, and non-finite floats written as null.
_ORJSON_OPTIONS = orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_NON_STR_KEYS


def _encode(record: Mapping[str, Any]) -> tuple[bytes, int]:
    """Compact JSON of ``record`` and the number of non-finite floats written as null."""
    data = orjson.dumps(record, default=_json_default, option=_ORJSON_OPTIONS)
    # No "null" in the text means no non-finite value: only then is the walk skipped.
    return data, (_sanitize(record)[1] if b"null" in data else 0)


def _check_t(t: float) -> float:
    try:
        t = float(t)
    except (TypeError, ValueError):
        raise ValueError(f"t must be a number of seconds, got {t!r}") from None
    if not 0.0 <= t < math.inf:  # also False for NaN
        raise ValueError(f"t must be finite and >= 0 s (MCAP log_time is unsigned), got {t}")
    return t


def _ellipsoid_record(e: Any) -> dict[str, Any]:
    """One ellipsoid as ``{"center": [3], "shape": [[3]x3]}`` from a dict, pair or object."""
    if isinstance(e, Mapping):
        center, shape = e["center"], e["shape"]
    elif isinstance(e, tuple | list) and len(e) == 2:
        center, shape = e
    else:
        center, shape = e.center, e.shape
    return {"center": _array("ellipsoid center", center, (3,)),
            "shape": _array("ellipsoid shape", shape, (3, 3))}


def _trajectory_record(traj: Any) -> dict[str, Any]:
    """A trajectory as ``{"segments": [{"t0", "t1", "points"}]}``.

    Accepts the dict itself or an ``onboard.trajectory.Trajectory`` (duck-typed on
    ``.segments`` whose items have ``.t0``, ``.t1``, ``.points``), so callers do not each
    write the conversion.
    """
    if isinstance(traj, Mapping):
        if "segments" not in traj:
            raise ValueError("trajectory record needs a 'segments' list")
        return dict(traj)
    segments = getattr(traj, "segments", None)
    if segments is None:
        raise ValueError(
            f"trajectory must be a mapping with 'segments' or have .segments, got "
            f"{type(traj).__name__}"
        )
    return {
        "segments": [
            {"t0": float(s.t0), "t1": float(s.t1), "points": np.asarray(s.points).tolist()}
            for s in segments
        ]
    }


# --------------------------------------------------------------------------- MCAP writer


class _McapWriter:
    """A minimal MCAP writer (https://mcap.dev/spec, version 0): chunked, zstd, indexed.

    Why not ``mcap.writer.Writer``: its per-message cost (a dataclass and a dozen small
    writes per record) was ~10 us, two thirds of logging a ``/state`` record; here a
    message is one ``struct.pack`` appended to a bytearray (~1 us). The output is checked
    against the ``mcap`` package's own readers in tests/test_flightlog.py.

    Layout: magic, Header, then Schema, Channel and Metadata records written directly to
    the data section (outside chunks, so a damaged chunk never hides a channel), Chunks each
    followed by its Message Index records, Data End, then the summary section (schemas,
    channels, statistics, chunk and metadata indexes, summary offsets) and the Footer.
    """

    MAGIC = b"\x89MCAP0\r\n"
    _HEADER, _FOOTER, _SCHEMA, _CHANNEL, _MESSAGE, _CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
    _MESSAGE_INDEX, _CHUNK_INDEX, _STATISTICS, _METADATA = 0x07, 0x08, 0x0B, 0x0C
    _METADATA_INDEX, _SUMMARY_OFFSET, _DATA_END = 0x0D, 0x0E, 0x0F
    _MSG_HEAD = struct.Struct("<BQHIQQ")  # opcode, length, channel, sequence, log, publish

    def __init__(self, f: Any, library: str, chunk_size_bytes: int) -> None:
        self._f = f
        self._chunk_size = chunk_size_bytes
        self._zstd = zstandard.ZstdCompressor(level=3)
        self._chunk = bytearray()
        self._index: dict[int, list[int]] = {}  # channel -> flat [log_time, offset, ...]
        self._t_lo = self._t_hi = 0
        self._schemas: list[bytes] = []
        self._channels: list[bytes] = []
        self._chunk_indexes: list[bytes] = []
        self._metadata_indexes: list[bytes] = []
        self._counts: dict[int, int] = {}
        self._n_messages = self._n_chunks = 0
        self._t_first: int | None = None
        self._t_last = 0
        f.write(self.MAGIC)
        self._pos = len(self.MAGIC)
        self._emit(self._record(self._HEADER, _s("") + _s(library)))

    @staticmethod
    def _record(opcode: int, body: bytes) -> bytes:
        return struct.pack("<BQ", opcode, len(body)) + body

    def _emit(self, data: bytes) -> None:
        self._f.write(data)
        self._pos += len(data)

    def add_schema(self, name: str, encoding: str, data: bytes) -> int:
        sid = len(self._schemas) + 1
        rec = self._record(self._SCHEMA, struct.pack("<H", sid) + _s(name) + _s(encoding)
                           + struct.pack("<I", len(data)) + data)
        self._schemas.append(rec)
        self._emit(rec)
        return sid

    def add_channel(self, topic: str, schema_id: int, encoding: str) -> int:
        cid = len(self._channels) + 1
        rec = self._record(self._CHANNEL, struct.pack("<HH", cid, schema_id) + _s(topic)
                           + _s(encoding) + _map({}))
        self._channels.append(rec)
        self._counts[cid] = 0
        self._emit(rec)
        return cid

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        rec = self._record(self._METADATA, _s(name) + _map(data))
        self._metadata_indexes.append(self._record(
            self._METADATA_INDEX, struct.pack("<QQ", self._pos, len(rec)) + _s(name)))
        self._emit(rec)

    def add_message(self, channel: int, sequence: int, log_time: int, data: bytes) -> None:
        chunk = self._chunk
        if not chunk:
            self._t_lo = self._t_hi = log_time
        elif log_time < self._t_lo:
            self._t_lo = log_time
        elif log_time > self._t_hi:
            self._t_hi = log_time
        index = self._index.get(channel)
        if index is None:
            index = self._index[channel] = []
        index += (log_time, len(chunk))
        chunk += self._MSG_HEAD.pack(self._MESSAGE, 22 + len(data), channel, sequence,
                                     log_time, log_time)
        chunk += data
        self._counts[channel] += 1
        if len(chunk) > self._chunk_size:
            self.close_chunk()

    def close_chunk(self) -> None:
        """Compress and write the chunk in progress, then its message indexes."""
        if not self._chunk:
            return
        raw = bytes(self._chunk)
        packed = self._zstd.compress(raw)
        chunk_start = self._pos
        rec = self._record(self._CHUNK, struct.pack("<QQQI", self._t_lo, self._t_hi, len(raw),
                                                    zlib.crc32(raw))
                           + _s("zstd") + struct.pack("<Q", len(packed)) + packed)
        self._emit(rec)
        offsets: dict[int, int] = {}
        index_start = self._pos
        for channel, flat in sorted(self._index.items()):
            entries = struct.pack(f"<{len(flat)}Q", *flat)
            offsets[channel] = self._pos
            self._emit(self._record(self._MESSAGE_INDEX, struct.pack("<HI", channel, len(entries))
                                    + entries))
        idx_map = b"".join(struct.pack("<HQ", c, o) for c, o in offsets.items())
        self._chunk_indexes.append(self._record(self._CHUNK_INDEX, struct.pack(
            "<QQQQ", self._t_lo, self._t_hi, chunk_start, len(rec))
            + struct.pack("<I", len(idx_map)) + idx_map
            + struct.pack("<Q", self._pos - index_start) + _s("zstd")
            + struct.pack("<QQ", len(packed), len(raw))))
        self._n_messages += sum(len(v) for v in self._index.values()) // 2
        self._t_first = self._t_lo if self._t_first is None else min(self._t_first, self._t_lo)
        self._t_last = max(self._t_last, self._t_hi)
        self._n_chunks += 1
        self._chunk.clear()
        self._index.clear()

    def finish(self) -> None:
        """Close the chunk, write Data End, the summary section and the footer."""
        self.close_chunk()
        self._emit(self._record(self._DATA_END, struct.pack("<I", 0)))
        summary_start = self._pos
        groups: list[tuple[int, list[bytes]]] = [
            (self._SCHEMA, self._schemas), (self._CHANNEL, self._channels),
            (self._STATISTICS, [self._record(self._STATISTICS, struct.pack(
                "<QHIIIIQQ", self._n_messages, len(self._schemas), len(self._channels), 0,
                len(self._metadata_indexes), self._n_chunks, self._t_first or 0, self._t_last)
                + _counts_map(self._counts))]),
            (self._CHUNK_INDEX, self._chunk_indexes),
            (self._METADATA_INDEX, self._metadata_indexes),
        ]
        summary = bytearray()
        offsets = bytearray()
        for opcode, records in groups:
            block = b"".join(records)
            offsets += self._record(self._SUMMARY_OFFSET, struct.pack(
                "<BQQ", opcode, summary_start + len(summary), len(block)))
            summary += block
        offset_start = summary_start + len(summary)
        summary += offsets
        footer_head = struct.pack("<BQQQ", self._FOOTER, 20, summary_start, offset_start)
        crc = zlib.crc32(footer_head, zlib.crc32(summary))
        self._emit(bytes(summary) + footer_head + struct.pack("<I", crc) + self.MAGIC)


def _s(text: str) -> bytes:
    raw = text.encode()
    return struct.pack("<I", len(raw)) + raw


def _map(d: Mapping[str, str]) -> bytes:
    body = b"".join(_s(str(k)) + _s(str(v)) for k, v in d.items())
    return struct.pack("<I", len(body)) + body


def _counts_map(counts: Mapping[int, int]) -> bytes:
    body = b"".join(struct.pack("<HQ", c, n) for c, n in sorted(counts.items()))
    return struct.pack("<I", len(body)) + body


# --------------------------------------------------------------------------- writer


class RunLogger:
    """Writes one agent's MCAP flight log ``run_dir/<agent>.mcap``.

    Parameters
    ----------
    run_dir : str or Path
        Run folder; created if missing.
    agent : str
        Agent name (``[A-Za-z0-9_-]+``), e.g. ``"stand_on"`` or ``"give_way"``; the file name.
    chunk_close_s : float
        Upper bound [s of log time] between chunk closes, hence on the log lost by a kill.
        In ``(0, 60]``.
    metadata : mapping of str to str, optional
        Extra key/values stored in the format metadata record (scenario, seed, ...).
    chunk_size_bytes : int
        A chunk is also closed when its uncompressed size passes this.

    Notes
    -----
    Thread-safe (one lock around each write). Not pure: this is the shell that owns a file.
    A chunk is closed when a message *arrives* ``chunk_close_s`` after the last close; a
    writer that goes quiet for long should call :meth:`flush`.
    """

    def __init__(
        self,
        run_dir: str | os.PathLike[str],
        agent: str,
        *,
        chunk_close_s: float = 1.0,
        metadata: Mapping[str, str] | None = None,
        chunk_size_bytes: int = 1024 * 1024,
    ) -> None:
        if not isinstance(agent, str) or not _AGENT_RE.match(agent):
            raise ValueError(f"agent must match [A-Za-z0-9_-]+ (it names the file), got {agent!r}")
        if not (isinstance(chunk_close_s, int | float) and 0.0 < chunk_close_s <= 60.0):
            raise ValueError(f"chunk_close_s must be in (0, 60] s, got {chunk_close_s!r}")
        if not (isinstance(chunk_size_bytes, int) and chunk_size_bytes >= 1024):
            raise ValueError(f"chunk_size_bytes must be an int >= 1024, got {chunk_size_bytes!r}")
        self.run_dir = Path(run_dir)
        self.agent = agent
        self.path = self.run_dir / f"{agent}.mcap"
        self.chunk_close_s = float(chunk_close_s)
        self.nonfinite_count = 0
        self.message_count = 0
        self._lock = threading.Lock()
        self._channels: dict[str, int] = {}
        self._t_last_close = 0.0
        self._t_max = 0.0
        self._closed = False
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")  # noqa: SIM115 - owned until close()
        self._writer = _McapWriter(self._file, f"{FORMAT_NAME}/{FORMAT_VERSION}",
                                   chunk_size_bytes)
        meta = {"format": FORMAT_NAME, "format_version": str(FORMAT_VERSION), "agent": agent}
        for k, v in (metadata or {}).items():
            meta[str(k)] = str(v)
        self._writer.add_metadata(META_FORMAT, meta)
        self._file.flush()

    # -- generic ------------------------------------------------------------------------

    def log(self, topic: str, t: float, record: Mapping[str, Any]) -> None:
        """Log ``record`` (plus ``t``) on ``topic`` at log time ``t`` [s].

        Parameters
        ----------
        topic : str
            ``/name`` (lower case, digits, ``_``, nested with ``/``). Documented topics get
            their schema from :data:`TOPIC_SCHEMAS`.
        t : float
            Time on the run's common base [s], finite and >= 0.
        record : mapping
            JSON-able values; numpy arrays and scalars and dataclasses are converted,
            non-finite floats become null (counted in :attr:`nonfinite_count`).
        """
        t = _check_t(t)
        if type(topic) is not str or (topic not in self._channels
                                      and not _TOPIC_RE.match(topic)):
            raise ValueError(f"topic must match /[a-z0-9_]+(/...)*, got {topic!r}")
        if "t" in record and record["t"] != t:
            raise ValueError(f"{topic} record has t = {record['t']!r} but is logged at t = {t}")
        data, n_bad = _encode({"t": t, **record})
        with self._lock:
            if self._closed:
                raise ValueError(f"log {self.path} is closed; cannot log on {topic}")
            channel = self._channels.get(topic)
            if channel is None:
                channel = self._register(topic)
            self._writer.add_message(channel, self.message_count, round(t * 1e9), data)
            self.message_count += 1
            self.nonfinite_count += n_bad
            if t > self._t_max:
                self._t_max = t
            if self._t_max - self._t_last_close >= self.chunk_close_s:
                self._close_chunk()

    def _register(self, topic: str) -> int:
        schema = TOPIC_SCHEMAS.get(topic, _GENERIC_SCHEMA)
        schema_id = self._writer.add_schema(schema["title"], "jsonschema",
                                            json.dumps(schema).encode())
        channel = self._writer.add_channel(topic, schema_id, "json")
        self._channels[topic] = channel
        return channel

    def _close_chunk(self) -> None:
        self._writer.close_chunk()
        self._file.flush()  # to the OS: a killed process loses nothing written so far
        self._t_last_close = self._t_max

    def flush(self) -> None:
        """Close the chunk in progress now (e.g. before a long quiet period)."""
        with self._lock:
            if not self._closed:
                self._close_chunk()

    # -- documented topics --------------------------------------------------------------

    def state(self, t: float, p: Any, v: Any, p_est: Any, v_est: Any, **extra: Any) -> None:
        """``/state`` every control step: true and estimated position [m] and velocity [m/s].

        ``p, v, p_est, v_est`` are ENU vectors of shape (3,); ``extra`` adds fields such as
        ``q`` (attitude quaternion (w, x, y, z), body FLU -> world ENU) or ``omega_radps``.
        """
        self.log(
            "/state",
            t,
            {
                "p": _array("p", p, (3,)),
                "v": _array("v", v, (3,)),
                "p_est": _array("p_est", p_est, (3,)),
                "v_est": _array("v_est", v_est, (3,)),
                **extra,
            },
        )

    def setpoint(self, t: float, **fields: Any) -> None:
        """``/setpoint``: the command sent to the vehicle (attitude/thrust or rotor speeds).

        Field names carry units, e.g. ``q_sp`` (w, x, y, z), ``thrust_n``, ``thrust_norm``
        (the SET_ATTITUDE_TARGET value in [0, 1]), ``rotor_radps`` (4,).
        """
        self.log("/setpoint", t, fields)

    def trajectory(self, t: float, traj: Any) -> None:
        """``/trajectory`` on change: ``{"segments": [{"t0", "t1", "points"}]}`` or a Trajectory."""
        self.log("/trajectory", t, _trajectory_record(traj))

    def event(self, t: float, type: str, **details: Any) -> None:  # noqa: A002 - issue 5 name
        """``/events``: one event of the event generator (``type`` e.g. ``"request"``)."""
        if not isinstance(type, str) or not type:
            raise ValueError(f"event type must be a non-empty string, got {type!r}")
        self.log("/events", t, {"type": type, "details": details})

    def radio(
        self,
        t: float,
        direction: str,
        kind: str,
        seq: int,
        nbytes: int,
        delivered: bool | None = None,
        **extra: Any,
    ) -> None:
        """``/radio``: one packet, ``direction`` ``"tx"`` or ``"rx"``, ``kind`` its message type.

        ``delivered`` (tx only) says whether the channel delivered or lost it, when known
        (lockstep, emulator); None when the sender cannot know (flight).
        """
        if direction not in _RADIO_DIRECTIONS:
            raise ValueError(f"radio direction must be 'tx' or 'rx', got {direction!r}")
        if int(nbytes) < 0:
            raise ValueError(f"radio nbytes must be >= 0, got {nbytes!r}")
        record: dict[str, Any] = {"direction": direction, "kind": str(kind), "seq": int(seq),
                                  "bytes": int(nbytes)}
        if delivered is not None:
            record["delivered"] = bool(delivered)
        self.log("/radio", t, {**record, **extra})

    def prediction(self, t: float, ellipsoids: Iterable[Any], **extra: Any) -> None:
        """``/prediction``: ``P_S(t)`` as the intersection of ellipsoids.

        Each item is ``{"center": (3,), "shape": (3, 3)}``, a ``(center, Q)`` pair or an
        object with ``.center`` and ``.shape``; the set is ``(x - c)^T Q^-1 (x - c) <= 1`` [m].
        """
        self.log("/prediction", t, {"ellipsoids": [_ellipsoid_record(e) for e in ellipsoids],
                                    **extra})

    # -- lifetime -----------------------------------------------------------------------

    def close(self) -> None:
        """Write the summary section and close the file; idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._writer.add_metadata(
                META_CLOSE,
                {
                    "messages": str(self.message_count),
                    "nonfinite_values": str(self.nonfinite_count),
                    "t_max_s": repr(self._t_max),
                },
            )
            self._writer.finish()
            self._file.close()

    def __enter__(self) -> RunLogger:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _array(name: str, x: Any, shape: tuple[int, ...]) -> list:
    """``x`` checked to ``shape`` as nested float lists (orjson writes lists faster than
    small numpy arrays)."""
    a = x if type(x) is np.ndarray and x.dtype == np.float64 else np.asarray(x, dtype=float)
    if a.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {a.shape}")
    return a.tolist()


# --------------------------------------------------------------------------- summary


def write_summary(run_dir: str | os.PathLike[str], summary: Mapping[str, Any]) -> Path:
    """Write ``run_dir/summary.json`` atomically (temporary file, fsync, rename).

    Non-finite floats are written as null (JSON has no NaN). Returns the path.
    """
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    clean, _ = _sanitize(dict(summary))
    path = run_dir / SUMMARY_FILE
    tmp = run_dir / f".{SUMMARY_FILE}.{os.getpid()}.tmp"
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(clean, f, indent=2, sort_keys=True, allow_nan=False)
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path


# --------------------------------------------------------------------------- reader


class MissingTopicError(KeyError):
    """A topic the caller needs is not in the log (never logged, or lost to truncation)."""

    def __init__(self, path: Path, topic: str, available: Iterable[str]) -> None:
        self.path, self.topic, self.available = path, topic, sorted(available)
        super().__init__(
            f"{path.name}: topic {topic} missing (present: {', '.join(self.available) or 'none'})"
        )

    def __str__(self) -> str:
        return str(self.args[0])


class UnsupportedFormatError(ValueError):
    """The file is a newer major version of the run-folder format than this reader."""


@dataclass(frozen=True, slots=True)
class LossReport:
    """What reading one MCAP file could not recover.

    Attributes
    ----------
    complete : bool
        The footer was reached: the writer closed the file (nothing lost to a kill).
    file_bytes, good_bytes : int
        File size and end offset of the last record read intact [bytes].
    chunks_read, chunks_corrupt : int
        Chunks decoded; chunks skipped because their CRC or decompression failed.
    orphan_messages : int
        Messages whose channel definition was in a lost chunk.
    undecodable_messages : int
        Messages whose JSON did not parse.
    last_t : float or None
        Largest ``t`` [s] among messages read; None if none.
    error : str or None
        What ended reading early (exception type and text); None if complete.
    """

    complete: bool
    file_bytes: int
    good_bytes: int
    chunks_read: int
    chunks_corrupt: int
    orphan_messages: int
    undecodable_messages: int
    last_t: float | None
    error: str | None

    @property
    def lost_bytes(self) -> int:
        return self.file_bytes - self.good_bytes

    @property
    def anything_lost(self) -> bool:
        return (not self.complete or self.chunks_corrupt > 0 or self.orphan_messages > 0
                or self.undecodable_messages > 0)

    def describe(self) -> str:
        """One line for a report."""
        if not self.anything_lost:
            return "complete"
        parts = []
        if not self.complete:
            parts.append(
                f"truncated: {self.lost_bytes} of {self.file_bytes} bytes unread"
                f" after t = {self.last_t if self.last_t is not None else 'n/a'} s"
                f" ({self.error})"
            )
        if self.chunks_corrupt:
            parts.append(f"{self.chunks_corrupt} corrupt chunk(s) skipped")
        if self.orphan_messages:
            parts.append(f"{self.orphan_messages} message(s) without channel")
        if self.undecodable_messages:
            parts.append(f"{self.undecodable_messages} undecodable message(s)")
        return "; ".join(parts)


@dataclass(frozen=True, slots=True)
class AgentLog:
    """One agent's log as read back.

    Attributes
    ----------
    path : Path
    agent : str
        From the format metadata, else the file stem.
    format_version : int or None
        None when the format record was lost.
    metadata : dict of str to dict
        MCAP metadata records by name (``giveway.format``, ``giveway.close`` if closed).
    topics : dict of str to list of dict
        Records per topic, each with ``t`` [s], stably sorted by ``t``.
    lost : LossReport
    """

    path: Path
    agent: str
    format_version: int | None
    metadata: dict[str, dict[str, str]]
    topics: dict[str, list[dict[str, Any]]]
    lost: LossReport

    def has(self, topic: str) -> bool:
        return bool(self.topics.get(topic))

    def records(self, topic: str) -> list[dict[str, Any]]:
        """Records of ``topic``; raises :class:`MissingTopicError` naming it if absent."""
        recs = self.topics.get(topic)
        if not recs:
            raise MissingTopicError(self.path, topic, self.topics)
        return recs

    def column(self, topic: str, name: str) -> np.ndarray:
        """Field ``name`` of every record of ``topic`` as a float array.

        Shape ``(n,)`` for scalars, ``(n, *shape)`` for vectors; null and missing -> NaN.
        Raises :class:`MissingTopicError` if the topic is absent and ``KeyError`` naming
        the field if no record has it.
        """
        recs = self.records(topic)
        vals = [r.get(name) for r in recs]
        proto = next((v for v in vals if v is not None), None)
        if proto is None:
            raise KeyError(f"{self.path.name}: field {name!r} absent from every {topic} record")
        shape = np.shape(proto)
        if shape and None in vals:
            nan = [np.full(shape, np.nan).tolist()]
            vals = [nan[0] if v is None else v for v in vals]
        try:
            return np.array(vals, dtype=float)  # numpy turns a null (None) into NaN
        except (ValueError, TypeError):
            raise ValueError(f"{self.path.name}: field {name!r} of {topic} changes shape or "
                             f"is not numeric") from None


@dataclass(frozen=True, slots=True)
class Run:
    """A run folder: ``summary`` (None if absent or unreadable, see ``summary_error``)."""

    path: Path
    summary: dict[str, Any] | None
    summary_error: str | None
    agents: dict[str, AgentLog] = field(default_factory=dict)


@contextlib.contextmanager
def gc_paused() -> Iterator[None]:
    """Pause the cyclic garbage collector while bulk-loading or crunching log records.

    Hundreds of thousands of new dicts and lists trigger collection after collection, each
    re-walking every record already loaded: quadratic in the log length (measured: a third
    of the time of a 3-minute analysis). Log records hold no reference cycles, so nothing
    is lost by collecting once afterwards. Re-entrant.
    """
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was_enabled:
            gc.enable()


class _Truncated(Exception):
    """The file ends inside a record (or before the footer)."""


def _str_at(buf: bytes, off: int) -> tuple[str, int]:
    (n,) = struct.unpack_from("<I", buf, off)
    end = off + 4 + n
    if end > len(buf):
        raise ValueError("string runs past its record")
    return buf[off + 4 : end].decode(), end


def _map_at(buf: bytes, off: int) -> tuple[dict[str, str], int]:
    (n,) = struct.unpack_from("<I", buf, off)
    end, off, out = off + 4 + n, off + 4, {}
    while off < end:
        k, off = _str_at(buf, off)
        v, off = _str_at(buf, off)
        out[k] = v
    return out, end


def _iter_records(f: Any) -> Iterator[tuple[int, bytes]]:
    """Top-level ``(opcode, body)`` records after the magic; raises :class:`_Truncated`."""
    magic = f.read(len(_McapWriter.MAGIC))
    if magic != _McapWriter.MAGIC:
        raise _Truncated("no MCAP magic" if len(magic) < 8 else f"not an MCAP file ({magic!r})")
    while True:
        head = f.read(9)
        if len(head) < 9:
            raise _Truncated("file ends before the footer" if not head else "cut in a record")
        opcode, length = struct.unpack("<BQ", head)
        if length > _RECORD_SIZE_LIMIT_BYTES:
            raise _Truncated(f"record length {length} bytes is implausible (corrupt length)")
        body = f.read(length)
        if len(body) < length:
            raise _Truncated(f"cut in a record (opcode 0x{opcode:02x})")
        yield opcode, body
        if opcode == _McapWriter._FOOTER:
            return


def _chunk_payload(body: bytes) -> bytes:
    """The uncompressed records of a Chunk record; raises on a CRC or codec failure."""
    _, _, size, crc = struct.unpack_from("<QQQI", body, 0)
    compression, off = _str_at(body, 28)
    (n,) = struct.unpack_from("<Q", body, off)
    data = body[off + 8 : off + 8 + n]
    if compression == "zstd":
        data = zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    elif compression == "lz4":
        import lz4.frame  # files from other MCAP writers; not a dependency of ours

        data = lz4.frame.decompress(data)
    elif compression:
        raise ValueError(f"unsupported chunk compression {compression!r}")
    if len(data) != size or (crc and zlib.crc32(data) != crc):
        raise ValueError("chunk CRC or size mismatch")
    return data


def _iter_inner(data: bytes) -> Iterator[tuple[int, int, int]]:
    """``(opcode, start, end)`` of each record inside an uncompressed chunk."""
    off, n = 0, len(data)
    while off < n:
        opcode, length = struct.unpack_from("<BQ", data, off)
        end = off + 9 + length
        if end > n:
            raise ValueError("record runs past its chunk")
        yield opcode, off + 9, end
        off = end


def read_agent_log(path: str | os.PathLike[str]) -> AgentLog:
    """Read one agent's MCAP log, recovering what a kill or corruption left.

    The file is read sequentially, record by record, as reliability.md prescribes for a
    damaged file (the ``NonSeekingReader(log_time_order=False)`` way; parsed here directly,
    ~10x faster than the ``mcap`` package's record objects, and tested against it). A chunk
    is taken whole or not at all: one that fails its CRC or decompression is counted and
    skipped; the first unreadable record ends the reading.

    Parameters
    ----------
    path : str or Path
        ``<agent>.mcap``.

    Returns
    -------
    AgentLog
        Every message of every intact chunk, with a :class:`LossReport`.

    Raises
    ------
    FileNotFoundError
        No such file.
    UnsupportedFormatError
        A newer major format version.
    """
    path = Path(path)
    file_bytes = path.stat().st_size
    topic_of: dict[int, str] = {}  # channel id -> topic
    metadata: dict[str, dict[str, str]] = {}
    raw: dict[str, list[dict[str, Any]]] = {}
    counts = {"chunks": 0, "corrupt": 0, "orphans": 0, "undecodable": 0}
    complete = False
    error: str | None = None
    good_bytes = 0
    loads = orjson.loads
    channel_at = struct.Struct("<HH").unpack_from
    channel_id = struct.Struct("<H").unpack_from

    def append(topic: str, rec: dict[str, Any]) -> None:
        bucket = raw.get(topic)
        if bucket is None:
            bucket = raw[topic] = []
        bucket.append(rec)

    def take(buf: bytes, opcode: int, start: int, end: int) -> None:
        if opcode == _McapWriter._MESSAGE:
            (cid,) = struct.unpack_from("<H", buf, start)
            topic = topic_of.get(cid)
            if topic is None:
                counts["orphans"] += 1
                return
            try:
                rec = loads(buf[start + 22 : end])
            except orjson.JSONDecodeError:
                rec = None
            if not (type(rec) is dict and type(rec.get("t")) in (float, int)):
                counts["undecodable"] += 1
                return
            append(topic, rec)
        elif opcode == _McapWriter._CHANNEL:
            cid, _ = channel_at(buf, start)
            topic_of[cid] = _str_at(buf, start + 4)[0]

    with open(path, "rb") as f, gc_paused():
        try:
            for opcode, body in _iter_records(f):
                if opcode == _McapWriter._CHUNK:
                    try:
                        data = _chunk_payload(body)
                        inner = list(_iter_inner(data))
                    except Exception:  # noqa: BLE001 - any decode failure = one bad chunk
                        counts["corrupt"] += 1
                    else:
                        counts["chunks"] += 1
                        for op, a, b in inner:
                            # The hot loop (one pass per message): messages inline.
                            if op != _McapWriter._MESSAGE:
                                take(data, op, a, b)
                                continue
                            topic = topic_of.get(channel_id(data, a)[0])
                            try:
                                rec = loads(data[a + 22 : b]) if topic is not None else None
                            except orjson.JSONDecodeError:
                                rec = None
                            if type(rec) is dict and type(rec.get("t")) in (float, int):
                                append(topic, rec)
                            else:
                                take(data, op, a, b)  # counts it as orphan or undecodable
                elif opcode == _McapWriter._METADATA:
                    name, off = _str_at(body, 0)
                    metadata[name] = _map_at(body, off)[0]
                elif opcode == _McapWriter._FOOTER:
                    complete = True
                else:
                    take(body, opcode, 0, len(body))  # channels outside chunks
                good_bytes = f.tell()
            good_bytes = file_bytes
        except _Truncated as exc:
            error = str(exc)
        except Exception as exc:  # noqa: BLE001 - a damaged record may fail in any parser
            # A garbage length or string surfaces as struct.error, UnicodeDecodeError,
            # ValueError ...: all mean "no more intact data from here on".
            error = f"{type(exc).__name__}: {exc}"
    if not complete and error is None:
        error = "no footer"

    fmt = metadata.get(META_FORMAT)
    version: int | None = None
    agent = path.stem
    if fmt is not None:
        try:
            version = int(fmt.get("format_version", ""))
        except ValueError:
            version = None
        if version is not None and version > FORMAT_VERSION:
            raise UnsupportedFormatError(
                f"{path}: run-folder format version {version} is newer than this reader "
                f"({FORMAT_VERSION}); upgrade giveway"
            )
        agent = fmt.get("agent", agent)
    topics = {k: sorted(v, key=lambda r: r["t"]) for k, v in raw.items()}
    last_t = max((v[-1]["t"] for v in topics.values()), default=None)
    lost = LossReport(
        complete=complete,
        file_bytes=file_bytes,
        good_bytes=min(good_bytes, file_bytes),
        chunks_read=counts["chunks"],
        chunks_corrupt=counts["corrupt"],
        orphan_messages=counts["orphans"],
        undecodable_messages=counts["undecodable"],
        last_t=last_t,
        error=error,
    )
    return AgentLog(path, agent, version, metadata, topics, lost)


def read_run(run_dir: str | os.PathLike[str]) -> Run:
    """Read a run folder: ``summary.json`` and every ``<agent>.mcap``.

    Raises
    ------
    FileNotFoundError
        ``run_dir`` is not a directory or holds no ``.mcap`` file and no summary.
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise FileNotFoundError(f"run folder {run_dir} does not exist")
    summary: dict[str, Any] | None = None
    summary_error: str | None = None
    spath = run_dir / SUMMARY_FILE
    if spath.exists():
        try:
            loaded = json.loads(spath.read_text(encoding="utf-8"))
            if isinstance(loaded, dict):
                summary = loaded
            else:
                summary_error = f"{SUMMARY_FILE} is not a JSON object"
        except (OSError, ValueError) as exc:
            summary_error = f"{SUMMARY_FILE} unreadable: {exc}"
    else:
        summary_error = f"{SUMMARY_FILE} missing (run killed before its end?)"
    agents = {}
    for p in sorted(run_dir.glob("*.mcap")):
        log = read_agent_log(p)
        agents[log.agent] = log
    if not agents and summary is None:
        raise FileNotFoundError(f"{run_dir} holds neither {SUMMARY_FILE} nor any .mcap log")
    return Run(run_dir, summary, summary_error, agents)
