"""Radio emulator: a UDP relay on loopback that drops and delays datagrams by the channel model.

On the bench each agent's :class:`onboard.runtime.radio.UdpRadio` sends to *its* port of the
emulator instead of to the peer; the emulator asks the channel link of that direction
(``sim_bridge.radio.channel_sim.GilbertElliottLink``, the same sampled channel the lockstep
simulator uses) whether and when the datagram arrives, and forwards it to the other agent
after ``delay_s``, or drops it. The distance ``d`` and relative speed that drive the link
come from "truth" datagrams that the simulated vehicles send to the truth port
(:func:`pack_truth`), extrapolated with their velocity to the moment of each packet.

Outputs, in ``out_dir``: ``emulator_applied.json`` -- written before the first datagram,
the channel as the links use it (parameters after ``channel_overrides``, loss override,
outages, extra delay, seed, epoch), so a bench can check what it asked for --
``packets.jsonl`` -- one record per relayed datagram in the packet
trace format of docs/channel.md (``t, d_m, delivered, delay_s`` plus ``direction``,
``v_rel_mps``, ``attempts``, ``bytes``, ``outage``), flushed every second -- and, on exit,
``emulator_stats.json`` (per direction: sent, delivered, dropped, loss rate, model delay
quantiles and how late the relay forwarded against the model time).

``python -m sim_bridge.radio.emulator --config FILE [--seed N] [--out DIR] [--epoch T]``
runs it until SIGINT/SIGTERM; :func:`run_emulator` is the same loop for in-process use.
The loop never blocks on one socket: one ``select`` over all of them with a timeout set by
the next due forward.
"""

from __future__ import annotations

import argparse
import heapq
import json
import math
import os
import selectors
import signal
import socket
import struct
import sys
import threading
import time
import tomllib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Protocol

import numpy as np

# --------------------------------------------------------------------- truth datagrams

TRUTH_MAGIC = b"GWTR"
TRUTH_VERSION = 1
_TRUTH = struct.Struct("<4sBHd3d3d")  # magic, version, sysid, t_s, p_m (ENU), v_mps (ENU)
TRUTH_BYTES = _TRUTH.size


class TruthError(ValueError):
    """A truth datagram that is not one (size, magic, version, non-finite values)."""


@dataclass(frozen=True, slots=True, eq=False)
class Truth:
    """True state of one vehicle: ``sysid``, time ``t_s`` [s, vehicle clock], position
    ``p_m`` (3,) [m] and velocity ``v_mps`` (3,) [m/s], ENU world frame."""

    sysid: int
    t_s: float
    p_m: np.ndarray
    v_mps: np.ndarray


def pack_truth(sysid: int, t_s: float, p_m: Sequence[float], v_mps: Sequence[float]) -> bytes:
    """Truth datagram (63 bytes) for the emulator's truth port; ENU, SI units."""
    if not 0 <= int(sysid) <= 0xFFFF:
        raise ValueError(f"sysid must be in [0, 65535], got {sysid}")
    p, v = [float(x) for x in p_m], [float(x) for x in v_mps]
    if len(p) != 3 or len(v) != 3:
        raise ValueError("p_m and v_mps must have 3 components (ENU)")
    return _TRUTH.pack(TRUTH_MAGIC, TRUTH_VERSION, int(sysid), float(t_s), *p, *v)


def unpack_truth(data: bytes) -> Truth:
    """Inverse of :func:`pack_truth`; raises :class:`TruthError` on anything else."""
    if len(data) != TRUTH_BYTES:
        raise TruthError(f"truth datagram must be {TRUTH_BYTES} bytes, got {len(data)}")
    magic, version, sysid, t_s, *vals = _TRUTH.unpack(data)
    if magic != TRUTH_MAGIC or version != TRUTH_VERSION:
        raise TruthError("not a truth datagram of version 1")
    if not all(math.isfinite(x) for x in (t_s, *vals)):
        raise TruthError("truth datagram with non-finite values")
    return Truth(sysid, t_s, np.array(vals[:3]), np.array(vals[3:]))


