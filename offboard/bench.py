"""``giveway bench [SCENARIO]``: a bench run on loopback, the README's main command.

Starts, as separate processes on this machine, two ``giveway sim-bridge`` vehicles (the
PX4-like MAVLink vehicles), the radio emulator (``sim_bridge.radio.emulator``, the
channel model between the agents, fed with the vehicles' true positions) and two
``giveway onboard`` processes (stand-on and give-way) configured exactly as on a
companion computer; flies the scenario in real time; stops everything; writes
``summary.json`` computed from the agents' MCAP logs with ``offboard.analysis.metrics.analyze``
and prints the analysis summary.

Lifetimes: every child gets its own process group and ``PR_SET_PDEATHSIG`` (SIGTERM when
the bench dies, even by SIGKILL), and the bench stops every group it started on the way
out (normal end, Ctrl-C, SIGTERM, a crash of one part), SIGTERM first and SIGKILL after
a grace period, so no orphan keeps a port.  A vehicle or the emulator that dies aborts
the run; an onboard process that dies is reported and the other agent flies on (its
control unit's reactive fallback is what the kill test checks).

Time base: one epoch (UNIX time of ``t = 0``, the mission start) is passed to both
onboard processes, so their logs align; pre-flight (arm, OFFBOARD, take-off) uses the
``PREFLIGHT_S`` before it.

Faults (``--fault``, ``onboard.config.faults``, docs/faults.md) go to the process where they
happen (:func:`fault_routes`): ``telemetry_freeze`` and ``tracking_disturbance`` to the
agent's vehicle (``giveway sim-bridge --fault``, on the same epoch), ``radio_blackout`` to
the radio emulator (a full-loss outage), ``clock_offset`` and ``compute_delay`` to the
agent's onboard process (``giveway onboard --fault``), and ``companion_freeze`` is the
bench itself stopping the onboard process (SIGSTOP, SIGCONT after the duration).
``summary.json`` lists every fault with the process it was given to.
"""

from __future__ import annotations

import argparse
import ctypes
import math
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from offboard.bench_config import check_flyable, emulator_toml, vehicle_argv
from onboard.config.agent import LOOP_RATE_RANGE_HZ, dump_agent_config
from onboard.config.vehicles import is_planar

# Process start (imports, unit construction: ~5 s on a loaded 2-core machine) + connect +
# arm + 1 s pre-stream + OFFBOARD + take-off to ~2 m (3.5 s).
PREFLIGHT_S = 20.0
PREFLIGHT_RANGE_S = (5.0, 600.0)  # below 5 s no vehicle is airborne by t = 0
SHUTDOWN_GRACE_S = 8.0      # onboard lands and closes its log within this after SIGTERM
MAVLINK_BASE_PORT = 14540   # vehicle N sends to MAVLINK_BASE_PORT + N - 1 (PX4 SITL ports)
RADIO_BASE_PORT = 15100
GCS_BASE_PORT = 14550       # vehicle i mirrors to GCS_BASE_PORT + i (QGroundControl's 14550)
STAND_ON_SYSID, GIVE_WAY_SYSID = 1, 2
_PR_SET_PDEATHSIG = 1
#: Niceness the bench adds to its children (vehicles, emulator, onboard processes): below
#: the rest of the host's, as the deployed unit runs (docs/deploy.md, section 7) and as an
#: autopilot on its own processor is. On a host loaded beyond its cores the planning steps
#: of the give-way took 0.2-0.5 s instead of 0.03-0.1 and its plans came late (CI of
#: b516e0c: tracking 0.55 m against 0.2); at -10 the same load left them at 0.08 s. Raising
#: priority needs CAP_SYS_NICE (root); without it the children run at the bench's own.
BENCH_NICE_INCREMENT = -10


class PortTaken(RuntimeError):
    """A UDP port the bench needs is in use; the message names it."""


@dataclass(frozen=True, slots=True)
class BenchPorts:
    """UDP ports of one bench run on 127.0.0.1."""

    mavlink: tuple[int, int]        # onboard processes listen; vehicles send here
    emulator_in: tuple[int, int]    # agents' radios send to these emulator ports
    radio: tuple[int, int]          # agents' radios listen here
    truth: int                      # vehicles send true states to the emulator here

    @classmethod
    def from_bases(cls, mavlink_base: int, radio_base: int) -> BenchPorts:
        return cls(mavlink=(mavlink_base + STAND_ON_SYSID - 1, mavlink_base + GIVE_WAY_SYSID - 1),
                   emulator_in=(radio_base, radio_base + 1),
                   radio=(radio_base + 2, radio_base + 3), truth=radio_base + 4)

    def all(self) -> list[tuple[str, int]]:
        return [("onboard MAVLink (stand-on)", self.mavlink[0]),
                ("onboard MAVLink (give-way)", self.mavlink[1]),
                ("radio emulator (stand-on side)", self.emulator_in[0]),
                ("radio emulator (give-way side)", self.emulator_in[1]),
                ("stand-on radio", self.radio[0]), ("give-way radio", self.radio[1]),
                ("radio emulator truth", self.truth)]


