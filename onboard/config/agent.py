"""The onboard agent's configuration file (TOML), validated field by field.

One file per companion computer; the bench writes two of them into the run folder and
flight uses the same format, so what was benched is what flies.  Example
(``configs/give_way.toml``)::

    role = "give_way"            # stand_on | give_way | solo
    sysid = 2                    # MAVLink system id of this vehicle (1..254)
    scenario = "relay"           # scenario name or path (onboard.config.scenarios.load_scenario)
    vehicle = "px4_sih_quad"     # vehicle name or path (onboard.config.vehicles.load_vehicle)
    loop_rate_hz = 100           # control loop rate, 20..250 Hz
    log_dir = "flight_logs"      # run folders are created here
    run_name = ""                # run folder name; empty: UTC date-time + scenario
    run_epoch_unix_s = 0.0       # common time base t = 0 (UNIX s); 0: when the process starts

    [autopilot]
    firmware = "px4"             # px4 | ardupilot (ArduCopter: GUIDED_NOGPS, GUID_OPTIONS = 8)
    url = "udp://:14541"         # udp://[host]:port | udpout://host:port | tcp://host:port |
                                 # serial:///dev/X:BAUD
    origin_enu_m = [0, 0, 0]     # the autopilot's local origin in the scenario frame [m, ENU]
    signing_key_file = ""        # 32-byte MAVLink 2 signing key (giveway keygen), mode 0600;
                                 # required on udp links unless insecure = true
    insecure = false             # true: allow an unsigned udp link (warned and logged)

    [radio]
    local = "0.0.0.0:15002"      # where this agent receives inter-agent packets
    peer = "10.0.0.1:15001"      # where the other agent receives them
    peer_sysid = 1               # the other agent's id (its MAVLink sysid)
    key_file = "/etc/giveway/link.psk"
    mission_id = ""              # bound into the session keys; empty: scenario name, plus
                                 # "@run_epoch_unix_s" when that is set
    max_clock_offset_s = 0.0     # > 0: refuse datagrams whose send time is further off [s]

Paths are resolved relative to the config file's folder.  Every error names the field
and the allowed values.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from onboard.config.urls import parse_link_url

ROLES = ("stand_on", "give_way", "solo")
LOOP_RATE_RANGE_HZ = (20.0, 250.0)  # PX4 needs >= 2 Hz; >= 20 Hz is the design floor
_KNOWN_TOP = {"role", "sysid", "agent", "scenario", "vehicle", "loop_rate_hz", "log_dir",
              "run_name", "run_epoch_unix_s", "autopilot", "radio", "duration_s"}
_KNOWN_AUTOPILOT = {"url", "origin_enu_m", "signing_key_file", "heartbeat_timeout_s",
                    "insecure", "firmware"}
FIRMWARES = ("px4", "ardupilot")
_KNOWN_RADIO = {"local", "peer", "peer_sysid", "key_file", "mission_id", "max_clock_offset_s"}


class ConfigError(ValueError):
    """A field of the agent config is missing or out of range; the message names it."""


@dataclass(frozen=True, slots=True)
class AutopilotSection:
    """``[autopilot]``: the MAVLink link and where its local frame sits in the world.

    ``origin_enu_m`` (3,) is the autopilot's local origin (its home) in the scenario's
    ENU frame [m]: world = local + origin.  PX4 puts each vehicle's origin at its own
    home, so two vehicles need their offsets to share a frame.
    """

    url: str
    origin_enu_m: np.ndarray
    signing_key_file: Path | None
    heartbeat_timeout_s: float
    insecure: bool = False
    firmware: str = "px4"


@dataclass(frozen=True, slots=True)
class RadioSection:
    """``[radio]``: UDP addresses (host, port) of this agent and its peer, peer id, key,
    mission id (``""``: :meth:`AgentConfig.mission_id` derives it) and the clock-offset
    bound (``None``: off)."""

    local: tuple[str, int]
    peer: tuple[str, int]
    peer_sysid: int
    key_file: Path
    mission_id: str = ""
    max_clock_offset_s: float | None = None


@dataclass(frozen=True, slots=True)
class AgentConfig:
    """A validated onboard agent configuration (see the module docstring for fields)."""

    path: Path
    role: str
    agent: str
    sysid: int
    scenario: str
    vehicle: str
    loop_rate_hz: float
    log_dir: Path
    run_name: str
    run_epoch_unix_s: float
    duration_s: float | None
    autopilot: AutopilotSection
    radio: RadioSection | None

    @property
    def period_s(self) -> float:
        return 1.0 / self.loop_rate_hz

    @property
    def mission_id(self) -> str:
        """The mission the inter-agent session keys are bound to: ``radio.mission_id``, else
        the scenario, with ``@run_epoch_unix_s`` when both agents are given one (the bench)."""
        if self.radio is not None and self.radio.mission_id:
            return self.radio.mission_id
        return self.scenario + (f"@{self.run_epoch_unix_s!r}" if self.run_epoch_unix_s else "")


def parse_host_port(text: Any, field: str) -> tuple[str, int]:
    """``"host:port"`` -> ``(host, port)``; port in 1..65535, host non-empty."""
    if not isinstance(text, str):
        raise ConfigError(f"{field} must be a string 'host:port', got {text!r}")
    host, colon, port_text = text.rpartition(":")
    if not colon or not host or not port_text.isdigit() or not 1 <= int(port_text) <= 65535:
        raise ConfigError(f"{field} must be 'host:port' with port 1..65535, got {text!r}")
    return host, int(port_text)


def _take(table: dict, key: str, kind: type | tuple[type, ...], field: str,
          default: Any = ...) -> Any:
    if key not in table:
        if default is ...:
            raise ConfigError(f"{field} is required")
        return default
    value = table[key]
    if isinstance(value, bool) and kind is not bool:
        raise ConfigError(f"{field} must be {_kind_name(kind)}, got {value!r}")
    if not isinstance(value, kind):
        raise ConfigError(f"{field} must be {_kind_name(kind)}, got {value!r}")
    return value


def _kind_name(kind: type | tuple[type, ...]) -> str:
    names = [k.__name__ for k in (kind if isinstance(kind, tuple) else (kind,))]
    return " or ".join(names)


def _unknown(table: dict, known: set[str], where: str) -> None:
    extra = sorted(set(table) - known)
    if extra:
        raise ConfigError(f"unknown field(s) {', '.join(where + k for k in extra)}; "
                          f"allowed: {', '.join(sorted(known))}")


def _path(base: Path, text: str) -> Path:
    p = Path(text).expanduser()
    return p if p.is_absolute() else (base / p)


def parse_agent_config(data: dict, path: Path) -> AgentConfig:
    """Validate an already-parsed TOML table; ``path`` anchors relative paths."""
    base = path.parent
    _unknown(data, _KNOWN_TOP, "")
    role = _take(data, "role", str, "role")
    if role not in ROLES:
        raise ConfigError(f"role must be one of {', '.join(ROLES)}, got {role!r}")
    sysid = _take(data, "sysid", int, "sysid")
    if not 1 <= sysid <= 254:
        raise ConfigError(f"sysid must be in 1..254, got {sysid}")
    agent = _take(data, "agent", str, "agent", role)
    if not agent or not all(c.isalnum() or c in "_-" for c in agent):
        raise ConfigError(f"agent must match [A-Za-z0-9_-]+ (it names the log), got {agent!r}")
    scenario = _take(data, "scenario", str, "scenario")
    vehicle = _take(data, "vehicle", str, "vehicle", "px4_sih_quad")
    rate = float(_take(data, "loop_rate_hz", (int, float), "loop_rate_hz", 100.0))
    lo, hi = LOOP_RATE_RANGE_HZ
    if not (math.isfinite(rate) and lo <= rate <= hi):
        raise ConfigError(f"loop_rate_hz must be in [{lo:g}, {hi:g}] Hz, got {rate}")
    log_dir = _path(base, _take(data, "log_dir", str, "log_dir", "flight_logs"))
    run_name = _take(data, "run_name", str, "run_name", "")
    if run_name and not all(c.isalnum() or c in "_-." for c in run_name):
        raise ConfigError(f"run_name must match [A-Za-z0-9_.-]*, got {run_name!r}")
    epoch = float(_take(data, "run_epoch_unix_s", (int, float), "run_epoch_unix_s", 0.0))
    if not (math.isfinite(epoch) and (epoch == 0.0 or 1e9 <= epoch <= 1e10)):
        raise ConfigError(f"run_epoch_unix_s must be 0 (now) or a UNIX time in "
                          f"[1e9, 1e10] s, got {epoch}")
    duration = _take(data, "duration_s", (int, float), "duration_s", None)
    if duration is not None and not (math.isfinite(duration) and 0.0 < duration <= 86400.0):
        raise ConfigError(f"duration_s must be in (0, 86400] s, got {duration}")

    ap_table = _take(data, "autopilot", dict, "[autopilot]")
    _unknown(ap_table, _KNOWN_AUTOPILOT, "autopilot.")
    url = _take(ap_table, "url", str, "autopilot.url")
    try:
        parse_link_url(url)
    except ValueError as exc:
        raise ConfigError(f"autopilot.url: {exc}") from None
    origin = _take(ap_table, "origin_enu_m", list, "autopilot.origin_enu_m", [0.0, 0.0, 0.0])
    if len(origin) != 3 or not all(isinstance(v, int | float) and not isinstance(v, bool)
                                   and math.isfinite(v) and abs(v) <= 1e5 for v in origin):
        raise ConfigError(f"autopilot.origin_enu_m must be 3 finite numbers within 1e5 m, "
                          f"got {origin!r}")
    key_text = _take(ap_table, "signing_key_file", str, "autopilot.signing_key_file", "")
    hb_timeout = float(_take(ap_table, "heartbeat_timeout_s", (int, float),
                             "autopilot.heartbeat_timeout_s", 3.0))
    if not (math.isfinite(hb_timeout) and 0.5 <= hb_timeout <= 30.0):
        raise ConfigError(f"autopilot.heartbeat_timeout_s must be in [0.5, 30] s, "
                          f"got {hb_timeout}")
    insecure = _take(ap_table, "insecure", bool, "autopilot.insecure", False)
    firmware = _take(ap_table, "firmware", str, "autopilot.firmware", "px4")
    if firmware not in FIRMWARES:
        raise ConfigError(f"autopilot.firmware must be one of {', '.join(FIRMWARES)}, "
                          f"got {firmware!r}")
    if parse_link_url(url).kind != "serial" and not key_text and not insecure:
        # A network link reaches whoever can send to the port: unsigned, any host could
        # command the vehicle or fake its telemetry (a serial line has one peer: the wire).
        raise ConfigError(f"autopilot.signing_key_file is required on the network link "
                          f"{url!r} (make one with giveway keygen), or set "
                          f"autopilot.insecure = true to fly it unsigned")
    autopilot = AutopilotSection(
        url=url, origin_enu_m=np.array(origin, dtype=float),
        signing_key_file=_path(base, key_text) if key_text else None,
        heartbeat_timeout_s=hb_timeout, insecure=insecure, firmware=firmware)
    autopilot.origin_enu_m.setflags(write=False)

    radio = None
    if role == "solo":
        if "radio" in data:
            raise ConfigError("[radio] must be absent for role 'solo' (it has no peer)")
    else:
        radio_table = _take(data, "radio", dict, "[radio]")
        _unknown(radio_table, _KNOWN_RADIO, "radio.")
        peer_sysid = _take(radio_table, "peer_sysid", int, "radio.peer_sysid")
        if not 1 <= peer_sysid <= 254 or peer_sysid == sysid:
            raise ConfigError(f"radio.peer_sysid must be in 1..254 and differ from sysid "
                              f"{sysid}, got {peer_sysid}")
        mission_id = _take(radio_table, "mission_id", str, "radio.mission_id", "")
        if len(mission_id) > 255:
            raise ConfigError(f"radio.mission_id must have at most 255 characters, "
                              f"got {len(mission_id)}")
        offset = float(_take(radio_table, "max_clock_offset_s", (int, float),
                             "radio.max_clock_offset_s", 0.0))
        if not (math.isfinite(offset) and 0.0 <= offset <= 3600.0):
            raise ConfigError(f"radio.max_clock_offset_s must be in [0, 3600] s "
                              f"(0: no check), got {offset}")
        radio = RadioSection(
            local=parse_host_port(_take(radio_table, "local", str, "radio.local"), "radio.local"),
            peer=parse_host_port(_take(radio_table, "peer", str, "radio.peer"), "radio.peer"),
            peer_sysid=peer_sysid,
            key_file=_path(base, _take(radio_table, "key_file", str, "radio.key_file")),
            mission_id=mission_id, max_clock_offset_s=offset or None)
    return AgentConfig(path=path, role=role, agent=agent, sysid=sysid, scenario=scenario,
                       vehicle=vehicle, loop_rate_hz=rate, log_dir=log_dir, run_name=run_name,
                       run_epoch_unix_s=epoch,
                       duration_s=None if duration is None else float(duration),
                       autopilot=autopilot, radio=radio)


def load_agent_config(path: str | Path) -> AgentConfig:
    """Read and validate an agent config file.

    Raises
    ------
    ConfigError
        Naming the file and the bad field, or the TOML syntax error.
    """
    p = Path(path)
    try:
        with open(p, "rb") as f:
            data = tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"{p}: agent config not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from None
    try:
        return parse_agent_config(data, p.resolve())
    except ConfigError as exc:
        raise ConfigError(f"{p}: {exc}") from None


def dump_agent_config(values: dict) -> str:
    """Render a config table as TOML (the bench writes its agents' files with this).

    Only the value types the config uses: str, int, float, bool, lists of numbers and one
    level of sub-tables.
    """
    def fmt(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, int | float):
            return repr(float(v)) if isinstance(v, float) else str(v)
        if isinstance(v, str | Path):
            return '"' + str(v).replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, list | tuple | np.ndarray):
            return "[" + ", ".join(fmt(float(x)) for x in v) + "]"
        raise TypeError(f"cannot write {type(v).__name__} to TOML")

    lines = [f"{k} = {fmt(v)}" for k, v in values.items() if not isinstance(v, dict)]
    for k, v in values.items():
        if isinstance(v, dict):
            lines += ["", f"[{k}]"] + [f"{kk} = {fmt(vv)}" for kk, vv in v.items()]
    return "\n".join(lines) + "\n"
