"""MCAP files of JSON messages, written and read without the ``mcap`` package's record objects.

This is the container layer under ``onboard.logs.flightlog`` (the run folder's format, topics and
schemas live there; ``docs/run-folder.md`` documents both): record framing by opcode and
length, chunk building with zstd and CRC, the message, chunk and metadata indexes and the
summary section on the way out (:class:`McapWriter`); on the way in, a damage-tolerant
sequential parser that keeps every intact chunk of a truncated or corrupt file and says
what was lost (:func:`read_json_messages`, :class:`LossReport`). The JSON encoding of a
message body (:func:`encode_json`, non-finite floats as null and counted) is here too, as
the counterpart of the parser's decoding.

Why by hand: the ``mcap`` package's record objects cost ~10 us per message each way, which
at 250 Hz on three topics and two agents was most of a lockstep run's time. Files are
checked against the ``mcap`` package's readers in tests/test_flightlog.py.
"""

from __future__ import annotations

import contextlib
import dataclasses
import gc
import math
import os
import struct
import zlib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import orjson
import zstandard

__all__ = [
    "LossReport",
    "McapWriter",
    "encode_json",
    "gc_paused",
    "jsonable",
    "read_json_messages",
]

MAGIC = b"\x89MCAP0\r\n"
# Record opcodes (https://mcap.dev/spec#records).
_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL = 0x01, 0x02, 0x03, 0x04
_OP_MESSAGE, _OP_CHUNK, _OP_MESSAGE_INDEX, _OP_CHUNK_INDEX = 0x05, 0x06, 0x07, 0x08
_OP_STATISTICS, _OP_METADATA, _OP_METADATA_INDEX = 0x0B, 0x0C, 0x0D
_OP_SUMMARY_OFFSET, _OP_DATA_END = 0x0E, 0x0F
# A corrupt length field must not make the reader allocate gigabytes: no record we write
# comes near this (chunks are closed at ~1 MiB).
_RECORD_SIZE_LIMIT_BYTES = 256 * 2**20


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


def encode_json(record: Mapping[str, Any]) -> tuple[bytes, int]:
    """Compact JSON of ``record`` and the number of non-finite floats written as null."""
    data = orjson.dumps(record, default=_json_default, option=_ORJSON_OPTIONS)
    # No "null" in the text means no non-finite value: only then is the walk skipped.
    return data, (_sanitize(record)[1] if b"null" in data else 0)


# --------------------------------------------------------------------------- writer