# ------------------------------------------------------------------------ the channel


class Link(Protocol):
    """One direction of the channel: ``GilbertElliottLink`` or :class:`IdealLink`."""

    def transmit(self, t: float, d_m: float, v_rel_mps: float, nbytes: int = 0,
                 sender: int = 0) -> Any:
        """Returns an object with ``delivered: bool``, ``delay_s: float``, ``attempts``
        (``nbytes`` and ``sender``: airtime, TDM window and size-dependent loss)."""
        ...


@dataclass(frozen=True, slots=True)
class IdealDelivery:
    delivered: bool
    delay_s: float
    attempts: int


@dataclass(frozen=True, slots=True)
class IdealLink:
    """The null channel: every datagram arrives after a constant ``delay_s`` [s]."""

    delay_s: float = 0.0

    def transmit(self, t: float, d_m: float, v_rel_mps: float, nbytes: int = 0,
                 sender: int = 0) -> IdealDelivery:
        return IdealDelivery(True, self.delay_s, 1)


# ---------------------------------------------------------------------------- config


class EmulatorConfigError(ValueError):
    """A bad emulator config field; the message names it and its allowed range."""


@dataclass(frozen=True, slots=True)
class AgentPort:
    """One agent as the emulator sees it.

    ``listen_port``: the emulator port this agent sends to (its radio's ``peer_addr``);
    ``forward_to``: the agent radio's own address, where the other agent's datagrams go.
    """

    name: str
    sysid: int
    listen_port: int
    forward_to: tuple[str, int]


@dataclass(frozen=True, slots=True)
class EmulatorConfig:
    """What :func:`run_emulator` needs (TOML layout in docs/messages.md).

    Attributes
    ----------
    agents : tuple of two AgentPort
    host : str
        Address the emulator's sockets bind to.
    truth_port : int
        Port for :func:`pack_truth` datagrams (0: any free port).
    channel : str
        Channel file name or path for ``load_channel``, or ``"ideal"`` (:class:`IdealLink`).
    seed : int
        Seeds both directions' links (independent streams).
    out_dir : Path or None
        Where ``packets.jsonl`` and ``emulator_stats.json`` go; None writes nothing.
    default_distance_m : float
        Distance used until both vehicles have sent truth [m].
    extra_delay_s : float
        Constant delay added to every delivered datagram [s].
    loss_override : (p_loss, mean_burst_len, replace) or None
        Forced per-attempt loss of the scenario studies, passed to the link as
        ``sim_bridge.radio.channel_sim.LossOverride`` (``replace``: ignore the physical channel).
    channel_overrides : tuple of (field, value)
        Channel-parameter fields replaced by value (a scenario's ``channel.overrides``),
        applied with ``ChannelParams.replace``; an unknown field is refused at start.
    outages : tuple of (t0_s, t1_s, loss)
        Forced loss windows on the run's time base (a scenario's ``channel.outages``): a
        datagram sent at ``t0_s <= t < t1_s`` that the link delivers is dropped with
        probability ``loss``, as in the lockstep simulator.
    reciprocal : bool
        One link for both directions (see :func:`default_links`).
    max_in_flight : int
        Datagrams held for delayed forwarding; beyond it new ones are dropped (counted).
    run_epoch_unix_s : float or None
        UNIX time of the run's ``t = 0`` (the bench's common time base, as the onboard
        processes use it); None: ``t = 0`` when the emulator starts.
    """

    agents: tuple[AgentPort, AgentPort]
    host: str = "127.0.0.1"
    truth_port: int = 14600
    channel: str = "default"
    seed: int = 0
    out_dir: Path | None = None
    default_distance_m: float = 10.0
    extra_delay_s: float = 0.0
    loss_override: tuple[float, float, bool] | None = None
    reciprocal: bool = True
    max_in_flight: int = 4096
    run_epoch_unix_s: float | None = None
    channel_overrides: tuple[tuple[str, float], ...] = ()
    outages: tuple[tuple[float, float, float], ...] = ()

    def __post_init__(self) -> None:
        if len(self.agents) != 2:
            raise EmulatorConfigError(f"agents: exactly 2 needed, got {len(self.agents)}")
        a, b = self.agents
        if a.sysid == b.sysid:
            raise EmulatorConfigError(f"agents[].sysid must differ, both are {a.sysid}")
        for i, ag in enumerate(self.agents):
            _port(ag.listen_port, f"agents[{i}].listen_port", allow_zero=True)
            _port(ag.forward_to[1], f"agents[{i}].forward_to")
        _port(self.truth_port, "truth_port", allow_zero=True)
        if self.run_epoch_unix_s is not None and not (
                isinstance(self.run_epoch_unix_s, int | float)
                and math.isfinite(self.run_epoch_unix_s) and self.run_epoch_unix_s >= 0):
            raise EmulatorConfigError(f"run_epoch_unix_s must be a UNIX time >= 0, got "
                                      f"{self.run_epoch_unix_s!r}")
        for name, lo, hi in (("default_distance_m", 0.0, 1e6), ("extra_delay_s", 0.0, 60.0)):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and lo <= v <= hi):
                raise EmulatorConfigError(f"{name} must be in [{lo}, {hi}], got {v!r}")
        if self.loss_override is not None:
            p, burst, _ = self.loss_override
            # LossOverride itself checks that a chain with this burst length exists
            if not (0.0 <= p < 1.0 and burst >= 1.0):
                raise EmulatorConfigError(
                    f"loss_override needs p_loss in [0, 1) and mean_burst_len >= 1, "
                    f"got {self.loss_override}")
        for i, (t0, t1, loss) in enumerate(self.outages):
            if not (0.0 <= t0 < t1 <= 3600.0 and 0.0 <= loss <= 1.0):
                raise EmulatorConfigError(
                    f"outages[{i}] needs 0 <= t0_s < t1_s <= 3600 and loss in [0, 1], got "
                    f"t0_s={t0!r}, t1_s={t1!r}, loss={loss!r}")
        for name, value in self.channel_overrides:
            if not (isinstance(value, int | float) and math.isfinite(value)):
                raise EmulatorConfigError(f"channel_overrides.{name} must be a finite number, "
                                          f"got {value!r}")
            if self.channel == "ideal":
                raise EmulatorConfigError(f"channel_overrides.{name}: the ideal channel has "
                                          f"no parameters to override")
        if not 1 <= self.max_in_flight <= 1_000_000:
            raise EmulatorConfigError(f"max_in_flight must be in [1, 1e6], got "
                                      f"{self.max_in_flight}")


