"""Tests of the onboard runtime: the agent config, the pure loop core on a simulated
clock, and the real process against sim_bridge vehicles on loopback."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from _ports import free_port

from onboard.autopilot.rover import setpoint_message
from onboard.autopilot.supervisor import Phase, SupervisorConfig
from onboard.autopilot.translate import parse_message, request_message
from onboard.config import agent as cfgmod
from onboard.runtime.guidance import GuidanceStep, LocalState, SoloGuidance, ThreadedGuidance
from onboard.runtime.loop import (
    IDLE_THRUST_NORM,
    TAKEOFF_A_MAX_MPS2,
    TAKEOFF_V_MAX_MPS,
    CoreParams,
    FlightTracker,
    OnboardCore,
    rest_to_rest,
    takeoff_duration_s,
)
from onboard.runtime.process import Parts, load_channel_params, unit_guidance
from onboard.trajectories.bezier import BezierCurve
from onboard.trajectories.trajectory import Trajectory
from onboard.units.build import build_units

REPO = Path(__file__).resolve().parent.parent


# ------------------------------------------------------------------------ agent config

@pytest.mark.parametrize("name", ["give_way.toml", "stand_on.toml", "solo_sitl.toml",
                                  "solo_ardupilot_sitl.toml"])
def test_example_configs_load(name):
    cfg = cfgmod.load_agent_config(REPO / "configs" / name)
    assert cfg.role in cfgmod.ROLES and 1 <= cfg.sysid <= 254
    assert (cfg.radio is None) == (cfg.role == "solo")
    assert cfg.autopilot.firmware == ("ardupilot" if "ardupilot" in name else "px4")


BASE = {"role": "give_way", "sysid": 2, "scenario": "relay",
        "autopilot": {"url": "udp://:14541", "insecure": True},
        "radio": {"local": "127.0.0.1:15002", "peer": "127.0.0.1:15001", "peer_sysid": 1,
                  "key_file": "k.psk"}}


def _with(path, value):
    data = {k: (dict(v) if isinstance(v, dict) else v) for k, v in BASE.items()}
    *head, last = path.split(".")
    table = data
    for h in head:
        table = table[h]
    if value is None:
        del table[last]
    else:
        table[last] = value
    return data


@pytest.mark.parametrize(("path", "value", "field"), [
    ("role", "leader", "role"),
    ("sysid", 0, "sysid"),
    ("sysid", 255, "sysid"),
    ("sysid", True, "sysid"),
    ("loop_rate_hz", 1000, "loop_rate_hz"),
    ("loop_rate_hz", 10, "loop_rate_hz"),
    ("autopilot.url", "tcp://:5760", "autopilot.url"),
    ("autopilot.firmware", "apm", "autopilot.firmware"),
    ("autopilot.origin_enu_m", [0, 0], "autopilot.origin_enu_m"),
    ("autopilot.heartbeat_timeout_s", 0.1, "autopilot.heartbeat_timeout_s"),
    ("radio.peer_sysid", 2, "radio.peer_sysid"),
    ("radio.local", "nohost", "radio.local"),
    ("radio.peer", "h:70000", "radio.peer"),
    ("radio.key_file", None, "radio.key_file"),
    ("scenario", None, "scenario"),
    ("run_epoch_unix_s", 12.0, "run_epoch_unix_s"),
    ("typo_field", 1, "typo_field"),
])
def test_bad_fields_are_named(path, value, field, tmp_path):
    with pytest.raises(cfgmod.ConfigError, match=field.replace(".", r"\.")):
        cfgmod.parse_agent_config(_with(path, value), tmp_path / "a.toml")


def test_relative_paths_resolve_next_to_the_file(tmp_path):
    cfg = cfgmod.parse_agent_config(_with("log_dir", "logs"), tmp_path / "a.toml")
    assert cfg.log_dir == tmp_path / "logs" and cfg.radio.key_file == tmp_path / "k.psk"


def test_dump_round_trips(tmp_path):
    data = _with("autopilot.origin_enu_m", [1.5, -2.0, 0.0])
    path = tmp_path / "a.toml"
    path.write_text(cfgmod.dump_agent_config(data))
    cfg = cfgmod.load_agent_config(path)
    np.testing.assert_array_equal(cfg.autopilot.origin_enu_m, [1.5, -2.0, 0.0])
    assert cfg.radio.peer == ("127.0.0.1", 15001)


def test_solo_must_not_have_a_radio(tmp_path):
    with pytest.raises(cfgmod.ConfigError, match="radio"):
        cfgmod.parse_agent_config(_with("role", "solo"), tmp_path / "a.toml")


def test_syntax_error_names_the_file(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("role = \n")
    with pytest.raises(cfgmod.ConfigError, match="bad.toml"):
        cfgmod.load_agent_config(path)


# ------------------------------------------------------------------------ take-off


def test_takeoff_segment_respects_its_caps():
    p0, p1 = np.zeros(3), np.array([3.0, 4.0, 12.0])
    dur = takeoff_duration_s(float(np.linalg.norm(p1 - p0)))
    traj = rest_to_rest(p0, p1, 0.0, dur)
    t = np.linspace(0.0, dur, 2001)
    v = np.linalg.norm(traj.eval(t, 1), axis=1)
    a = np.linalg.norm(traj.eval(t, 2), axis=1)
    # Dense sampling (2001 points) of a smooth degree-9 polynomial: 1e-3 relative margin.
    assert v.max() <= TAKEOFF_V_MAX_MPS * (1 + 1e-3)
    assert a.max() <= TAKEOFF_A_MAX_MPS2 * (1 + 1e-3)
    # One of the two caps is active (the duration is the shortest allowed).
    assert max(v.max() / TAKEOFF_V_MAX_MPS, a.max() / TAKEOFF_A_MAX_MPS2) > 0.99
    flat = traj.flat_outputs(dur)
    np.testing.assert_allclose(flat[0], p1, atol=1e-9)
    np.testing.assert_allclose(flat[1:], 0.0, atol=1e-9)


# ------------------------------------------------- the pure core against the real vehicle

class WireHarness:
    """OnboardCore and sim_bridge's Px4Vehicle in one process on a simulated clock,
    every message packed to bytes and parsed again (the real MAVLink codec both ways)."""

    def __init__(self, core, vehicle, sysid=1):
        from pymavlink.dialects.v20 import common as mavlink

        self.core, self.vehicle = core, vehicle
        self.to_vehicle = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=191)
        self.to_core = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
        self.rx_vehicle = mavlink.MAVLink(None)
        self.rx_core = mavlink.MAVLink(None)
        self.pending: list = []
        self.outputs: list = []
        self.t = self.t0 = core.sup.t_phase  # vehicle time 0 = the core's first step

    def _through(self, msg, tx, rx):
        return rx.parse_buffer(msg.pack(tx)) or []

    def run(self, t_end, period=0.01, stop_at=None, on_step=None):

        while self.t < t_end:
            self.t = t = round(self.t + period, 9)
            replies = []
            for msg in self.vehicle.advance(t - self.t0) + self.pending:
                replies += self._through(msg, self.to_core, self.rx_core)
            self.pending = []
            telemetry = [x for x in (parse_message(m, t) for m in replies) if x is not None]
            out = self.core.step(t, telemetry, [], stop_at is not None and t >= stop_at)
            self.outputs.append((t, out))
            wire = [request_message(1, c) for c in out.commands]
            if out.setpoint is not None:
                wire.append(setpoint_message(int(t * 1e3), 1, out.setpoint))
            for msg in wire:
                for parsed in self._through(msg, self.to_vehicle, self.rx_vehicle):
                    self.pending += self.vehicle.receive(parsed, t - self.t0)
            if on_step is not None:
                on_step(t, out)
            if out.done:
                return out
        return out


def _solo_core(t_start, duration_s, hover_m=(0.0, 0.0, 2.0), firmware="px4"):
    from onboard.config.vehicles import load_vehicle

    vehicle = load_vehicle("crazyflie")
    traj = Trajectory.hover(np.array(hover_m), 0.0, duration_s)
    params = CoreParams(supervisor=SupervisorConfig(firmware=firmware), origin_enu_m=np.zeros(3),
                                duration_s=duration_s)
    tracker = FlightTracker(vehicle, 0.01)
    return OnboardCore(params, SoloGuidance(traj), tracker, t_start), vehicle


# Hover tracking on the software PX4 (no wind, 1 cm sensor noise at most): the flatness
# controller of issue 4 holds a hover within a few centimetres; 0.15 m is the take-off
# acceptance radius PX4's navigator uses (sim_bridge/px4/modes.py), a loose, outside bound.
HOVER_TOL_M = 0.15


def test_core_flies_the_software_px4_from_ground_to_hover_and_lands_on_stop():
    from sim_bridge.px4.vehicle import Px4Vehicle

    core, params = _solo_core(t_start=-12.0, duration_s=8.0)
    vehicle = Px4Vehicle(1, params)
    harness = WireHarness(core, vehicle)
    errors = []

    def check(t, out):
        if t > 4.0 and out.phase is Phase.OFFBOARD:
            errors.append(np.linalg.norm(np.array(vehicle.local_p_m()) - [0, 0, 2.0]))

    out = harness.run(20.0, on_step=check)
    phases = [o.phase for _, o in harness.outputs]
    assert Phase.OFFBOARD in phases and out.phase is Phase.DONE
    assert phases.index(Phase.OFFBOARD) < phases.index(Phase.LANDING)
    # Before OFFBOARD every streamed setpoint is the idle proof-of-life one.
    first_offboard = phases.index(Phase.OFFBOARD)
    for _, o in harness.outputs[:first_offboard]:
        if o.setpoint is not None:
            assert o.setpoint.thrust_norm == pytest.approx(IDLE_THRUST_NORM)
    assert errors and max(errors) < HOVER_TOL_M
    # The log begins at t = 0 with the preflight milestones, all at t < 0.
    records = [r for _, o in harness.outputs for r in o.records]
    assert all(r.t >= 0.0 for r in records)
    pre = [r for r in records if r.topic == "/events" and r.fields["type"] == "preflight"]
    assert len(pre) == 1 and all(v < 0 for v in pre[0].fields["details"].values())


def test_mode_taken_away_mid_flight_stops_streaming_for_good():
    from pymavlink.dialects.v20 import common as mavlink

    from sim_bridge.px4.vehicle import Px4Vehicle

    core, params = _solo_core(t_start=-12.0, duration_s=30.0)
    vehicle = Px4Vehicle(1, params)
    harness = WireHarness(core, vehicle)
    harness.run(2.0)
    assert core.sup.phase is Phase.OFFBOARD
    # A ground station (sysid 255) switches the vehicle to AUTO.LOITER (hold).
    gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    cmd = mavlink.MAVLink_command_long_message(1, 1, 176, 0, 1, 4, 3, 0, 0, 0, 0)
    parsed = mavlink.MAVLink(None).parse_buffer(cmd.pack(gcs))
    vehicle.receive(parsed[0], 2.0 - harness.t0)
    out = harness.run(6.0)
    assert out.phase is Phase.CONTROL_TAKEN and out.done
    assert out.setpoint is None and not out.commands


# ------------------------------------------------------- the real process on loopback

import os  # noqa: E402
import signal  # noqa: E402
import socket  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402


def _cli(*args):
    return [sys.executable, "-m", "offboard.cli", *args]


def _solo_config(tmp_path, port, duration_s):
    """The shipped configs/solo_sitl.toml (docs/deploy.md section 6), moved to a free
    port and a temporary log folder."""
    import tomllib

    data = tomllib.loads((REPO / "configs" / "solo_sitl.toml").read_text())
    data["autopilot"]["url"] = f"udp://127.0.0.1:{port}"
    data.update(log_dir=str(tmp_path / "logs"), duration_s=duration_s)
    path = tmp_path / "solo.toml"
    path.write_text(cfgmod.dump_agent_config(data))
    return path


class Procs:
    """Child processes of a test, each in its own process group, always stopped."""

    def __init__(self):
        self.procs = []

    def start(self, argv, log):
        p = subprocess.Popen(argv, stdout=open(log, "wb"), stderr=subprocess.STDOUT,
                             start_new_session=True, cwd=REPO)
        self.procs.append(p)
        return p

    def stop(self):
        for p in self.procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in self.procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()


@pytest.fixture
def procs():
    p = Procs()
    yield p
    p.stop()


# How long pre-flight takes on the bench vehicle: process start (~5 s on a loaded 2-core
# machine), connect, arm, 1 s pre-stream, OFFBOARD, take-off to 2 m (3.5 s by
# takeoff_duration_s).
PREFLIGHT_S = 12.0


def test_solo_process_flies_sim_bridge_and_stops_cleanly_on_sigterm(tmp_path, procs):
    from onboard.logs.flightlog import read_agent_log

    port = free_port()
    procs.start(_cli("sim-bridge", "--sysid", "1", "--mavlink", f"udpout:127.0.0.1:{port}"),
                tmp_path / "vehicle.log")
    cfg = _solo_config(tmp_path, port, duration_s=60.0)
    epoch = time.time() + PREFLIGHT_S
    onboard = procs.start(_cli("onboard", "--config", str(cfg), "--epoch", repr(epoch),
                               "--run-dir", str(tmp_path / "run")), tmp_path / "onboard.log")
    time.sleep(max(epoch + 3.0 - time.time(), 0.0))
    assert onboard.poll() is None, (tmp_path / "onboard.log").read_text()
    os.killpg(onboard.pid, signal.SIGTERM)
    assert onboard.wait(timeout=15) == 0, (tmp_path / "onboard.log").read_text()
    # solo_sitl.toml flies an unsigned udp link on purpose (insecure = true): warned.
    assert "WARNING: autopilot link" in (tmp_path / "onboard.log").read_text()
    log = read_agent_log(tmp_path / "run" / "solo.mcap")
    assert log.lost.complete  # closed cleanly: summary section and close record present
    events = [r["type"] for r in log.topics["/events"]]
    assert events[0] == "preflight" and "autopilot.landing" in events
    assert "autopilot.done" in events
    # Hovering from 1 s into the mission on (a late take-off is allowed to settle).
    p = np.array([r["p"] for r in log.topics["/state"] if r["t"] >= 1.0])
    assert len(p) and np.all(np.linalg.norm(p - [0.0, 0.0, 2.0], axis=1) < HOVER_TOL_M)
    assert len(log.topics["/loop"]) >= 250  # 3 s at 100 Hz, allowing for a slow start


FUZZ_DATAGRAMS = 50_000  # per port (autopilot link, inter-agent radio): 100,000 in all


def _give_way_config(tmp_path, port, radio_port, peer_port, duration_s):
    from onboard.config.keys import generate_psk, write_psk

    key = tmp_path / "link.psk"
    write_psk(key, generate_psk())
    # Flown alone: no stand-on answers the pre-flight start confirmation, which would
    # refuse the mission (tests/test_preflight.py); this test is about the flight.
    scenario = tmp_path / "relay_alone.toml"
    scenario.write_text((REPO / "scenarios" / "relay.toml").read_text()
                        + "\n[preflight]\nrequired = false\n")
    path = tmp_path / "give_way.toml"
    path.write_text(cfgmod.dump_agent_config({
        "role": "give_way", "sysid": 2, "scenario": str(scenario), "vehicle": "crazyflie",
        "loop_rate_hz": 100, "log_dir": str(tmp_path / "logs"), "duration_s": duration_s,
        "autopilot": {"url": f"udp://127.0.0.1:{port}", "insecure": True},
        "radio": {"local": f"127.0.0.1:{radio_port}", "peer": f"127.0.0.1:{peer_port}",
                  "peer_sysid": 1, "key_file": str(key)}}))
    return path


def _garbage(rng, valid):
    kind = rng.integers(3)
    if kind == 0:
        return rng.bytes(int(rng.integers(1, 400)))
    frame = bytearray(valid[rng.integers(len(valid))])
    if kind == 1:
        return bytes(frame[: rng.integers(1, len(frame))])
    frame[rng.integers(len(frame))] ^= 1 << int(rng.integers(8))
    return bytes(frame)


def test_garbage_datagrams_at_the_onboard_process_do_not_crash_it(tmp_path, procs):
    """50,000 datagrams at each of the give-way's two ports while it flies: random bytes,
    truncated and bit-flipped MAVLink frames and frames of foreign systems at the autopilot
    port; random bytes, truncated and bit-flipped sealed packets at the radio port. It
    keeps flying, counts all of it as malformed or rejected, and ends cleanly."""
    from pymavlink.dialects.v20 import common as mavlink

    from onboard.link.crypto import LinkKeys
    from onboard.link.messages import Codec, Heartbeat
    from onboard.logs.flightlog import read_agent_log

    port, radio_port, peer_port = free_port(), free_port(), free_port()
    procs.start(_cli("sim-bridge", "--sysid", "2", "--mavlink", f"udpout:127.0.0.1:{port}",
                     "--spawn-enu", "0,6.5"), tmp_path / "vehicle.log")
    cfg = _give_way_config(tmp_path, port, radio_port, peer_port, duration_s=60.0)
    epoch = time.time() + PREFLIGHT_S + 2.0  # + unit construction of the give-way
    onboard = procs.start(_cli("onboard", "--config", str(cfg), "--epoch", repr(epoch),
                               "--run-dir", str(tmp_path / "run")), tmp_path / "onboard.log")
    time.sleep(max(epoch - time.time(), 0.0))
    rng = np.random.default_rng(7)
    mav = mavlink.MAVLink(None, srcSystem=2, srcComponent=1)
    foreign = mavlink.MAVLink(None, srcSystem=9, srcComponent=1)
    mav_valid = [mav.heartbeat_encode(2, 12, 29, 0, 4).pack(mav),
                 mav.local_position_ned_encode(1, 50.0, 50.0, -50.0, 0, 0, 0).pack(foreign),
                 mav.command_ack_encode(176, 2, 0, 0, 2, 191).pack(foreign)]
    # Sealed under a key the agent does not have: valid framing, wrong authentication.
    forger = Codec(LinkKeys.from_psk(bytes(32 * [7]), 1, 2), session_id=1)
    radio_valid = [forger.encode(Heartbeat(sender_id=1, seq=k, t_send_s=1.0))
                   for k in range(4)]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for _ in range(0, FUZZ_DATAGRAMS, 50):
            for _ in range(50):
                s.sendto(_garbage(rng, mav_valid), ("127.0.0.1", port))
                s.sendto(_garbage(rng, radio_valid), ("127.0.0.1", radio_port))
            # ~10,000 datagrams/s per port: garbage at a rate the loop parses while it
            # flies (a denial-of-service flood is another matter: it ends in the
            # heartbeat-loss failsafe, which is the safe outcome).
            time.sleep(0.005)
    assert onboard.poll() is None, (tmp_path / "onboard.log").read_text()
    os.killpg(onboard.pid, signal.SIGTERM)
    assert onboard.wait(timeout=20) == 0, (tmp_path / "onboard.log").read_text()
    log = read_agent_log(tmp_path / "run" / "give_way.mcap")
    assert log.lost.complete
    stats = log.topics["/loop_stats"][-1]
    # The flood arrived (UDP on loopback may still drop a little under load) and was
    # counted as malformed or rejected, never as telemetry or peer data.
    # The link is pinned to the vehicle's address once it spoke, so the MAVLink garbage
    # (from another port) is dropped unread; the parser's own fuzzing is in test_autopilot.
    assert stats["chunks_in"] + stats["autopilot_unpinned_in"] > FUZZ_DATAGRAMS // 2
    assert stats["autopilot_unpinned_in"] > FUZZ_DATAGRAMS // 4
    assert stats["radio_rejected"] > FUZZ_DATAGRAMS // 2 and stats["radio_received"] == 0
    types = [r["type"] for r in log.topics["/events"]]
    assert "autopilot.control_taken" not in types and "autopilot.failed" not in types
    assert "reception" not in types  # nothing forged got through to the control unit
    p = np.array([r["p"] for r in log.topics["/state"]])
    assert np.all(np.isfinite(p)) and np.all(p[:, 2] > 1.0)  # still flying


def test_autopilot_silent_mid_flight_is_link_lost_and_streaming_stops():
    from sim_bridge.px4.vehicle import Px4Vehicle

    core, params = _solo_core(t_start=-12.0, duration_s=30.0)
    vehicle = Px4Vehicle(1, params)
    harness = WireHarness(core, vehicle)
    harness.run(2.0)
    assert core.sup.phase is Phase.OFFBOARD
    t_silent = harness.t
    t_heartbeat = core.sup.heartbeat.t
    outs = []
    while harness.t < t_silent + 5.0:  # the vehicle is gone: no telemetry any more
        harness.t = round(harness.t + 0.01, 9)
        out = core.step(harness.t, [], [], False)
        outs.append((harness.t, out))
        if out.done:
            break
    t_lost = next(t for t, o in outs if o.phase is Phase.LINK_LOST)
    # Declared lost at the first 10 ms step at which the last heartbeat is older than the
    # timeout: not before it, and at most one step (plus float round-off) after.
    timeout = SupervisorConfig().heartbeat_timeout_s
    assert timeout < t_lost - t_heartbeat <= timeout + 0.01 + 1e-9
    lost = next(o for t, o in outs if t == t_lost)
    assert lost.setpoint is None and [c.label for c in lost.commands] == ["set mode AUTO.LAND"]
    assert lost.done


TILT_MAX_DEG = 30.0  # the relay scenario's agents' tilt limit


def test_a_reference_the_vehicle_cannot_fly_is_clamped_and_flagged():
    """A 20 m step in the reference (a trajectory no quadrotor follows) after take-off:
    the setpoint stays within the tilt cone and 0..1 thrust, and the run says so."""
    from onboard.config.vehicles import load_vehicle
    from sim_bridge.px4.vehicle import Px4Vehicle

    vehicle_params = load_vehicle("crazyflie")
    jump = Trajectory([
        BezierCurve(np.tile([0.0, 0.0, 2.0], (10, 1)), 0.0, 1.0),
        BezierCurve(np.vstack([np.tile([0.0, 0.0, 2.0], (5, 1)),
                                       np.tile([20.0, 0.0, 2.0], (5, 1))]), 1.0, 1.3)])
    params = CoreParams(supervisor=SupervisorConfig(), origin_enu_m=np.zeros(3),
                                duration_s=3.0)
    core = OnboardCore(params, SoloGuidance(jump),
                               FlightTracker(vehicle_params, 0.01, TILT_MAX_DEG),
                               -12.0)
    harness = WireHarness(core, Px4Vehicle(1, vehicle_params))
    harness.run(3.0)
    records = [r for _, o in harness.outputs for r in o.records]
    clamped = [r for r in records
               if r.topic == "/events" and r.fields["type"] == "setpoint_clamped"]
    assert clamped and 1.0 <= clamped[0].t <= 1.3
    sps = [r.fields for r in records if r.topic == "/setpoint"]
    assert any(f["saturated"] or not f["feasible"] for f in sps)
    assert all(0.0 <= f["thrust_norm"] <= 1.0 for f in sps)
    # The controller projects into its tilt cone (1.8); allow float round-off only.
    assert max(f["tilt_deg"] for f in sps) <= TILT_MAX_DEG + 1e-6


def test_core_against_the_vehicle_is_deterministic():
    """Same inputs, same outputs: two runs of core + software PX4 agree bit for bit."""
    from sim_bridge.px4.vehicle import Px4Vehicle

    runs = []
    for _ in range(2):
        core, params = _solo_core(t_start=-8.0, duration_s=1.0)
        harness = WireHarness(core, Px4Vehicle(1, params))
        harness.run(2.0)
        runs.append([(t, o.phase, None if o.setpoint is None else
                      (tuple(o.setpoint.q_ned_frd_wxyz), o.setpoint.thrust_norm))
                     for t, o in harness.outputs])
    assert runs[0] == runs[1]


# ------------------------------------------------------------ the guidance worker thread

import threading  # noqa: E402


class GatedGuidance:
    """A guidance whose step waits on a gate: it stands for a planning step that takes
    longer than a tick. Records what it was called with."""

    def __init__(self):
        self.gate = threading.Event()
        self.gate.set()
        self.calls = []
        self.traj = Trajectory.hover(np.zeros(3), 0.0, 1.0)

    def start_point(self):
        return np.zeros(3)

    def step(self, t, local, inbox):
        self.gate.wait(5.0)
        self.calls.append((t, list(inbox)))
        if t < 0:
            raise RuntimeError("boom")
        return GuidanceStep(trajectory=self.traj, outbox=(f"msg@{t}",))


BUDGET_S = 0.02  # half a 25 Hz tick: generous for a step that returns at once


def test_threaded_guidance_uses_a_fast_step_in_the_same_tick():
    inner = GatedGuidance()
    g = ThreadedGuidance(inner, BUDGET_S)
    assert g.step(0.0, None, ["a"]).outbox == ("msg@0.0",)
    assert g.step(0.1, None, []).outbox == ("msg@0.1",)
    assert g.late_steps == 0


def test_threaded_guidance_never_waits_for_a_slow_step_and_loses_nothing():
    inner = GatedGuidance()
    g = ThreadedGuidance(inner, BUDGET_S)
    g.step(0.0, None, [])
    inner.gate.clear()  # the next step is slow
    out = g.step(0.1, None, ["r1"])
    assert out.outbox == () and out.trajectory is inner.traj  # last trajectory kept
    out = g.step(0.2, None, ["r2"])  # worker still busy: r2 is queued, nothing blocks
    assert out.outbox == () and g.late_steps == 1
    inner.gate.set()
    outs: list = []
    deadline = time.monotonic() + 5.0
    while "msg@0.1" not in outs:
        outs += g.step(0.3, None, []).outbox
        assert time.monotonic() < deadline
    outs += g.step(0.4, None, []).outbox
    # Every step's outbox came out exactly once, in order; the message queued while the
    # worker was busy reached the unit with the next submission, exactly once.
    assert outs == sorted(set(outs), key=outs.index) and outs[0] == "msg@0.1"
    assert [m for c in inner.calls for m in c[1]] == ["r1", "r2"]


def test_threaded_guidance_reraises_the_units_error():
    g = ThreadedGuidance(GatedGuidance(), BUDGET_S)
    with pytest.raises(RuntimeError, match="boom"):
        g.step(-1.0, None, [])


class FailingGuidance(SoloGuidance):
    """Hover guidance that raises at ``t_fail`` (as planning.Infeasible escaped a unit)."""

    def __init__(self, traj, t_fail):
        super().__init__(traj)
        self.t_fail = t_fail

    def step(self, t, local, inbox):
        if t >= self.t_fail:
            raise ArithmeticError("planner blew up")
        return super().step(t, local, inbox)


def test_a_failing_control_unit_ends_in_hover_and_landing_not_a_crash():
    from onboard.config.vehicles import load_vehicle
    from sim_bridge.px4.vehicle import Px4Vehicle

    vehicle_params = load_vehicle("crazyflie")
    traj = Trajectory.hover(np.array([0.0, 0.0, 2.0]), 0.0, 30.0)
    params = CoreParams(supervisor=SupervisorConfig(), origin_enu_m=np.zeros(3),
                                duration_s=30.0)
    core = OnboardCore(params, FailingGuidance(traj, 1.0),
                               FlightTracker(vehicle_params, 0.01, TILT_MAX_DEG), -12.0)
    harness = WireHarness(core, Px4Vehicle(1, vehicle_params))
    out = harness.run(5.0)
    assert out.done and out.phase is Phase.DONE
    assert core.guidance_error.startswith("ArithmeticError")
    types = [r.fields["type"] for _, o in harness.outputs for r in o.records
             if r.topic == "/events"]
    assert types.index("guidance_failed") < types.index("autopilot.landing")


# ------------------------------------------------------------ the control units as wired


def test_units_are_the_lockstep_units_and_talk_through_the_adapter():
    """The runtime's guidance for each role is built by the lockstep's build_units; a
    request of the give-way, handed to the stand-on as the radio would (ACKs filtered
    out), is answered with S_S."""
    from onboard.config.scenarios import load_scenario
    from onboard.link.messages import Ack, MessageKind
    from onboard.runtime.radio import Received

    scen = load_scenario("relay")
    parts = Parts(scenario=scen, scenario_name="relay", vehicle=None,
                          duration_s=60.0, role_spec=scen.giveway)
    cfgs = {role: cfgmod.parse_agent_config(
        {**BASE, "role": role, "sysid": sid,
         "radio": {**BASE["radio"], "peer_sysid": 3 - sid}}, REPO / "configs" / "x.toml")
        for role, sid in (("stand_on", 1), ("give_way", 2))}
    g = {role: unit_guidance(cfgs[role], parts) for role in cfgs}
    ref = build_units(scen, "event", load_channel_params(scen), 0.15)
    for role in g:
        np.testing.assert_array_equal(g[role].start_point(),
                                      np.asarray(ref[role].cfg.desired.eval(0.0)))
    here = LocalState(0.0, np.array([0.0, 6.5, 2.5]), np.zeros(3), np.zeros(3),
                              np.array([1.0, 0, 0, 0]))
    # Step the give-way until it asks for data (its first request is due within seconds).
    request, t = None, 0.0
    while request is None and t < 10.0:
        out = g["give_way"].step(t, here, [])
        request = next((m for m in out.outbox if m.kind is MessageKind.REQUEST), None)
        t = round(t + 0.01, 9)
    assert request is not None
    ack = Ack(sender_id=2, seq=1, t_send_s=t, acked_kind=MessageKind.STAND_ON_DATA,
              acked_seq=0)
    there = LocalState(t, np.array([0.0, 0.0, 2.0]), np.zeros(3), np.zeros(3),
                               np.array([1.0, 0, 0, 0]))
    out = g["stand_on"].step(t, there, [Received(ack, t, 2), Received(request, t, 2)])
    assert any(m.kind is MessageKind.STAND_ON_DATA for m in out.outbox)


def test_wrong_sysids_for_the_units_are_refused_with_the_reason():
    from onboard.config.scenarios import load_scenario

    scen = load_scenario("relay")
    parts = Parts(scenario=scen, scenario_name="relay", vehicle=None,
                          duration_s=60.0, role_spec=scen.giveway)
    cfg = cfgmod.parse_agent_config({**BASE, "sysid": 7}, REPO / "configs" / "x.toml")
    with pytest.raises(ValueError, match="needs sysid 2"):
        unit_guidance(cfg, parts)


def test_a_late_fix_is_moved_to_its_receive_time_along_its_velocity():
    """Fixes delivered 65 ms late (a loaded host: the vehicle process and the loop run late)
    are fused where the vehicle is when they arrive, not where it was when measured: at
    3 m/s the estimate stays within 2 cm of the truth instead of falling 0.2 m behind."""
    from onboard.autopilot.translate import LocalPosition
    from onboard.config.vehicles import load_vehicle

    tracker = FlightTracker(load_vehicle("px4_sih_quad"), 0.01)
    offset_s, speed = 100.0, 3.0  # runtime clock = autopilot boot clock + 100 s
    t_recv = 0.0
    for k in range(90):  # 3 s of 30-Hz fixes; the first ones arrive at once
        tb = k / 30.0
        delay = 0.002 if k < 5 else 0.065
        t_recv = tb + offset_s + delay
        fix = LocalPosition(t_recv, tb, np.array([speed * tb, 0.0, 2.0]),
                            np.array([speed, 0.0, 0.0]))
        tracker.observe(fix, None)
        if k >= 5:
            assert tracker.fix_age_s(fix) == pytest.approx(0.063, abs=1e-3)  # drift allowance
    est = tracker.estimate(t_recv)
    truth = speed * (t_recv - offset_s)
    assert abs(est.p_enu_m[0] - truth) < 0.02
    # An autopilot clock that jumps (a reboot) restarts the estimate instead of ageing
    # every later fix by the jump.
    jumped = LocalPosition(t_recv + 0.03, 0.0, np.array([truth, 0.0, 2.0]), np.zeros(3))
    assert tracker.fix_age_s(jumped) == 0.0