def check_ports_free(ports: BenchPorts, host: str = "127.0.0.1",
                     extra: Sequence[tuple[str, int]] = ()) -> None:
    """Raise :class:`PortTaken` naming the first UDP port that cannot be bound."""
    for what, port in [*ports.all(), *extra]:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            try:
                s.bind((host, port))
            except OSError as exc:
                raise PortTaken(
                    f"UDP port {port} ({what}) is taken ({exc.strerror}): another bench, PX4 "
                    f"SITL or QGroundControl may be running; stop it or pass "
                    f"--mavlink-base-port / --radio-base-port") from None


def _set_pdeathsig() -> None:
    """In the child before exec: die with SIGTERM when the bench process dies, and run
    :data:`BENCH_NICE_INCREMENT` nicer than the bench (if permitted)."""
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    except OSError:
        pass  # not Linux: the process-group cleanup in the bench still applies
    try:
        os.nice(BENCH_NICE_INCREMENT)
    except OSError:
        pass  # no CAP_SYS_NICE: Launcher.start reports the niceness the child got


def niceness_note(pid: int) -> str:
    """One line on the scheduling priority a child runs at, against the bench's own."""
    own = os.getpriority(os.PRIO_PROCESS, 0)
    try:
        got = os.getpriority(os.PRIO_PROCESS, pid)
    except OSError:
        return "priority of the bench processes unknown (the child has exited)"
    if got < own:
        return f"bench processes at nice {got} (the bench's own: {own})"
    return (f"bench processes at nice {got}, not raised (needs CAP_SYS_NICE): on a loaded "
            "host their planning steps come late")


@dataclass
class Child:
    name: str
    proc: subprocess.Popen
    critical: bool
    log_path: Path

    def alive(self) -> bool:
        return self.proc.poll() is None


@dataclass
class Launcher:
    """Starts children in their own process groups and stops every one of them."""

    log_dir: Path
    children: list[Child] = field(default_factory=list)

    def start(self, name: str, argv: Sequence[str], critical: bool) -> Child:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        log_path = self.log_dir / f"{name}.log"
        with open(log_path, "wb") as log:
            proc = subprocess.Popen(list(argv), stdin=subprocess.DEVNULL, stdout=log,
                                    stderr=subprocess.STDOUT, start_new_session=True,
                                    preexec_fn=_set_pdeathsig)
        child = Child(name, proc, critical, log_path)
        self.children.append(child)
        return child

    def stop(self, names: Sequence[str] | None = None, grace_s: float = SHUTDOWN_GRACE_S
             ) -> None:
        """SIGTERM the process groups (all, or ``names``), SIGKILL what outlives ``grace_s``."""
        chosen = [c for c in self.children if names is None or c.name in names]
        for c in chosen:
            _signal_group(c.proc, signal.SIGTERM)
            _signal_group(c.proc, signal.SIGCONT)  # a process a fault stopped must land too
        deadline = time.monotonic() + grace_s
        for c in chosen:
            try:
                c.proc.wait(timeout=max(deadline - time.monotonic(), 0.05))
            except subprocess.TimeoutExpired:
                pass
        for c in chosen:
            # Also the group: a grandchild must not survive its parent.
            _signal_group(c.proc, signal.SIGKILL)
            if c.proc.poll() is None:
                c.proc.wait(timeout=5.0)


def _signal_group(proc: subprocess.Popen, sig: int) -> None:
    try:
        os.killpg(proc.pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "offboard.cli", *args]


def _start_xy(spec: Any, t: float = 0.0) -> np.ndarray:
    path = spec.path
    if path is None:
        raise ValueError("the bench flies waypoint scenarios (relay kind) only for now")
    return np.asarray(path.points_m[0], dtype=float)