class McapWriter:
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
        f.write(MAGIC)
        self._pos = len(MAGIC)
        self._emit(self._record(_OP_HEADER, _s("") + _s(library)))

    @staticmethod
    def _record(opcode: int, body: bytes) -> bytes:
        return struct.pack("<BQ", opcode, len(body)) + body

    def _emit(self, data: bytes) -> None:
        self._f.write(data)
        self._pos += len(data)

    def add_schema(self, name: str, encoding: str, data: bytes) -> int:
        sid = len(self._schemas) + 1
        rec = self._record(_OP_SCHEMA, struct.pack("<H", sid) + _s(name) + _s(encoding)
                           + struct.pack("<I", len(data)) + data)
        self._schemas.append(rec)
        self._emit(rec)
        return sid

    def add_channel(self, topic: str, schema_id: int, encoding: str) -> int:
        cid = len(self._channels) + 1
        rec = self._record(_OP_CHANNEL, struct.pack("<HH", cid, schema_id) + _s(topic)
                           + _s(encoding) + _map({}))
        self._channels.append(rec)
        self._counts[cid] = 0
        self._emit(rec)
        return cid

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        rec = self._record(_OP_METADATA, _s(name) + _map(data))
        self._metadata_indexes.append(self._record(
            _OP_METADATA_INDEX, struct.pack("<QQ", self._pos, len(rec)) + _s(name)))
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
        chunk += self._MSG_HEAD.pack(_OP_MESSAGE, 22 + len(data), channel, sequence,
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
        rec = self._record(_OP_CHUNK, struct.pack("<QQQI", self._t_lo, self._t_hi, len(raw),
                                                    zlib.crc32(raw))
                           + _s("zstd") + struct.pack("<Q", len(packed)) + packed)
        self._emit(rec)
        offsets: dict[int, int] = {}
        index_start = self._pos
        for channel, flat in sorted(self._index.items()):
            entries = struct.pack(f"<{len(flat)}Q", *flat)
            offsets[channel] = self._pos
            self._emit(self._record(_OP_MESSAGE_INDEX, struct.pack("<HI", channel, len(entries))
                                    + entries))
        idx_map = b"".join(struct.pack("<HQ", c, o) for c, o in offsets.items())
        self._chunk_indexes.append(self._record(_OP_CHUNK_INDEX, struct.pack(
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
        self._emit(self._record(_OP_DATA_END, struct.pack("<I", 0)))
        summary_start = self._pos
        groups: list[tuple[int, list[bytes]]] = [
            (_OP_SCHEMA, self._schemas), (_OP_CHANNEL, self._channels),
            (_OP_STATISTICS, [self._record(_OP_STATISTICS, struct.pack(
                "<QHIIIIQQ", self._n_messages, len(self._schemas), len(self._channels), 0,
                len(self._metadata_indexes), self._n_chunks, self._t_first or 0, self._t_last)
                + _counts_map(self._counts))]),
            (_OP_CHUNK_INDEX, self._chunk_indexes),
            (_OP_METADATA_INDEX, self._metadata_indexes),
        ]
        summary = bytearray()
        offsets = bytearray()
        for opcode, records in groups:
            block = b"".join(records)
            offsets += self._record(_OP_SUMMARY_OFFSET, struct.pack(
                "<BQQ", opcode, summary_start + len(summary), len(block)))
            summary += block
        offset_start = summary_start + len(summary)
        summary += offsets
        footer_head = struct.pack("<BQQQ", _OP_FOOTER, 20, summary_start, offset_start)
        crc = zlib.crc32(footer_head, zlib.crc32(summary))
        self._emit(bytes(summary) + footer_head + struct.pack("<I", crc) + MAGIC)


def _s(text: str) -> bytes:
    raw = text.encode()
    return struct.pack("<I", len(raw)) + raw


def _map(d: Mapping[str, str]) -> bytes:
    body = b"".join(_s(str(k)) + _s(str(v)) for k, v in d.items())
    return struct.pack("<I", len(body)) + body


def _counts_map(counts: Mapping[int, int]) -> bytes:
    body = b"".join(struct.pack("<HQ", c, n) for c, n in sorted(counts.items()))
    return struct.pack("<I", len(body)) + body


# --------------------------------------------------------------------------- reader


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
    magic = f.read(len(MAGIC))
    if magic != MAGIC:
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
        if opcode == _OP_FOOTER:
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
        try:  # files from other MCAP writers; lz4 is not a dependency of ours
            import lz4.frame
        except ImportError as exc:
            raise ValueError("lz4-compressed chunk: pip install lz4 to read it") from exc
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


def read_json_messages(
    path: str | os.PathLike[str],
) -> tuple[dict[str, list[dict[str, Any]]], dict[str, dict[str, str]], LossReport]:
    """Read an MCAP file of JSON messages, recovering what a kill or corruption left.

    The file is read sequentially, record by record, as reliability.md prescribes for a
    damaged file (the ``NonSeekingReader(log_time_order=False)`` way; parsed here directly,
    ~10x faster than the ``mcap`` package's record objects, and tested against it). A chunk
    is taken whole or not at all: one that fails its CRC or decompression is counted and
    skipped; the first unreadable record ends the reading. A message counts only if its
    JSON is an object with a numeric ``t`` [s].

    Parameters
    ----------
    path : str or Path
        The ``.mcap`` file.

    Returns
    -------
    topics : dict of str to list of dict
        Every message of every intact chunk, per topic, stably sorted by ``t``.
    metadata : dict of str to dict of str to str
        Metadata records by name.
    lost : LossReport
        What could not be recovered.

    Raises
    ------
    FileNotFoundError
        No such file.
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
        if opcode == _OP_MESSAGE:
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
        elif opcode == _OP_CHANNEL:
            cid, _ = channel_at(buf, start)
            topic_of[cid] = _str_at(buf, start + 4)[0]

    with open(path, "rb") as f, gc_paused():
        try:
            for opcode, body in _iter_records(f):
                if opcode == _OP_CHUNK:
                    try:
                        data = _chunk_payload(body)
                        inner = list(_iter_inner(data))
                    except Exception:  # noqa: BLE001 - any decode failure = one bad chunk
                        counts["corrupt"] += 1
                    else:
                        counts["chunks"] += 1
                        for op, a, b in inner:
                            # The hot loop (one pass per message): messages inline.
                            if op != _OP_MESSAGE:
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
                elif opcode == _OP_METADATA:
                    name, off = _str_at(body, 0)
                    metadata[name] = _map_at(body, off)[0]
                elif opcode == _OP_FOOTER:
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
    return topics, metadata, lost

