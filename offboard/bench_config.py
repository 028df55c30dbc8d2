"""What the bench (``offboard/bench.py``) gives each process of a scenario, field by field.

Every field of :class:`onboard.config.scenarios.Scenario` is accounted for in
:data:`SCENARIO_FIELDS`: where the bench applies it (the radio emulator's config, the
``giveway sim-bridge`` flags, the onboard processes, which load the scenario themselves),
or why it does not affect a bench flight.  A scenario value the bench cannot fly is
refused by :func:`check_flyable` with a :class:`BenchRefused` naming the field; nothing is
dropped silently.  A field added to ``Scenario`` without an entry here makes
``tests/test_bench.py`` fail.

Emulator and vehicles report what they use (``RUN/bench/emulator_applied.json``, the
``sim-bridge applied`` line of each vehicle log), and the tests compare that with the
scenario (docs/bench.md).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

# The sim_bridge quadrotor integrates at 1 kHz (``Quadrotor(dt_s=1e-3)``) under a 250 Hz
# PX4 control loop; the bench has no flag to change either.
VEHICLE_PHYSICS_HZ = 1000

#: Scenario field -> where the bench applies it (or why it does not fly).
SCENARIO_FIELDS: dict[str, str] = {
    "name": "metadata: the run folder's name and summary.json",
    "description": "metadata only",
    "raw": "the source table; its values reach the processes through the fields below",
    "campaign": "Monte Carlo ranges: `giveway campaign` samples them, a bench flies one "
                "scenario as written",
    "kind": "relay only; a formation is refused (check_flyable)",
    "seed": "emulator seed; vehicles' --seed (turbulence, telemetry noise)",
    "duration_s": "the mission length (or --duration), in both agent configs",
    "physics_hz": f"the vehicles integrate at {VEHICLE_PHYSICS_HZ} Hz; any other value is "
                  "refused (check_flyable)",
    "control_hz": "the lockstep's control rate; on the bench the onboard loop runs at "
                  "--loop-rate as on a companion computer (docs/bench.md)",
    "separation": "onboard processes (they load the scenario)",
    "formation": "onboard processes (a formation is refused by kind)",
    "standon": "onboard stand-on (limits, waypoints, changes); vehicle file -> --vehicle; "
               "first waypoint -> --spawn-enu and origin_enu_m",
    "giveway": "onboard give-way; vehicle file and spawn as for the stand-on",
    "channel": "emulator: channel, channel_overrides, loss_override, extra_delay_s, outages",
    "wind": "vehicles: --wind-mps, --gust-std-mps (a ground robot feels no wind: refused "
            "unless calm, check_flyable)",
    "sensors": "vehicles: --pos-noise-m, --vel-noise-mps (white noise on the telemetry)",
    "tracking_error_m": "onboard processes (they load the scenario)",
    "preflight": "onboard processes: the give-way's start confirmation and clock gate "
                 "before arming (they load the scenario)",
    "airspace": "onboard processes: every plan keeps its clearance from the obstacles and "
                "inside the flight volume (they load the scenario); vehicles: the flight "
                "volume is each vehicle's geofence (--geofence-box), leaving it triggers "
                "GF_ACTION (HOLD); the analysis counts positions outside the volume and in "
                "obstacles (docs/scenarios.md)",
    "messages": "onboard processes: the give-way's message flow and the stand-on serving "
                "its schedule (they load the scenario)",
}


class BenchRefused(ValueError):
    """A scenario value the bench cannot fly; the message names the field."""


def check_flyable(scenario: Any) -> None:
    """Raise :class:`BenchRefused` for a scenario field the bench cannot honour."""
    if scenario.kind != "relay":
        raise BenchRefused(f"kind = {scenario.kind!r}: the bench flies waypoint (relay) "
                           f"scenarios only; fly formations with `giveway sim`")
    # The emulator would refuse these at its start, after the vehicles: refuse them here.
    from onboard.config.channels import load_channel
    from onboard.units.channel_params import ChannelParamsError

    try:
        params = load_channel(scenario.channel.file)
    except (ChannelParamsError, OSError) as exc:
        raise BenchRefused(f"channel.file = {scenario.channel.file!r}: {exc}") from None
    for name, value in scenario.channel.overrides.items():
        try:
            params.replace(**{name: value})
        except (ChannelParamsError, TypeError, ValueError) as exc:
            raise BenchRefused(f"channel.overrides.{name}: {exc}") from None
    from onboard.config.vehicles import is_planar

    robots = [w for w in ("standon", "giveway") if is_planar(getattr(scenario, w).vehicle)]
    wind = scenario.wind
    if robots and (any(float(x) != 0.0 for x in wind.mean_mps) or wind.gust_std_mps > 0.0):
        raise BenchRefused(f"wind: the {robots[0]} is a ground robot, and the bench's rovers "
                           f"feel no wind; fly it calm or with `giveway sim`")
    if int(scenario.physics_hz) != VEHICLE_PHYSICS_HZ:
        raise BenchRefused(f"physics_hz = {scenario.physics_hz}: the sim-bridge vehicles "
                           f"integrate at {VEHICLE_PHYSICS_HZ} Hz only; fly it with "
                           f"`giveway sim`")


def emulator_toml(scenario: Any, *, host: str, truth_port: int, out_dir: Path,
                  epoch_unix_s: float, agents: list[tuple[str, int, int, int]],
                  blackouts: Any = ()) -> str:
    """The radio emulator's config (docs/messages.md) for ``scenario``'s ``[channel]``.

    ``agents``: ``(name, sysid, listen_port, forward_port)`` for each agent;
    ``blackouts``: ``(t0_s, t1_s)`` windows of ``radio_blackout`` faults, full-loss outages
    (with two agents, one agent's dead radio silences the link both ways).
    """
    ch = scenario.channel
    emulator: dict[str, Any] = {
        "host": host, "truth_port": truth_port, "seed": int(scenario.seed),
        "channel": ch.file, "out_dir": str(out_dir),
        "extra_delay_s": float(ch.extra_delay_s),
        "run_epoch_unix_s": float(epoch_unix_s),  # the trace's t on the agents' time base
    }
    lines = [f"{k} = {json.dumps(v)}" for k, v in emulator.items()]
    if ch.loss > 0.0:
        # The scenario studies force a loss rate; the emulator applies it like the lockstep.
        lines.append(f"loss_override = {{ p_loss = {float(ch.loss)!r}, "
                     f"mean_burst_len = {float(ch.burst_len_mean)!r} }}")
    if ch.overrides:
        pairs = ", ".join(f"{k} = {float(v)!r}" for k, v in sorted(ch.overrides.items()))
        lines.append(f"channel_overrides = {{ {pairs} }}")
    windows = [(o.t0_s, o.t1_s, o.loss) for o in ch.outages]
    windows += [(t0, t1, 1.0) for t0, t1 in blackouts]
    for t0, t1, loss in windows:
        lines += ["", "[[outages]]", f"t0_s = {float(t0)!r}", f"t1_s = {float(t1)!r}",
                  f"loss = {float(loss)!r}"]
    for name, sysid, listen, forward in agents:
        lines += ["", "[[agents]]", f'name = "{name}"', f"sysid = {sysid}",
                  f"listen_port = {listen}", f'forward_to = "{host}:{forward}"']
    return "\n".join(lines) + "\n"


#: How far below the ground [m] the bench's fence box reaches (PX4's fence has no floor).
FENCE_BELOW_GROUND_M = 10.0


def vehicle_argv(scenario: Any, vehicle: str, sysid: int, mavlink_port: int,
                 spawn_enu_m: tuple[float, float], truth_port: int) -> list[str]:
    """``giveway sim-bridge`` arguments of one bench vehicle: its link, spawn point and truth
    port, and the scenario's wind, gusts, telemetry noise and seed (the same for both
    vehicles: they fly in one wind field), and the flight volume as its geofence."""
    mean = ",".join(repr(float(x)) for x in scenario.wind.mean_mps)
    space = scenario.airspace
    # PX4's fences have no floor (an inclusion polygon up to a height): the vehicle takes off
    # from the ground below a volume that starts higher, and an estimate a few cm below the
    # ground (vision fusion on the pad, --position-source mocap) must not breach it.
    lo = (*space.volume_min_m[:2], min(space.volume_min_m[2], 0.0) - FENCE_BELOW_GROUND_M)
    fence = ",".join(repr(float(x)) for x in (*lo, *space.volume_max_m))
    return ["sim-bridge", "--sysid", str(sysid), "--vehicle", vehicle,
            "--mavlink", f"udpout:127.0.0.1:{mavlink_port}",
            # Comma lists go as --flag=VALUE: a first value below zero ("-100.0,...") would
            # read as an option to argparse and the vehicle would not start.
            f"--spawn-enu={spawn_enu_m[0]},{spawn_enu_m[1]}",
            "--truth-to", f"127.0.0.1:{truth_port}",
            f"--wind-mps={mean}", "--gust-std-mps", repr(float(scenario.wind.gust_std_mps)),
            "--pos-noise-m", repr(float(scenario.sensors.position_std_m)),
            "--vel-noise-mps", repr(float(scenario.sensors.velocity_std_mps)),
            "--seed", str(int(scenario.seed)), f"--geofence-box={fence}"]