def _start_heading_deg(spec: Any) -> float:
    """Direction [deg, ENU from east] from the first waypoint to the first one apart from
    it (0 for a plan that never moves)."""
    points = np.asarray(spec.path.points_m, dtype=float)
    for p in points[1:]:
        d = p[:2] - points[0][:2]
        if float(np.hypot(d[0], d[1])) > 1e-6:
            return float(np.degrees(np.arctan2(d[1], d[0])))
    return 0.0


_ROLES = (("stand_on", STAND_ON_SYSID, GIVE_WAY_SYSID, "standon", 0),
          ("give_way", GIVE_WAY_SYSID, STAND_ON_SYSID, "giveway", 1))
_ROLE_NAMES = ("stand-on", "give-way")


def agent_values(run_dir: Path, scenario_arg: str, scenario: Any, ports: BenchPorts,
                 epoch: float, loop_rate_hz: float, duration_s: float
                 ) -> dict[str, dict[str, Any]]:
    """The two agent configs' tables (role -> table), validated as the onboard process will
    read them (``onboard.config.agent.parse_agent_config``); nothing is written.

    Raises
    ------
    ValueError
        A value the onboard process would refuse (the message names the field).
    """
    from onboard.config.agent import ConfigError, parse_agent_config

    cfg_dir = run_dir / "bench"
    keys = run_key_paths(cfg_dir)
    out: dict[str, dict[str, Any]] = {}
    for role, sysid, peer, which, i in _ROLES:
        spec = getattr(scenario, which)
        start = _start_xy(spec)
        values = {
            "role": role, "sysid": sysid, "scenario": scenario_arg, "vehicle": spec.vehicle,
            "loop_rate_hz": float(loop_rate_hz), "log_dir": str(run_dir),
            "run_epoch_unix_s": float(epoch), "duration_s": float(duration_s),
            "autopilot": {"url": f"udp://127.0.0.1:{ports.mavlink[i]}",
                          "origin_enu_m": [float(start[0]), float(start[1]), 0.0],
                          "signing_key_file": str(keys[role])},
            "radio": {"local": f"127.0.0.1:{ports.radio[i]}",
                      "peer": f"127.0.0.1:{ports.emulator_in[i]}", "peer_sysid": peer,
                      "key_file": str(keys["psk"])},
        }
        try:
            parse_agent_config(values, cfg_dir / f"{role}.toml")
        except ConfigError as exc:
            raise ValueError(f"{role} agent config: {exc}") from None
        out[role] = values
    return out


def write_configs(run_dir: Path, scenario_arg: str, scenario: Any, ports: BenchPorts,
                  epoch: float, loop_rate_hz: float, duration_s: float,
                  blackouts: Sequence[tuple[float, float]] = ()) -> dict[str, Path]:
    """Agent configs, emulator config and the run's keys, in ``run_dir/bench/``: the
    inter-agent PSK and one MAVLink signing key per vehicle (:func:`write_run_keys`)."""
    agents = agent_values(run_dir, scenario_arg, scenario, ports, epoch, loop_rate_hz,
                          duration_s)
    cfg_dir = run_dir / "bench"
    cfg_dir.mkdir(parents=True, exist_ok=True)
    keys = write_run_keys(cfg_dir)
    paths: dict[str, Path] = {}
    for role, values in agents.items():
        paths[role] = cfg_dir / f"{role}.toml"
        paths[role].write_text(dump_agent_config(values))
    paths.update({f"mavlink_{r}": keys[r] for r in ("stand_on", "give_way")})
    paths["emulator"] = cfg_dir / "emulator.toml"
    paths["emulator"].write_text(emulator_toml(
        scenario, host="127.0.0.1", truth_port=ports.truth, out_dir=cfg_dir,
        epoch_unix_s=epoch,
        agents=[(role, sysid, ports.emulator_in[i], ports.radio[i])
                for role, sysid, _, _, i in _ROLES], blackouts=blackouts))
    return paths


def run_key_paths(cfg_dir: Path) -> dict[str, Path]:
    """Where one bench run keeps its keys: ``psk`` for the radio, ``stand_on`` /
    ``give_way`` the MAVLink 2 signing keys of each vehicle link."""
    return {"psk": cfg_dir / "link.psk", "stand_on": cfg_dir / "mavlink_stand_on.key",
            "give_way": cfg_dir / "mavlink_give_way.key"}


def write_run_keys(cfg_dir: Path) -> dict[str, Path]:
    """Fresh keys of one bench run (mode 0600; kept if already there), so the bench flies
    signed as a fleet does (docs/deploy.md, section 4)."""
    from onboard.config.keys import generate_psk, write_psk

    paths = run_key_paths(cfg_dir)
    for path in paths.values():
        if not path.exists():
            write_psk(path, generate_psk())
    return paths


