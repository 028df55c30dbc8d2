"""``giveway fleet``: one file for the whole fleet, and the checks to run before a flight.

``giveway fleet check FLEET.toml --agent NAME`` runs on each companion (both at once, each
for its own agent) and checks, over the real links (docs/deploy.md section 10):

* **keys**: the inter-agent PSK and the MAVLink signing key load; the PSK *matches the
  peer's*: the probes below are sealed with it, so an answer proves both hold the same key,
  and datagrams of the peer that fail authentication say they differ;
* **radio**: the peer answers at its address; round trip (p50, max) and loss of the probes;
* **clock**: the peer's clock offset by the four-stamp estimator
  (:mod:`onboard.units.clock`) over those probes, against ``max_clock_offset_s``;
* **autopilot**: a heartbeat that authenticates with the signing key (the autopilot holds
  the same key), of the declared firmware and system id, and the parameters of
  :data:`REQUIRED_PARAMS` for that firmware, read back with PARAM_REQUEST_READ.

Each check prints one line, ``ok: ...`` or ``FAIL: ...``; the exit code is 0 when all
pass, 1 when any fails, 2 for a bad fleet file or argument.  ``--clock-offset S`` makes this
check's clock read ``S`` ahead (as ``giveway onboard --clock-offset``): what the clock
check must catch.

The probes are inter-agent HEARTBEATs (docs/messages.md) under keys derived for the
mission id :data:`CHECK_MISSION_ID`, so no check datagram can be replayed into a flight.
A probe carries its number in ``status`` (bit 15 clear); the answer echoes it with bit 15
set and its own send time: the stamps ``(t1, t3, t3, t4)``, whose offset interval holds
whatever the peer's processing time (it only widens it).

``giveway fleet keygen DIR --fleet FLEET.toml`` writes the fleet's keys (``giveway keygen``
for the sysids of the file).
"""

from __future__ import annotations

import argparse
import hashlib
import math
import secrets
import select
import struct
import sys
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["AgentEntry", "Fleet", "FleetError", "REQUIRED_PARAMS", "CHECK_MISSION_ID",
           "load_fleet", "param_verdicts", "add_cli"]

CHECK_MISSION_ID = "giveway-fleet-check"
EXCHANGES = 8          # clock exchanges combined (the estimator's default window)
PROBE_PERIOD_S = 0.1
LINGER_S = 2.0         # keep answering after our own checks are done: the peer may not be
FORMAT_VERSION = 1
_REPLY = 0x8000

#: firmware -> ((parameter, allowed values, why), ...); ``"sysid"`` stands for the agent's
#: system id. PX4 from docs/deploy.md section 2 (the bench's DEPLOY_PARAMS), ArduPilot from
#: section 9 (GUID_OPTIONS is set by the onboard process itself at start, so not checked).
REQUIRED_PARAMS: dict[str, tuple[tuple[str, tuple[Any, ...], str], ...]] = {
    "px4": (
        ("MAV_SYS_ID", ("sysid",), "the agent's sysid"),
        ("COM_OF_LOSS_T", (0.5,), "offboard loss after 0.5 s"),
        ("COM_OBL_RC_ACT", (4, 5), "offboard loss: land (4) or hold (5)"),
        ("COM_DISARM_PRFLT", (10.0,), "auto-disarm 10 s after arming without take-off"),
        ("NAV_DLL_ACT", (0,), "no GCS data-link failsafe on a companion-flown vehicle"),
    ),
    "ardupilot": (
        ("SYSID_THISMAV", ("sysid",), "the agent's sysid"),
        ("GUID_TIMEOUT", (0.5,), "level after 0.5 s without setpoints"),
    ),
}


class FleetError(ValueError):
    """A fleet file that cannot be used; the message names the file and the field."""


@dataclass(frozen=True, slots=True)
class AgentEntry:
    """One agent of the fleet file (docs/deploy.md section 10 has the fields)."""

    name: str
    role: str
    sysid: int
    companion: str
    firmware: str
    autopilot_url: str
    signing_key_file: Path | None
    insecure: bool
    radio_local: tuple[str, int]
    radio_address: tuple[str, int]
    channel: str
    psk_file: Path