def _port(value: Any, name: str, allow_zero: bool = False) -> int:
    lo = 0 if allow_zero else 1
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= 65535:
        raise EmulatorConfigError(f"{name} must be an integer port in [{lo}, 65535], "
                                  f"got {value!r}")
    return value


def _host_port(text: Any, name: str) -> tuple[str, int]:
    host, colon, port = str(text).rpartition(":")
    if not (isinstance(text, str) and colon and host and port.isdigit()):
        raise EmulatorConfigError(f"{name} must be 'host:port', got {text!r}")
    return host, _port(int(port), name)


_KNOWN = {"agents", "host", "truth_port", "channel", "seed", "out_dir", "default_distance_m",
          "extra_delay_s", "loss_override", "reciprocal", "max_in_flight", "run_epoch_unix_s",
          "channel_overrides", "outages"}


def config_from_dict(data: dict[str, Any], base: Path | None = None) -> EmulatorConfig:
    """:class:`EmulatorConfig` from a parsed TOML table; relative paths against ``base``."""
    unknown = set(data) - _KNOWN
    if unknown:
        raise EmulatorConfigError(f"unknown fields: {sorted(unknown)} (known: {sorted(_KNOWN)})")
    agents = []
    for i, ag in enumerate(data.get("agents", [])):
        try:
            agents.append(AgentPort(str(ag["name"]), int(ag["sysid"]), ag["listen_port"],
                                    _host_port(ag["forward_to"], f"agents[{i}].forward_to")))
        except KeyError as exc:
            raise EmulatorConfigError(f"agents[{i}].{exc.args[0]} is required") from None
    kw: dict[str, Any] = {k: data[k] for k in ("host", "truth_port", "channel", "seed",
                                               "default_distance_m", "extra_delay_s",
                                               "reciprocal", "max_in_flight",
                                               "run_epoch_unix_s") if k in data}
    if "out_dir" in data:
        out = Path(data["out_dir"])
        kw["out_dir"] = out if out.is_absolute() or base is None else base / out
    if "loss_override" in data:
        lo = data["loss_override"]
        try:
            kw["loss_override"] = (float(lo["p_loss"]), float(lo.get("mean_burst_len", 1.0)),
                                   bool(lo.get("replace", False)))
        except (KeyError, TypeError, ValueError, AttributeError):
            raise EmulatorConfigError("loss_override must be a table with p_loss (and "
                                      "mean_burst_len, replace)") from None
    if "channel_overrides" in data:
        table = data["channel_overrides"]
        if not isinstance(table, dict):
            raise EmulatorConfigError("channel_overrides must be a table of field = number")
        kw["channel_overrides"] = tuple(sorted(table.items()))
    if "outages" in data:
        outages = []
        for i, o in enumerate(data["outages"]):
            try:
                outages.append((float(o["t0_s"]), float(o["t1_s"]), float(o.get("loss", 1.0))))
            except (KeyError, TypeError, ValueError, AttributeError):
                raise EmulatorConfigError(f"outages[{i}] must be a table with t0_s, t1_s "
                                          f"(and loss, default 1)") from None
        kw["outages"] = tuple(outages)
    return EmulatorConfig(tuple(agents), **kw)