def bench_vehicle_argv(scenario: Any, sysid: int, spec: Any, ports: BenchPorts, i: int,
                       signing_key: Path, faults: Sequence[Any] = (),
                       epoch: float | None = None) -> list[str]:
    """The whole command line of bench vehicle ``i``: the scenario's environment
    (:func:`offboard.bench_config.vehicle_argv`), signed, with the deploy parameters, and
    the faults of its agent that act on the vehicle (pushed towards the peer's start)."""
    start = _start_xy(spec)
    rover = is_planar(spec.vehicle)
    argv = _cli(*vehicle_argv(scenario, spec.vehicle, sysid, ports.mavlink[i],
                              (start[0], start[1]), ports.truth),
                *signing_argv(signing_key, rover))
    if rover:  # a robot starts facing along its plan: no spot turn before the mission
        argv += ["--spawn-yaw-deg", repr(_start_heading_deg(spec))]
    role = _ROLES[i][0]
    mine = [f for f in faults if f.agent == role and fault_routes()[f.kind] == "vehicle"]
    if mine:
        peer = _start_xy(getattr(scenario, _ROLES[1 - i][3]))
        argv += [a for f in mine for a in ("--fault", f.spec)]
        argv += ["--epoch", repr(float(epoch)), "--push-toward",
                 f"{float(peer[0] - start[0])!r},{float(peer[1] - start[1])!r}"]
    return argv


def fault_routes() -> dict[str, str]:
    """Fault kind -> the bench process that injects it."""
    return {"telemetry_freeze": "vehicle", "tracking_disturbance": "vehicle",
            "radio_blackout": "radio_emulator", "clock_offset": "onboard",
            "compute_delay": "onboard", "companion_freeze": "bench"}


def signing_argv(signing_key: Path, rover: bool = False) -> list[str]:
    """What makes a bench vehicle fly as a fleet's does: signed (unsigned commands ignored,
    as PX4 with signing) and with docs/deploy.md's PX4 parameters (its rover section's for
    a ground robot)."""
    from sim_bridge.px4.params import DEPLOY_PARAMS
    from sim_bridge.rover.params import ROVER_DEPLOY_PARAMS

    deploy = ROVER_DEPLOY_PARAMS if rover else DEPLOY_PARAMS
    params = [a for name, value in deploy for a in ("--param", f"{name}={value:g}")]
    return ["--signing-key", str(signing_key), "--require-signing", *params]