@dataclass(frozen=True, slots=True)
class Fleet:
    path: Path
    agents: tuple[AgentEntry, ...]
    max_clock_offset_s: float

    def agent(self, name: str) -> AgentEntry:
        for a in self.agents:
            if a.name == name:
                return a
        raise FleetError(f"{self.path}: no agent {name!r} (agents: "
                         f"{', '.join(a.name for a in self.agents)})")

    def peer_of(self, name: str) -> AgentEntry:
        return next(a for a in self.agents if a.name != name)


def _addr(path: Path, field: str, text: Any) -> tuple[str, int]:
    host, _, port = str(text).rpartition(":")
    if not isinstance(text, str) or not host or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise FleetError(f"{path}: {field}: expected \"HOST:PORT\" with port 1..65535, got "
                         f"{text!r}")
    return host, int(port)


def load_fleet(path: str | Path) -> Fleet:
    """Read and check a fleet file; :class:`FleetError` names the field at fault."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except OSError as exc:
        raise FleetError(f"{p}: cannot read ({exc.strerror})") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise FleetError(f"{p}: not TOML ({exc})") from None
    if data.get("format_version") != FORMAT_VERSION:
        raise FleetError(f"{p}: format_version must be {FORMAT_VERSION}, got "
                         f"{data.get('format_version')!r}")
    unknown = set(data) - {"format_version", "psk_file", "max_clock_offset_s", "agents"}
    if unknown:
        raise FleetError(f"{p}: unknown field {sorted(unknown)[0]!r}")
    limit = data.get("max_clock_offset_s", 0.01)
    if not isinstance(limit, int | float) or not (math.isfinite(limit) and 0 < limit <= 10):
        raise FleetError(f"{p}: max_clock_offset_s must be in (0, 10] s, got {limit!r}")
    agents = data.get("agents")
    if not isinstance(agents, dict) or len(agents) != 2:
        raise FleetError(f"{p}: agents: expected two agent tables ([agents.NAME]), the "
                         f"stand-on and the give-way")
    entries = [_agent(p, name, a, data.get("psk_file")) for name, a in agents.items()]
    roles = sorted(e.role for e in entries)
    if roles != ["give_way", "stand_on"]:
        raise FleetError(f"{p}: agents: one role must be stand_on and one give_way, got "
                         f"{roles}")
    if entries[0].sysid == entries[1].sysid:
        raise FleetError(f"{p}: agents.{entries[1].name}.sysid: both agents have sysid "
                         f"{entries[0].sysid}")
    return Fleet(p, tuple(entries), float(limit))


_AGENT_FIELDS = {"role", "sysid", "companion", "firmware", "autopilot_url", "signing_key_file",
                 "insecure", "radio_local", "radio_address", "channel", "psk_file"}


def _agent(p: Path, name: str, a: Any, psk_default: Any) -> AgentEntry:
    where = f"agents.{name}"
    if not isinstance(a, dict):
        raise FleetError(f"{p}: {where}: expected a table")
    unknown = set(a) - _AGENT_FIELDS
    if unknown:
        raise FleetError(f"{p}: {where}.{sorted(unknown)[0]}: unknown field")
    for key in ("role", "sysid", "autopilot_url", "radio_local", "radio_address", "channel"):
        if key not in a:
            raise FleetError(f"{p}: {where}.{key}: missing")
    sysid = a["sysid"]
    if not isinstance(sysid, int) or isinstance(sysid, bool) or not 1 <= sysid <= 254:
        raise FleetError(f"{p}: {where}.sysid: must be an integer in 1..254, got {sysid!r}")
    firmware = a.get("firmware", "px4")
    if firmware not in REQUIRED_PARAMS:
        raise FleetError(f"{p}: {where}.firmware: must be one of {sorted(REQUIRED_PARAMS)}, "
                         f"got {firmware!r}")
    from onboard.config.channels import load_channel
    from onboard.config.urls import parse_link_url

    try:
        parse_link_url(str(a["autopilot_url"]))
    except ValueError as exc:
        raise FleetError(f"{p}: {where}.autopilot_url: {exc}") from None
    try:
        load_channel(str(a["channel"]))
    except (OSError, ValueError) as exc:
        raise FleetError(f"{p}: {where}.channel: {exc}") from None
    psk = a.get("psk_file", psk_default)
    if not isinstance(psk, str):
        raise FleetError(f"{p}: {where}.psk_file: missing (and no top-level psk_file)")
    key = a.get("signing_key_file")
    insecure = a.get("insecure", False)
    if not isinstance(insecure, bool):
        raise FleetError(f"{p}: {where}.insecure: must be true or false")
    return AgentEntry(
        name=name, role=str(a["role"]), sysid=sysid, companion=str(a.get("companion", "")),
        firmware=firmware, autopilot_url=str(a["autopilot_url"]),
        signing_key_file=None if key is None else _rel(p, key), insecure=insecure,
        radio_local=_addr(p, f"{where}.radio_local", a["radio_local"]),
        radio_address=_addr(p, f"{where}.radio_address", a["radio_address"]),
        channel=str(a["channel"]), psk_file=_rel(p, psk))


def _rel(fleet_path: Path, value: str) -> Path:
    """Paths relative to the fleet file, as an agent config's are to its file."""
    path = Path(value).expanduser()
    return path if path.is_absolute() else fleet_path.parent / path