def load_config(path: str | os.PathLike[str]) -> EmulatorConfig:
    """Read an emulator TOML file (see docs/messages.md)."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise EmulatorConfigError(f"{p}: {exc}") from exc
    return config_from_dict(data, p.parent)


def channel_params(config: EmulatorConfig) -> Any:
    """The ``ChannelParams`` the links use: the channel file with ``channel_overrides``
    applied (``None`` for the ideal channel). Raises :class:`EmulatorConfigError` naming a
    bad file or override field."""
    if config.channel == "ideal":
        return None
    from onboard.config.channels import load_channel
    from onboard.units.channel_params import ChannelParamsError

    try:
        params = load_channel(config.channel)
        if config.channel_overrides:
            params = params.replace(**dict(config.channel_overrides))
    except (ChannelParamsError, TypeError, ValueError, OSError) as exc:
        raise EmulatorConfigError(f"channel {config.channel!r} / channel_overrides: {exc}"
                                  ) from None
    return params


def applied_channel(config: EmulatorConfig) -> dict[str, Any]:
    """What the relay applies, as written to ``emulator_applied.json``."""
    import dataclasses

    params = channel_params(config)
    return {
        "channel": config.channel, "seed": config.seed,
        "params": None if params is None else _jsonable(dataclasses.asdict(params)),
        "channel_overrides": dict(config.channel_overrides),
        "loss_override": None if config.loss_override is None else dict(
            zip(("p_loss", "mean_burst_len", "replace"), config.loss_override, strict=True)),
        "extra_delay_s": config.extra_delay_s,
        "outages": [{"t0_s": a, "t1_s": b, "loss": p} for a, b, p in config.outages],
        "reciprocal": config.reciprocal, "run_epoch_unix_s": config.run_epoch_unix_s,
    }


def _jsonable(v: Any) -> Any:
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    return v


def default_links(config: EmulatorConfig) -> tuple[Link, Link]:
    """The links of the two directions (``agents[0] -> agents[1]`` first).

    Reciprocal (default): one link object serves both directions, as fading is the same
    both ways on one frequency (a datagram and its ACK see the same fade); otherwise two
    independent links on spawned seed streams. Computation delay is not added: on the bench
    computation takes real time.
    """
    if config.channel == "ideal":
        link = IdealLink()
        return link, link
    # Imported here: the truth helpers above are used by the vehicles and should not need
    # the channel stack.
    from sim_bridge.radio.channel_sim import GilbertElliottLink, LossOverride

    params = channel_params(config)
    override = LossOverride(*config.loss_override) if config.loss_override is not None else None

    def make(rng: np.random.Generator) -> Link:
        return GilbertElliottLink(params, rng, override=override,
                                  include_computation_delay=False)

    if config.reciprocal:
        link = make(np.random.default_rng(config.seed))
        return link, link
    a, b = np.random.SeedSequence(config.seed).spawn(2)
    return make(np.random.default_rng(a)), make(np.random.default_rng(b))


# --------------------------------------------------------------------------- the relay


@dataclass(slots=True)
class _Direction:
    """Counters of one direction (mutable, internal)."""

    name: str
    sent: int = 0
    delivered: int = 0
    dropped: int = 0
    overflow: int = 0
    oversize: int = 0
    delays_s: list[float] = field(default_factory=list)
    late_s: list[float] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        return {
            "sent": self.sent, "delivered": self.delivered, "dropped": self.dropped,
            "overflow": self.overflow, "oversize": self.oversize,
            "loss_rate": self.dropped / self.sent if self.sent else None,
            "delay_s": _quantiles(self.delays_s),
            "forward_late_s": _quantiles(self.late_s),
        }


def _quantiles(values: list[float]) -> dict[str, float] | None:
    if not values:
        return None
    v = np.asarray(values)
    p50, p90, p99 = np.quantile(v, (0.5, 0.9, 0.99)).tolist()
    return {"p50": p50, "p90": p90, "p99": p99, "max": float(v.max()), "mean": float(v.mean())}


def _bind(host: str, port: int, what: str) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.setblocking(False)
        s.bind((host, port))
    except OSError as exc:
        s.close()
        raise OSError(exc.errno, f"radio emulator: cannot bind {what} {host}:{port} "
                                 f"({exc.strerror}); is another run using it?") from None
    return s


class RadioEmulator:
    """The relay's sockets and state; :meth:`run` is the loop, :func:`run_emulator` the
    usual way in. Binding happens in ``__init__`` (it does not block), so the ports are
    known (``ports``) before the loop starts."""

    MAX_READ_PER_SOCKET = 256  # per select round, so one flooding agent cannot starve the rest

    def __init__(self, config: EmulatorConfig, *, links: tuple[Link, Link] | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.config = config
        self._clock = clock
        self.links = links if links is not None else default_links(config)
        params = channel_params(config)
        # The radio carries nothing above its MTU (SiK's 252 B): the agents must fragment.
        self.mtu_bytes = None if params is None else params.mtu_bytes
        self._socks: list[socket.socket] = []
        try:
            for ag in config.agents:
                self._socks.append(_bind(config.host, ag.listen_port, f"{ag.name} port"))
            self._socks.append(_bind(config.host, config.truth_port, "truth port"))
        except OSError:
            self.close()
            raise
        a, b = config.agents
        self.directions = (_Direction(f"{a.name}->{b.name}"), _Direction(f"{b.name}->{a.name}"))
        # sysid -> (p_m, v_mps, emulator receive time), as float tuples
        self._truth: dict[int, tuple[tuple[float, ...], tuple[float, ...], float]] = {}
        self.counters = {"truth_received": 0, "truth_malformed": 0, "truth_unknown_sysid": 0,
                         "packets_without_truth": 0, "rx_errors": 0, "tx_errors": 0,
                         "in_flight_at_stop": 0}
        self._heap: list[tuple[float, int, int, bytes]] = []  # (due, tie, to agent, data)
        self._tie = 0
        self._trace = None
        if config.out_dir is not None:
            # before the ready line: whoever waits for it can read what is applied
            config.out_dir.mkdir(parents=True, exist_ok=True)
            _write_json_atomic(config.out_dir / "emulator_applied.json", applied_channel(config))
        # Outages draw from their own stream, so adding one leaves the link's draws alone.
        self._outage_rng = np.random.default_rng((config.seed, 1))
        # the epoch is read off the wall clock once, then time runs on the monotonic clock
        # (an NTP step during the run does not move t), as onboard.runtime.process.RunClock does
        epoch = config.run_epoch_unix_s
        self._t0 = clock() - (0.0 if epoch is None else time.time() - epoch)

    @property
    def ports(self) -> dict[str, int]:
        """Bound ports: each agent's name and ``"truth"``."""
        names = [ag.name for ag in self.config.agents] + ["truth"]
        return {n: s.getsockname()[1] for n, s in zip(names, self._socks, strict=True)}

    def now(self) -> float:
        """Emulator time [s] (since start, or since ``run_epoch_unix_s``): the time base of
        the links and the trace."""
        return self._clock() - self._t0

    def geometry(self, t: float) -> tuple[float, float]:
        """Distance [m] and relative speed [m/s] of the agents at ``t``, from their truth
        extrapolated with its velocity; the default distance until both are known."""
        a = self._truth.get(self.config.agents[0].sysid)
        b = self._truth.get(self.config.agents[1].sysid)
        if a is None or b is None:
            self.counters["packets_without_truth"] += 1
            return self.config.default_distance_m, 0.0
        # scalar maths: this runs per datagram, where small numpy calls cost microseconds
        (pa, va, ta), (pb, vb, tb) = a, b
        rel = [(pb[i] + vb[i] * (t - tb)) - (pa[i] + va[i] * (t - ta)) for i in range(3)]
        return math.hypot(*rel), math.hypot(*(vb[i] - va[i] for i in range(3)))

    def run(self, stop_event: threading.Event) -> dict[str, Any]:
        """Relay until ``stop_event`` is set; returns (and writes) the stats."""
        sel = selectors.DefaultSelector()
        for i, s in enumerate(self._socks):
            sel.register(s, selectors.EVENT_READ, i)
        if self.config.out_dir is not None:
            self.config.out_dir.mkdir(parents=True, exist_ok=True)
            self._trace = open(self.config.out_dir / "packets.jsonl", "w", buffering=1 << 16)
        last_flush = self.now()
        try:
            while not stop_event.is_set():
                now = self.now()
                wait = 0.05 if not self._heap else min(0.05, max(0.0, self._heap[0][0] - now))
                for key, _ in sel.select(wait):
                    self._drain(key.data)
                self._forward_due(self.now())
                if self._trace is not None and self.now() - last_flush >= 1.0:
                    self._trace.flush()
                    last_flush = self.now()
        finally:
            sel.close()
            self.counters["in_flight_at_stop"] = len(self._heap)
            stats = self.stats()
            if self._trace is not None:
                self._trace.close()
                self._trace = None
            if self.config.out_dir is not None:
                _write_json_atomic(self.config.out_dir / "emulator_stats.json", stats)
        return stats

    def stats(self) -> dict[str, Any]:
        return {"seed": self.config.seed, "channel": self.config.channel,
                "duration_s": self.now(), **self.counters,
                "directions": {d.name: d.summary() for d in self.directions}}

    def close(self) -> None:
        for s in self._socks:
            s.close()

    def _drain(self, index: int) -> None:
        sock = self._socks[index]
        for _ in range(self.MAX_READ_PER_SOCKET):
            try:
                data = sock.recv(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                self.counters["rx_errors"] += 1
                continue
            if index == 2:
                self._on_truth(data)
            else:
                self._on_packet(index, data)

    def _on_truth(self, data: bytes) -> None:
        try:
            truth = unpack_truth(data)
        except TruthError:
            self.counters["truth_malformed"] += 1
            return
        if truth.sysid not in {ag.sysid for ag in self.config.agents}:
            self.counters["truth_unknown_sysid"] += 1
            return
        self.counters["truth_received"] += 1
        # stamped with the emulator's own receive time: vehicle clocks need not match ours
        self._truth[truth.sysid] = (tuple(truth.p_m.tolist()), tuple(truth.v_mps.tolist()),
                                    self.now())

    def _on_packet(self, src: int, data: bytes) -> None:
        t = self.now()
        d_m, v_rel = self.geometry(t)
        direction = self.directions[src]
        direction.sent += 1
        if self.mtu_bytes is not None and len(data) > self.mtu_bytes:
            direction.oversize += 1
            direction.dropped += 1
            if self._trace is not None:
                self._trace.write(json.dumps({
                    "t": t, "d_m": d_m, "delivered": False, "delay_s": None,
                    "direction": direction.name, "v_rel_mps": v_rel, "attempts": 0,
                    "bytes": len(data), "outage": False, "oversize": True}) + "\n")
            return
        delivery = self.links[src].transmit(t, d_m, v_rel, len(data), src)
        delay = float(delivery.delay_s) + self.config.extra_delay_s
        delivered = bool(delivery.delivered)
        outage = delivered and self._in_outage(t)
        if outage:
            delivered = False
        if delivered and len(self._heap) >= self.config.max_in_flight:
            delivered = False
            direction.overflow += 1
        if delivered:
            direction.delivered += 1
            direction.delays_s.append(delay)
            heapq.heappush(self._heap, (t + delay, self._tie, 1 - src, data))
            self._tie += 1
        else:
            direction.dropped += 1
        if self._trace is not None:
            self._trace.write(json.dumps({
                "t": t, "d_m": d_m, "delivered": delivered,
                "delay_s": delay if delivered else None, "direction": direction.name,
                "v_rel_mps": v_rel, "attempts": int(delivery.attempts), "bytes": len(data),
                "outage": outage,
            }) + "\n")

    def _in_outage(self, t: float) -> bool:
        """Is a datagram sent at ``t`` lost to one of the config's outages?"""
        return any(t0 <= t < t1 and (loss >= 1.0 or self._outage_rng.random() < loss)
                   for t0, t1, loss in self.config.outages)

    def _forward_due(self, now: float) -> None:
        while self._heap and self._heap[0][0] <= now:
            due, _, to, data = heapq.heappop(self._heap)
            self.directions[1 - to].late_s.append(now - due)
            try:
                # from the socket the receiving agent sends to, so replies find their way
                self._socks[to].sendto(data, self.config.agents[to].forward_to)
            except OSError:
                self.counters["tx_errors"] += 1


def _write_json_atomic(path: Path, obj: Any) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2) + "\n")
    os.replace(tmp, path)