def run_bench(scenario_arg: str, out: Path | None, *, speed: float = 1.0,
              duration_s: float | None = None, loop_rate_hz: float = 100.0,
              mavlink_base_port: int = MAVLINK_BASE_PORT,
              radio_base_port: int = RADIO_BASE_PORT, preflight_s: float = PREFLIGHT_S,
              kill: tuple[str, float] | None = None, echo: Any = print,
              force: bool = False, faults: Sequence[Any] = (), quiet: bool = False,
              foxglove_port: int | None = None, gcs_base_port: int | None = GCS_BASE_PORT,
              position_source: str = "truth") -> dict[str, Any]:
    """Fly one bench run; return the summary written to ``summary.json``.

    ``position_source = "mocap"`` flies the vehicles on emulated motion capture
    (:mod:`offboard.bench_mocap`): poses enter through ODOMETRY and their latency is logged.

    ``kill = (role, t)`` SIGKILLs that agent's onboard process at mission time ``t`` [s]
    (the kill test); ``faults`` (``onboard.config.faults.Fault``) are routed to the process
    each acts in (:func:`fault_routes`).  Raises, before starting anything or making a
    folder, ``ValueError`` for a bad argument (``RunDirTaken`` for an ``out`` holding a run
    without ``force``) and
    :class:`PortTaken` if a port is in use; ``RuntimeError`` if a vehicle or the radio
    emulator dies.
    """
    from offboard.run_checks import claim_run_dir
    from onboard.config.scenarios import load_scenario
    from onboard.config.vehicles import load_vehicle

    # Every argument is checked before anything starts or any folder is made: a refusal
    # after launch leaves empty run folders and processes to clean up.
    if speed != 1.0:
        raise ValueError("--speed: the onboard processes and the radio emulator run on the "
                         "wall clock, so the bench runs in real time only (speed 1)")
    from offboard import bench_mocap as bm

    if position_source not in bm.POSITION_SOURCES:
        raise ValueError(f"--position-source must be one of {', '.join(bm.POSITION_SOURCES)}, "
                         f"got {position_source!r}")
    mocap = position_source == "mocap"
    scenario = load_scenario(scenario_arg)
    check_flyable(scenario)
    duration = float(duration_s if duration_s is not None else scenario.duration_s)
    if not (math.isfinite(duration) and 0.0 < duration <= scenario.duration_s):
        raise ValueError(f"--duration must be in (0, {scenario.duration_s:g}] s (the "
                         f"scenario's duration_s), got {duration:g}")
    lo, hi = LOOP_RATE_RANGE_HZ
    if not (math.isfinite(loop_rate_hz) and lo <= loop_rate_hz <= hi):
        raise ValueError(f"--loop-rate must be in [{lo:g}, {hi:g}] Hz, got {loop_rate_hz:g}")
    if not (math.isfinite(preflight_s) and PREFLIGHT_RANGE_S[0] <= preflight_s
            <= PREFLIGHT_RANGE_S[1]):
        raise ValueError(f"--preflight must be in [{PREFLIGHT_RANGE_S[0]:g}, "
                         f"{PREFLIGHT_RANGE_S[1]:g}] s (process start, arming and take-off "
                         f"happen in it), got {preflight_s:g}")
    for name, base, n in (("--mavlink-base-port", mavlink_base_port, 2),
                          ("--radio-base-port", radio_base_port, 5),
                          *((("--gcs-base-port", gcs_base_port, 2),) if gcs_base_port else ())):
        if not 1024 <= base <= 65535 - (n - 1):
            raise ValueError(f"{name} must be in [1024, {65535 - (n - 1)}] (it and the next "
                             f"{n - 1} ports are used), got {base}")
    for which in ("standon", "giveway"):
        vehicle = getattr(scenario, which).vehicle
        try:
            load_vehicle(vehicle)
        except (FileNotFoundError, ValueError) as exc:
            raise ValueError(f"{which}.vehicle {vehicle!r}: {exc}") from None
    if foxglove_port is not None and not 0 <= foxglove_port <= 65535:
        raise ValueError(f"--foxglove: port must be in 0..65535, got {foxglove_port}")
    ports = BenchPorts.from_bases(mavlink_base_port, radio_base_port)
    run_dir = out or Path("flight_logs") / (time.strftime("%Y%m%d-%H%M%S", time.gmtime())
                                             + f"-bench-{scenario.name}")
    run_dir = claim_run_dir(Path(run_dir), force)
    epoch = time.time() + preflight_s
    agent_values(run_dir, scenario_arg, scenario, ports, epoch, loop_rate_hz, duration)
    check_ports_free(ports)
    mocap_ports, forwarder_ports = bm.mocap_ports(radio_base_port)
    if mocap:
        check_ports_free(ports, extra=[
            *((f"emulated mocap ({r})", q) for r, q in zip(_ROLE_NAMES, mocap_ports, strict=True)),
            *((f"mocap forwarder ({r})", q) for r, q in zip(_ROLE_NAMES, forwarder_ports,
                                                           strict=True))])
    # A Foxglove port taken is refused here, before any folder is made.
    live = _live_collector(scenario, quiet, foxglove_port)
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        wall0 = time.monotonic()
        paths = write_configs(run_dir, scenario_arg, scenario, ports, epoch, loop_rate_hz,
                              duration, blackouts=[(f.t0_s, f.t0_s + f.duration_s)
                                                   for f in faults if f.kind == "radio_blackout"])
    except BaseException:
        live.close()
        raise
    launcher = Launcher(run_dir / "bench")
    stopped: list[str] = []

    def on_signal(signum: int, _frame: Any) -> None:
        raise KeyboardInterrupt(f"signal {signum}")

    # SIGINT too, explicitly: a bench started in the background of a script inherits SIGINT
    # ignored (POSIX, without job control), and Ctrl-C or kill -INT must still stop it
    # (fresh-clone CI of 48ca690 run with '&': a SIGINT 6 s in went unheard for the mission).
    old = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        launcher.start("radio_emulator", [sys.executable, "-m", "sim_bridge.radio.emulator",
                                          "--config", str(paths["emulator"])], critical=True)
        for role, sysid, spec, i in (("stand_on", STAND_ON_SYSID, scenario.standon, 0),
                                     ("give_way", GIVE_WAY_SYSID, scenario.giveway, 1)):
            argv = bench_vehicle_argv(scenario, sysid, spec, ports, i, paths[f"mavlink_{role}"],
                                      faults, epoch)
            launcher.start(f"vehicle_{role}", argv + gcs_mirror_argv(gcs_base_port, i) + (
                bm.mocap_vehicle_args(mocap_ports[i], forwarder_ports[i]) if mocap else []),
                critical=True)
        forwarders = (_start_forwarders(launcher, scenario, (mocap_ports, forwarder_ports),
                                        paths, run_dir, epoch) if mocap else [])
        for role in ("stand_on", "give_way"):
            mine = [a for f in faults if f.agent == role and fault_routes()[f.kind] == "onboard"
                    for a in ("--fault", f.spec)]
            # --force only when the user forced the folder: it then holds the old logs.
            launcher.start(f"onboard_{role}", _cli(
                "onboard", "--config", str(paths[role]), "--run-dir", str(run_dir),
                *(["--force"] if force else []), *mine, "--quiet",
                "--live-to", f"{live.address[0]}:{live.address[1]}"), critical=False)
        for child in forwarders:  # a forwarder that cannot stream stops the run here
            bm.wait_for_line(child.log_path, bm.STREAMING_PREFIX, child.proc)
        echo(f"bench: {scenario.name}, {duration:g} s mission after {preflight_s:g} s "
             f"pre-flight; run folder {run_dir}")
        echo(f"bench: {niceness_note(launcher.children[-1].proc.pid)}")
        _supervise(launcher, epoch, duration, kill, echo,
                   [f for f in faults if f.kind == "companion_freeze"], live)
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)
        live.close()
        # Onboard first (they land and close their logs), then vehicles and emulator.
        launcher.stop([c.name for c in launcher.children if c.name.startswith("onboard")])
        launcher.stop()
        stopped = [f"{c.name}={c.proc.returncode}" for c in launcher.children]
    summary = summarize(run_dir, scenario, duration, time.monotonic() - wall0)
    summary["processes"] = stopped
    summary["run_dir"] = str(run_dir)
    summary["position_source"] = position_source
    if mocap:
        summary["mocap"] = bm.latency_summary(run_dir, scenario)
    if faults:
        summary["faults"] = [{**f.record(), "injected_by": fault_routes()[f.kind]}
                             for f in faults]
    from onboard.logs.flightlog import write_summary

    write_summary(run_dir, summary)
    return summary