# ------------------------------------------------------------------- pure verdicts


def decode_param(value: float, param_type: int, firmware: str) -> float:
    """PARAM_VALUE's float as the parameter's value: PX4 packs integers bytewise, ArduPilot
    casts them (docs/deploy.md section 9)."""
    if firmware == "px4" and param_type in (1, 2, 3, 4, 5, 6):
        return float(struct.unpack("<i", struct.pack("<f", value))[0])
    return float(value)


def param_verdicts(firmware: str, sysid: int, values: dict[str, float]
                   ) -> list[tuple[bool, str]]:
    """``(ok, line)`` per required parameter; ``values``: name -> decoded value read."""
    out = []
    for name, allowed, why in REQUIRED_PARAMS[firmware]:
        want = [sysid if a == "sysid" else a for a in allowed]
        shown = " or ".join(f"{w:g}" for w in want)
        if name not in values:
            out.append((False, f"parameter {name}: no answer to PARAM_REQUEST_READ "
                               f"(required {shown}: {why})"))
        elif not any(math.isclose(values[name], w, rel_tol=1e-6, abs_tol=1e-6) for w in want):
            out.append((False, f"parameter {name} = {values[name]:g}, required {shown} "
                               f"({why})"))
        else:
            out.append((True, f"parameter {name} = {values[name]:g}"))
    return out


# ------------------------------------------------------------------- the check (shell)


@dataclass
class _Probe:
    """What one check has seen on the radio."""

    sent: dict[int, float]
    rtts_s: list[float]
    answered_peer: int = 0
    probes: int = 0
    seq: int = 0  # of every heartbeat sent: the receiver drops a repeated (kind, seq)

    def next_seq(self) -> int:
        self.seq = (self.seq + 1) % 2**31
        return self.seq


