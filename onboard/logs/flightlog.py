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
(the ``NonSeekingReader(log_time_order=False)`` way of reliability.md): a truncated or
corrupt file yields every intact chunk before the damage, and a ``LossReport`` says what
was lost. ``read_run(run_dir)`` reads ``summary.json`` and every agent.

The MCAP records themselves (framing, chunks, CRC, indexes, the damage-tolerant parser)
and the JSON encoding of a message are in ``onboard.logs.mcap_io``; ``LossReport``,
``gc_paused`` and ``jsonable`` are defined there and exported from here too.
"""

from __future__ import annotations

import json
import math
import os
import re
import threading
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from onboard.logs.foxglove_json import (
    FOXGLOVE_PERIOD_S,
    FOXGLOVE_SCHEMAS,
    pose_in_frame,
    prediction_scene,
)
from onboard.logs.mcap_io import (
    LossReport,
    McapWriter,
    encode_json,
    jsonable,
    read_json_messages,
)

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "TOPIC_SCHEMAS",
    "AgentLog",
    "MissingTopicError",
    "Run",
    "RunLogger",
    "UnsupportedFormatError",
    "read_agent_log",
    "read_run",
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

_TOPIC_RE = re.compile(r"^/[a-z0-9_]+(/[a-z0-9_]+)*$")
_AGENT_RE = re.compile(r"^[A-Za-z0-9_-]+$")
_RADIO_DIRECTIONS = ("tx", "rx")
#: ``kind`` of a ``/trajectory`` record: Bézier in ENU (the default when absent) or (phi, z).
TRAJECTORY_KINDS = ("cartesian", "cylindrical")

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
            },
            "kind": {"enum": list(TRAJECTORY_KINDS)},
            "radius_m": {"type": "number", "exclusiveMinimum": 0},
            "center_m": {"type": "array", "items": _NUM, "minItems": 2, "maxItems": 2},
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
    "/clock": _object("giveway.Clock", {"offset_s": _NUM, "bound_s": _NUM},
                      ["offset_s", "bound_s"]),
    "/loop": _object("giveway.Loop", {}, []),
    "/mode": _object(
        "giveway.Mode",
        {
            "t_s": {**_T, "description": "time of the change [s] (< 0 before the mission)"},
            "phase": {"type": "string", "description": "the onboard supervisor's phase"},
            "mode": {"type": ["string", "null"], "description": "the autopilot's mode"},
            "armed": {"type": ["boolean", "null"]},
        },
        ["t_s", "phase"],
    ),
    "/estimate": _object("giveway.Estimate", {}, []),
}
TOPIC_SCHEMAS.update(FOXGLOVE_SCHEMAS)
_GENERIC_SCHEMA = _object("giveway.Record", {}, [])


# --------------------------------------------------------------------------- records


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


def _segment_records(segments: Iterable[Any]) -> list[dict[str, Any]]:
    return [{"t0": float(s.t0), "t1": float(s.t1), "points": np.asarray(s.points).tolist()}
            for s in segments]


def _trajectory_record(traj: Any) -> dict[str, Any]:
    """A trajectory as its ``/trajectory`` record (docs/run-folder.md).

    Cartesian: ``{"segments": [{"t0", "t1", "points"}]}``, Bézier control points in ENU [m].
    Cylindrical (``onboard.trajectories.cylindrical.CylindricalTrajectory``, the formation):
    ``{"kind": "cylindrical", "radius_m", "center_m": [x, y], "segments"}`` whose control
    points are ``(phi [rad], z [m])``; the position is ``center + r (cos phi, sin phi), z``.
    Accepts the dict itself or either trajectory (duck-typed on ``.segments``, resp.
    ``.phase_z``, ``.radius_m``, ``.center_m``), so callers do not each write the conversion.
    """
    if isinstance(traj, Mapping):
        if "segments" not in traj:
            raise ValueError("trajectory record needs a 'segments' list")
        if traj.get("kind", "cartesian") not in TRAJECTORY_KINDS:
            raise ValueError(f"trajectory record kind must be one of {TRAJECTORY_KINDS}, "
                             f"got {traj.get('kind')!r}")
        return dict(traj)
    phase_z = getattr(traj, "phase_z", None)
    if phase_z is not None and hasattr(traj, "radius_m") and hasattr(traj, "center_m"):
        return {"kind": "cylindrical", "radius_m": float(traj.radius_m),
                "center_m": [float(x) for x in np.asarray(traj.center_m).reshape(-1)[:2]],
                "segments": _segment_records(phase_z.segments)}
    segments = getattr(traj, "segments", None)
    if segments is None:
        raise ValueError(
            f"trajectory must be a mapping with 'segments', have .segments or be cylindrical "
            f"(.phase_z, .radius_m, .center_m), got {type(traj).__name__}"
        )
    return {"segments": _segment_records(segments)}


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
        # Next log time of each /foxglove topic (docs/run-folder.md: 10 Hz beside its source).
        self._foxglove_due = {"/foxglove/pose": 0.0, "/foxglove/p_s": 0.0}
        self._closed = False
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")  # noqa: SIM115 - owned until close()
        self._writer = McapWriter(self._file, f"{FORMAT_NAME}/{FORMAT_VERSION}",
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
        data, n_bad = encode_json({"t": t, **record})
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
        if self._foxglove_is_due("/foxglove/pose", t):
            self.log("/foxglove/pose", t, pose_in_frame(t, _array("p", p, (3,))))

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
        records = [_ellipsoid_record(e) for e in ellipsoids]
        self.log("/prediction", t, {"ellipsoids": records, **extra})
        if self._foxglove_is_due("/foxglove/p_s", t) and all(
                math.isfinite(x) for e in records for x in np.ravel(e["shape"])):
            self.log("/foxglove/p_s", t, prediction_scene(t, records))

    def _foxglove_is_due(self, topic: str, t: float) -> bool:
        if t < self._foxglove_due[topic]:
            return False
        # On the grid k * period (a late step does not shift the later ones).
        self._foxglove_due[topic] = (math.floor(t / FOXGLOVE_PERIOD_S + 1e-6) + 1
                                     ) * FOXGLOVE_PERIOD_S - 1e-9
        return True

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
    clean = jsonable(dict(summary))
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


def read_agent_log(path: str | os.PathLike[str]) -> AgentLog:
    """Read one agent's MCAP log, recovering what a kill or corruption left.

    The file is read sequentially, record by record, as reliability.md prescribes for a
    damaged file (``onboard.logs.mcap_io.read_json_messages``): a chunk is taken whole or not at
    all, one that fails its CRC or decompression is counted and skipped, the first
    unreadable record ends the reading.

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
    topics, metadata, lost = read_json_messages(path)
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