def _start_forwarders(launcher: Launcher, scenario: Any,
                      ports: tuple[tuple[int, int], tuple[int, int]], paths: dict[str, Path],
                      run_dir: Path, epoch: float) -> list[Child]:
    """One ``giveway mocap-forward`` per vehicle, started directly (``python -m
    onboard.mocap.service``: it streams within a second or two of its vehicle, before an
    onboard process, started after it, asks to arm)."""
    from offboard import bench_mocap as bm

    mocap_ports, forwarder_ports = ports
    return [launcher.start(f"mocap_{role}", [
        sys.executable, "-m", "onboard.mocap.service", *bm.forwarder_argv(
            mocap_port=mocap_ports[i], forwarder_port=forwarder_ports[i], sysid=sysid,
            start_enu_m=_start_xy(getattr(scenario, which)),
            signing_key=paths[f"mavlink_{role}"], run_dir=run_dir, role=role,
            epoch=epoch)[1:]], critical=True)
        for role, sysid, _, which, i in _ROLES]


def _supervise(launcher: Launcher, epoch: float, duration: float,
               kill: tuple[str, float] | None, echo: Any,
               freezes: Sequence[Any] = (), live: Any = None) -> None:
    """Wait for both onboard processes to finish; abort when a critical part dies.

    ``freezes`` (``companion_freeze`` faults) stop an onboard process's group with SIGSTOP
    for their window (the supervisor looks every 0.1 s, so to within 0.1 s)."""
    end = epoch + duration + SHUTDOWN_GRACE_S + 10.0
    onboard = [c for c in launcher.children if c.name.startswith("onboard")]
    reported: set[str] = set()
    frozen: set[int] = set()
    while time.time() < end:
        t_now = time.time() - epoch
        for n, f in enumerate(freezes):
            victim = next(c for c in onboard if c.name == f"onboard_{f.agent}")
            if n not in frozen and f.active(f.kind, f.agent, t_now):
                frozen.add(n)
                _signal_group(victim.proc, signal.SIGSTOP)
                echo(f"bench: {f.spec}: onboard_{f.agent} stopped at t = {t_now:.2f} s")
            elif n in frozen and not f.active(f.kind, f.agent, t_now):
                frozen.discard(n)
                _signal_group(victim.proc, signal.SIGCONT)
                echo(f"bench: {f.spec}: onboard_{f.agent} continued at t = {t_now:.2f} s")
        for c in launcher.children:
            if c.critical and not c.alive():
                raise RuntimeError(f"{c.name} exited with code {c.proc.returncode}; see "
                                   f"{c.log_path}")
            if not c.critical and not c.alive() and c.name not in reported:
                reported.add(c.name)
                t = time.time() - epoch
                if t < duration - 0.5:
                    echo(f"bench: {c.name} exited at t = {t:.1f} s with code "
                         f"{c.proc.returncode}; the other agent flies on")
        if kill is not None and time.time() - epoch >= kill[1]:
            victim = next(c for c in onboard if c.name == f"onboard_{kill[0]}")
            _signal_group(victim.proc, signal.SIGKILL)
            kill = None
        if live is not None:
            live.poll(t_now)
        if all(not c.alive() for c in onboard):
            return
        time.sleep(0.1)
    echo("bench: onboard processes did not finish in time; stopping them")