def check_agent(fleet: Fleet, name: str, timeout_s: float = 15.0, clock_offset_s: float = 0.0,
                echo: Any = print) -> bool:
    """Run every check of agent ``name``; print one line each; True when all pass."""
    from onboard.autopilot.link import AutopilotLink
    from onboard.autopilot.translate import AutopilotHeartbeat, ParamValue
    from onboard.config.keys import KeyFileError, load_psk
    from onboard.link.crypto import LinkKeys
    from onboard.link.messages import Codec, Heartbeat
    from onboard.runtime.radio import UdpRadio, new_session_id
    from onboard.units.clock import ClockConfig, ClockState, clock_estimate, clock_observe

    me, peer = fleet.agent(name), fleet.peer_of(name)
    results: list[tuple[bool, str]] = []

    def note(ok: bool, line: str) -> None:
        results.append((ok, line))
        echo(f"{'ok' if ok else 'FAIL'}: {name}: {line}")

    try:
        psk = load_psk(me.psk_file)
        note(True, f"keys: {me.psk_file} loads (sha256 {hashlib.sha256(psk).hexdigest()[:12]}: "
                   f"compare on every companion)")
        signing = load_psk(me.signing_key_file) if me.signing_key_file else None
    except KeyFileError as exc:
        note(False, f"keys: {exc}")
        return False

    def clock() -> float:
        return time.time() + clock_offset_s

    link = AutopilotLink(me.autopilot_url, me.sysid, signing, insecure=me.insecure)
    codec = Codec(LinkKeys.from_psk(psk, me.sysid, peer.sysid, CHECK_MISSION_ID),
                  session_id=new_session_id(), rng=np.random.default_rng(secrets.randbits(128)))
    try:
        radio = UdpRadio(me.radio_local, peer.radio_address, codec, clock=clock)
    except OSError as exc:
        note(False, f"radio: cannot bind {me.radio_local[0]}:{me.radio_local[1]} "
                    f"({exc.strerror})")
        return False
    cfg, cst = ClockConfig(window=EXCHANGES), ClockState()
    probe = _Probe({}, [])
    heartbeat: AutopilotHeartbeat | None = None
    params: dict[str, float] = {}
    wanted = [n for n, _, _ in REQUIRED_PARAMS[me.firmware]]
    t_end = time.monotonic() + timeout_s
    t_done: float | None = None
    next_probe = next_hb = next_params = 0.0
    try:
        link.open(time.time())
        while time.monotonic() < (t_end if t_done is None else min(t_end, t_done + LINGER_S)):
            now = time.monotonic()
            select.select([link.fileno(), radio.fileno()], [], [], 0.02)
            for item in link.poll(now):
                if isinstance(item, AutopilotHeartbeat):
                    heartbeat = item
                elif isinstance(item, ParamValue) and item.name in wanted:
                    params[item.name] = decode_param(item.value, item.param_type, me.firmware)
            if now >= next_hb:
                link.send_heartbeat()
                next_hb = now + 1.0
            if heartbeat is not None and now >= next_params:
                for pname in wanted:
                    if pname not in params:
                        link.send_param_read(pname)
                next_params = now + 1.0
            for rx in radio.poll():
                if not isinstance(rx.msg, Heartbeat):
                    continue
                if rx.msg.status & _REPLY:
                    t1 = probe.sent.pop(rx.msg.status & ~_REPLY, None)
                    if t1 is not None:
                        t3, t4 = rx.msg.t_send_s, rx.t_rx_s
                        probe.rtts_s.append(t4 - t1)
                        cst = clock_observe(cfg, cst, t1, t3, t3, t4)
                else:
                    probe.answered_peer += 1
                    radio.send(Heartbeat(me.sysid, probe.next_seq(), clock(),
                                         _REPLY | (rx.msg.status & 0x7FFF)), reliable=False)
            if now >= next_probe and len(probe.rtts_s) < EXCHANGES:
                n = probe.probes % 0x8000
                t1 = clock()
                probe.sent[n] = t1
                probe.probes += 1
                radio.send(Heartbeat(me.sysid, probe.next_seq(), t1, n), reliable=False)
                next_probe = now + PROBE_PERIOD_S
            if t_done is None and len(probe.rtts_s) >= EXCHANGES and heartbeat is not None \
                    and len(params) == len(wanted):
                t_done = now
        rejected = dict(radio.stats().decode_errors)
    finally:
        link.close()
        radio.close()
    _verdict_autopilot(me, heartbeat, params, signing, note)
    _verdict_radio(me, peer, probe, rejected, timeout_s, note)
    if probe.rtts_s:
        est = clock_estimate(cfg, cst, clock())
        ok = abs(est.offset_s) <= fleet.max_clock_offset_s
        note(ok, f"clock: {peer.name}'s clock is {est.offset_s * 1e3:+.1f} +- "
                 f"{est.bound_s * 1e3:.1f} ms from this one ({est.samples} exchanges; "
                 f"max_clock_offset_s {fleet.max_clock_offset_s * 1e3:g} ms)"
                 + ("" if ok else ": synchronise the clocks (chrony), docs/deploy.md"))
    return all(ok for ok, _ in results)


def _verdict_autopilot(me: AgentEntry, hb: Any, params: dict[str, float],
                       signing: bytes | None, note: Any) -> None:
    if hb is None:
        how = ("with a valid signature (is the same key set on the autopilot?)"
               if signing is not None else "")
        note(False, f"autopilot: no heartbeat of sysid {me.sysid} {how} on "
                    f"{me.autopilot_url}".replace("  ", " "))
        return
    firmware = "ardupilot" if hb.ardupilot else "px4"
    note(firmware == me.firmware, f"autopilot: heartbeat of sysid {me.sysid} on "
         f"{me.autopilot_url}, firmware {firmware}"
         + ("" if firmware == me.firmware else f" but the fleet file says {me.firmware}")
         + (", signed" if signing is not None else ", unsigned"))
    for ok, line in param_verdicts(me.firmware, me.sysid, params):
        note(ok, line)