def run_emulator(config: EmulatorConfig, stop_event: threading.Event, *,
                 links: tuple[Link, Link] | None = None,
                 ready: Callable[[dict[str, int]], None] | None = None) -> dict[str, Any]:
    """Bind, call ``ready(ports)``, relay until ``stop_event`` is set, write the stats."""
    emu = RadioEmulator(config, links=links)
    try:
        if ready is not None:
            ready(emu.ports)
        return emu.run(stop_event)
    finally:
        emu.close()


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m sim_bridge.radio.emulator --config FILE [--seed N] [--out DIR]``."""
    parser = argparse.ArgumentParser(prog="python -m sim_bridge.radio.emulator",
                                     description="UDP relay applying the channel model.")
    parser.add_argument("--config", required=True, help="emulator TOML (docs/messages.md)")
    parser.add_argument("--seed", type=int, help="overrides the config's seed")
    parser.add_argument("--out", type=Path, help="overrides the config's out_dir")
    parser.add_argument("--epoch", type=float, help="overrides run_epoch_unix_s")
    args = parser.parse_args(argv)
    try:
        config = load_config(args.config)
        overrides = {k: v for k, v in (("seed", args.seed), ("out_dir", args.out),
                                       ("run_epoch_unix_s", args.epoch)) if v is not None}
        config = replace(config, **overrides)
        channel_params(config)  # a bad channel file or override: exit 2, not a traceback
    except EmulatorConfigError as exc:
        print(f"radio emulator: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())

    def ready(ports: dict[str, int]) -> None:
        print(f"radio emulator ready {json.dumps(ports)}", flush=True)

    try:
        stats = run_emulator(config, stop, ready=ready)
    except OSError as exc:
        print(str(exc), file=sys.stderr)
        return 2
    print(json.dumps({k: v for k, v in stats.items() if k != "directions"}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