def _live_collector(scenario: Any, quiet: bool, foxglove_port: int | None) -> Any:
    """The bench's live view (progress line, Foxglove); ``ValueError`` if the Foxglove
    server cannot start."""
    from offboard.live.collector import LiveCollector

    band = (float(scenario.separation.s_min_m), float(scenario.separation.s_max_m))
    publisher = None
    if foxglove_port is not None:
        from onboard.runtime.live_foxglove import open_publisher

        publisher = open_publisher(foxglove_port, band, agents=[r[0] for r in _ROLES])
        print(f"bench: Foxglove live stream on ws://127.0.0.1:{publisher.port} (layout "
              f"offboard/foxglove/giveway_layout.json)", file=sys.stderr, flush=True)
    return LiveCollector(band, quiet=quiet, foxglove=publisher)


def gcs_mirror_argv(gcs_base_port: int | None, i: int) -> list[str]:
    """Vehicle ``i``'s ground-station mirror (``giveway sim-bridge --gcs``): UDP to
    ``gcs_base_port + i``, where QGroundControl or MAVProxy listens (docs/sim-bridge.md)."""
    if gcs_base_port is None:
        return []
    return ["--gcs", f"udpout:127.0.0.1:{gcs_base_port + i}"]


def summarize(run_dir: Path, scenario: Any, duration_s: float, wall_s: float) -> dict:
    """``summary.json`` from the MCAP logs via ``offboard.analysis.metrics.analyze``."""
    from offboard.analysis.metrics import analyze
    from onboard.logs.flightlog import SUMMARY_FILE

    m = analyze(run_dir)
    sep = m.separation or {}
    tracking = m.tracking or {}
    track_max = [v.get("max_m") for v in tracking.values() if isinstance(v, dict)]
    msgs = (m.messages or {}).get("by_direction_kind", {})
    # Flown duration: the agents log until the autopilot confirms the landing, a step or
    # two past the mission's end, and the analysis measures that span.
    spans = [float(t[-1]) for t, _ in m.series.get("paths", {}).values() if len(t)]
    return {
        "scenario": scenario.name, "seed": int(scenario.seed),
        "duration_s": max(spans) if spans else duration_s, "mission_s": duration_s,
        "s_min_m": scenario.separation.s_min_m, "s_max_m": scenario.separation.s_max_m,
        "min_separation_m": sep.get("min_separation_m"),
        "max_separation_m": sep.get("max_separation_m"),
        "violations_min": sep.get("violations_min"), "violations_max": sep.get("violations_max"),
        "messages": msgs, "events": (m.events or {}).get("by_type", {}),
        "max_tracking_error_m": max((v for v in track_max if v is not None), default=None),
        "wall_s": wall_s, "shell": "bench",
        # summary.json is written from this dict: its absence now is no news.
        "notes": [n for n in m.notes if not n.startswith(f"{SUMMARY_FILE} missing")],
        "loop": m.loop,
        # Span each agent logged against the mission flown (a killed onboard logs less).
        "coverage": m.coverage,
        **({"obstacle_violations": m.airspace["obstacle_violations"],
            "volume_violations": m.airspace["volume_violations"],
            "airspace": m.airspace["record"]} if m.airspace else {}),
    }