def _verdict_radio(me: AgentEntry, peer: AgentEntry, probe: _Probe, rejected: dict[str, int],
                   timeout_s: float, note: Any) -> None:
    where = f"{peer.name} at {peer.radio_address[0]}:{peer.radio_address[1]}"
    bad_auth = rejected.get("auth_failed", 0)
    if not probe.rtts_s:
        why = (f"{bad_auth} datagrams failed authentication: the PSKs differ (compare the "
               f"sha256 lines of both companions)" if bad_auth else
               f"nothing authentic came back in {timeout_s:g} s: is its check running, the "
               f"address right, the link up?")
        note(False, f"radio: no answer from {where}; {why}")
        return
    rtt = np.asarray(probe.rtts_s) * 1e3
    loss = 1.0 - len(probe.rtts_s) / max(probe.probes, 1)
    note(True, f"radio: {where} answers, round trip p50 {np.median(rtt):.1f} ms, max "
               f"{rtt.max():.1f} ms, {loss:.0%} of {probe.probes} probes unanswered "
               f"(channel profile {me.channel}; RSSI: the IP link does not report it)"
               + (f"; {bad_auth} datagrams failed authentication" if bad_auth else ""))


# ------------------------------------------------------------------- command line


def add_cli(sub: Any) -> None:
    p = sub.add_parser("fleet", help="the fleet file: check the companions before a flight, "
                       "make the keys", description=__doc__.split("\n\n")[0])
    fsub = p.add_subparsers(dest="fleet_command", metavar="COMMAND")
    c = fsub.add_parser("check", help="check keys, radio, clocks and the autopilot of one "
                        "agent (run on every companion at once)")
    c.add_argument("fleet_file", type=Path, help="the fleet file (configs/fleet.toml)")
    c.add_argument("--agent", required=True, help="the agent of this companion")
    c.add_argument("--timeout", type=float, default=15.0, metavar="S",
                   help="give up on what has not answered after S seconds (default 15)")
    c.add_argument("--clock-offset", type=float, default=0.0, metavar="S",
                   help="make this check's clock read S seconds ahead (fault injection)")
    c.set_defaults(func=run_check)
    k = fsub.add_parser("keygen", help="write the fleet's keys (link.psk, mavlink_SYSID.key)")
    k.add_argument("out_dir", type=Path, help="folder for the keys (created with mode 0700)")
    k.add_argument("--fleet", type=Path, required=True, help="the fleet file (its sysids)")
    k.set_defaults(func=run_keygen)
    p.set_defaults(func=lambda _a: (p.print_help(), 2)[1])


def run_check(args: argparse.Namespace) -> int:
    if not (math.isfinite(args.timeout) and 1.0 <= args.timeout <= 600.0):
        print(f"giveway fleet check: --timeout must be in [1, 600] s, got {args.timeout:g}",
              file=sys.stderr)
        return 2
    if not (math.isfinite(args.clock_offset) and abs(args.clock_offset) <= 3600.0):
        print(f"giveway fleet check: --clock-offset must be within +-3600 s, got "
              f"{args.clock_offset:g}", file=sys.stderr)
        return 2
    try:
        fleet = load_fleet(args.fleet_file)
        fleet.agent(args.agent)
    except FleetError as exc:
        print(f"giveway fleet check: {exc}", file=sys.stderr)
        return 2
    ok = check_agent(fleet, args.agent, args.timeout, args.clock_offset,
                     echo=lambda line: print(line, flush=True))
    print(f"fleet check {args.agent}: {'PASS' if ok else 'FAIL'}", flush=True)
    return 0 if ok else 1


def run_keygen(args: argparse.Namespace) -> int:
    from onboard.config.keys import KeyFileError, write_fleet_keys

    try:
        fleet = load_fleet(args.fleet)
        paths = write_fleet_keys(args.out_dir, [a.sysid for a in fleet.agents])
    except (FleetError, KeyFileError, OSError) as exc:
        print(f"giveway fleet keygen: {exc}", file=sys.stderr)
        return 2
    for key, path in paths.items():
        print(f"{key}: {path}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m offboard.fleet ARGS`` = ``giveway fleet ARGS``, without importing every
    other subcommand's module (a companion starts the check faster)."""
    parser = argparse.ArgumentParser(prog="giveway")
    add_cli(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["fleet", *(sys.argv[1:] if argv is None else argv)])
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