def add_cli(sub: Any) -> None:
    from offboard.run_checks import add_force_argument

    p = sub.add_parser("bench", help="fly a scenario on loopback: 2 sim vehicles, radio "
                       "emulator, 2 onboard processes",
                       description="Fly a scenario on loopback with the flight code: two "
                       "sim_bridge vehicles, the radio emulator and two onboard processes; "
                       "write the run folder, print its analysis and the verdict of "
                       "`giveway accept` (exit 0 PASS, 1 FAIL, 2 bad input, 3 port taken; "
                       "docs/bench.md).")
    p.add_argument("scenario", nargs="?", default="relay", help="scenario name or path")
    p.add_argument("--out", type=Path, default=None, help="run folder")
    p.add_argument("--speed", type=float, default=1.0,
                   help="time factor (only 1: the onboard processes run on the wall clock)")
    p.add_argument("--duration", type=float, default=None,
                   help="fly only the first DURATION s of the scenario")
    p.add_argument("--loop-rate", type=float, default=100.0,
                   help="onboard loop rate [Hz], 20..250 (the lockstep runs the scenario's "
                   "control_hz)")
    p.add_argument("--no-plots", action="store_true", help="report without figures")
    p.add_argument("--preflight", type=float, default=PREFLIGHT_S,
                   help="seconds from launch to the mission start (process start, arming, "
                   "take-off)")
    p.add_argument("--mavlink-base-port", type=int, default=MAVLINK_BASE_PORT,
                   help="onboard MAVLink ports: this (stand-on) and the next (give-way)")
    p.add_argument("--radio-base-port", type=int, default=RADIO_BASE_PORT,
                   help="first of the 5 radio/emulator ports")
    add_force_argument(p)
    p.add_argument("--position-source", choices=("truth", "mocap"), default="truth",
                   help="where the vehicles' position estimate comes from: truth (default) or "
                        "mocap (emulated motion capture through ODOMETRY, docs/bench.md)")
    p.add_argument("--fault", action="append", default=[],
                   metavar="KIND:AGENT@T:DURATION[:AMOUNT]",
                   help="inject a fault (repeatable), as `giveway sim --fault`; routed to the "
                        "vehicle, onboard process or radio emulator (docs/faults.md)")
    p.add_argument("--quiet", action="store_true",
                   help="no progress line (t, separation, modes, messages: once a second)")
    p.add_argument("--foxglove", type=int, nargs="?", const=8765, default=None,
                   metavar="PORT", help="serve a live Foxglove stream on ws://127.0.0.1:PORT "
                   "(default 8765; needs giveway[live]; docs/bench.md)")
    p.add_argument("--gcs-base-port", type=int, default=GCS_BASE_PORT, metavar="P",
                   help="each vehicle mirrors its MAVLink stream to UDP P + i (i = 0 "
                   "stand-on, 1 give-way) for QGroundControl/MAVProxy; 0 = no mirror")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from offboard.run_checks import EXIT_FAIL, print_verdict
    from onboard.config.faults import parse_faults

    try:
        faults = parse_faults(args.fault)
    except ValueError as exc:
        print(f"giveway bench: {exc}", file=sys.stderr)
        return 2
    try:
        summary = run_bench(args.scenario, args.out, speed=args.speed,
                            duration_s=args.duration, loop_rate_hz=args.loop_rate,
                            mavlink_base_port=args.mavlink_base_port,
                            radio_base_port=args.radio_base_port, preflight_s=args.preflight,
                            force=args.force, faults=faults, quiet=args.quiet,
                            foxglove_port=args.foxglove,
                            gcs_base_port=args.gcs_base_port or None,
                            position_source=args.position_source)
    except PortTaken as exc:
        print(f"giveway bench: {exc}", file=sys.stderr)
        return 3
    except (ValueError, RuntimeError, OSError) as exc:
        print(f"giveway bench: {exc}", file=sys.stderr)
        return 2
    keys = ("scenario", "duration_s", "s_min_m", "s_max_m", "min_separation_m",
            "max_separation_m", "violations_min", "violations_max", "max_tracking_error_m",
            "wall_s", "processes")
    for k in keys:
        print(f"{k:>22}: {summary.get(k)}")
    # The same analysis `giveway analyze RUN_DIR` runs: recomputed from the logs, checked
    # against summary.json, with its report and figures in RUN_DIR/analysis.
    from offboard.analysis.metrics import analyze
    from offboard.analysis.report import write_outputs

    run_dir = Path(summary["run_dir"])
    metrics = analyze(run_dir)
    report = write_outputs(metrics, run_dir / "analysis", plots=not args.no_plots)
    for note in metrics.notes:
        print(f"note: {note}")
    print(f"report: {report}")
    # The verdict of `giveway accept RUN_DIR` (summary/log agreement is one of its items).
    return 0 if print_verdict(run_dir) else EXIT_FAIL
