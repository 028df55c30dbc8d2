"""MAVSDK (a real client nobody here wrote) flies a ``giveway sim-bridge`` process.

MAVSDK-Python 4.1.0, the native binding (``libcmavsdk.so`` in the wheel, no
``mavsdk_server``), with its asyncio API ``mavsdk.asyncio``. Chosen over ``mavsdk<4`` +
gRPC server because it is what ``pip install mavsdk`` gives and needs no extra binary.
"""

from __future__ import annotations

import asyncio
import contextlib

import pytest
from _ports import free_port
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.offboard import OffboardAsync
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
from mavsdk.plugins.action import ActionError
from mavsdk.plugins.offboard import Attitude
from mavsdk.plugins.telemetry import FlightMode

from onboard.config.keys import write_psk
from sim_bridge.vehicle_launcher import start_vehicle

pytestmark = pytest.mark.bench

DEADLINE_S = 30.0  # per step; generous for a shared 2-core machine
CLIMB_THRUST = 0.65  # crazyflie hovers near 0.51 of its maximum thrust
CLIMB_TO_M = 1.0
TAKEOFF_ALT_M = 1.2
# Takeoff is "done" within 0.15 m of the target (px4_modes acceptance); the hold then
# settles on the target itself, so the first position after the switch is within 0.2 m.
TAKEOFF_TOL_M = 0.2


async def _first(agen, pred=lambda _x: True):
    async for item in agen:
        if pred(item):
            return item
    return None


async def _connect(m: Mavsdk, port: int, personality: str = "px4"):
    # PX4 SITL sends to a UDP port the client listens on; ArduPilot SITL listens on TCP.
    scheme = "tcpout" if personality == "ardupilot" else "udpin"
    await m.add_any_connection(f"{scheme}://127.0.0.1:{port}")
    system = await m.first_autopilot(timeout_s=DEADLINE_S)
    assert system is not None, "MAVSDK did not discover the autopilot"
    return system


def _config() -> Configuration:
    return Configuration.create_with_component_type(ComponentType.GROUND_STATION)


@contextlib.contextmanager
def _vehicle(personality: str, port: int):
    """Vehicle 1 (crazyflie) with ``personality``, reachable on ``port`` as its SITL would be."""
    if personality == "ardupilot":
        with start_vehicle(1, url=f"tcpin:127.0.0.1:{port}", vehicle="crazyflie",
                           extra_args=("--personality", "ardupilot")) as v:
            yield v
    else:
        with start_vehicle(1, port, vehicle="crazyflie") as v:
            yield v


async def _offboard_flight(port: int, personality: str = "px4") -> dict:
    seen: dict = {}
    async with Mavsdk(_config()) as m:
        system = await _connect(m, port, personality)
        seen["sysid"] = await system.get_system_id()
        tel, act, off = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
        wait = asyncio.wait_for
        seen["health"] = await wait(
            _first(tel.subscribe_health(), lambda h: h.is_armable and h.is_global_position_ok),
            DEADLINE_S)
        seen["position"] = await wait(_first(tel.subscribe_position()), DEADLINE_S)
        if personality == "ardupilot":
            # ArduCopter boots in STABILIZE, which needs RC to arm; MAVSDK's offboard.start()
            # is its GUIDED, where a companion arms (docs/deploy.md, ArduPilot section).
            await off.set_attitude(Attitude(0.0, 0.0, 0.0, 0.0))
            await off.start()
        await act.arm()
        seen["armed"] = await wait(_first(tel.subscribe_armed(), bool), DEADLINE_S)
        await off.set_attitude(Attitude(0.0, 0.0, 0.0, 0.0))
        await off.start()
        seen["mode"] = await wait(
            _first(tel.subscribe_flight_mode(), lambda f: f == FlightMode.OFFBOARD), DEADLINE_S)
        await off.set_attitude(Attitude(0.0, 0.0, 0.0, CLIMB_THRUST))
        seen["climbed"] = await wait(
            _first(tel.subscribe_position(), lambda p: p.relative_altitude_m > CLIMB_TO_M),
            DEADLINE_S)
        await off.set_attitude(Attitude(0.0, 0.0, 0.0, 0.5))
        await off.stop()
        seen["after_stop"] = await wait(
            _first(tel.subscribe_flight_mode(), lambda f: f != FlightMode.OFFBOARD), DEADLINE_S)
        await act.land()
        seen["landed"] = await wait(_first(tel.subscribe_in_air(), lambda a: not a), DEADLINE_S)
        await act.disarm()
        seen["disarmed"] = await wait(_first(tel.subscribe_armed(), lambda a: not a), DEADLINE_S)
    return seen


@pytest.mark.parametrize("personality", ["px4", "ardupilot"])
def test_mavsdk_connects_arms_flies_offboard_attitude_and_disarms(personality):
    """On ArduCopter MAVSDK's OFFBOARD is GUIDED and CLIMB_THRUST a climb-rate demand
    (0.75 m/s without GUID_OPTIONS = 8): the same script climbs on both."""
    port = free_port()
    with _vehicle(personality, port) as v:
        seen = asyncio.run(_offboard_flight(port, personality))
        code, summary = v.stop()
    assert seen["sysid"] == 1
    h = seen["health"]
    assert h.is_local_position_ok and h.is_home_position_ok and h.is_gyrometer_calibration_ok
    assert seen["position"].latitude_deg == pytest.approx(47.397742, abs=1e-7)
    assert seen["position"].relative_altitude_m == pytest.approx(0.0, abs=0.01)
    assert seen["armed"] and seen["mode"] == FlightMode.OFFBOARD
    assert seen["climbed"].relative_altitude_m > CLIMB_TO_M
    assert seen["after_stop"] == FlightMode.HOLD  # MAVSDK's offboard.stop() asks for Hold
    assert seen["landed"] is False and seen["disarmed"] is False
    assert code == 0 and "handler_errors=0" in summary, summary


async def _arm_unsigned(port: int) -> tuple[bool, str]:
    async with Mavsdk(_config()) as m:
        system = await _connect(m, port)
        tel, act = TelemetryAsync(system), ActionAsync(system)
        await asyncio.wait_for(_first(tel.subscribe_position()), DEADLINE_S)  # telemetry flows
        try:
            await act.arm()
        except ActionError as exc:
            return False, str(exc)
        return True, ""


# PX4 only: the shell checks signatures with PX4's list of messages accepted unsigned for
# both personalities; ArduPilot's own rules are not modelled, so this stays a PX4 test.
def test_mavsdk_commands_go_unanswered_when_signing_is_required(tmp_path):
    key_path = tmp_path / "mavlink.key"
    write_psk(key_path, bytes(range(32)))
    port = free_port()
    args = ("--signing-key", str(key_path), "--require-signing")
    with start_vehicle(1, port, extra_args=args, vehicle="crazyflie") as v:
        armed, error = asyncio.run(_arm_unsigned(port))
        _, summary = v.stop()
    assert not armed and "TIMEOUT" in error
    assert "unsigned_rejected=0" not in summary, summary


# Mode MAVSDK reports once take-off is done: PX4 switches to Hold; ArduCopter stays in
# GUIDED, which MAVSDK calls Offboard.
_AFTER_TAKEOFF = {"px4": FlightMode.HOLD, "ardupilot": FlightMode.OFFBOARD}


async def _takeoff_and_land(port: int, personality: str = "px4") -> dict:
    seen: dict = {}
    async with Mavsdk(_config()) as m:
        system = await _connect(m, port, personality)
        tel, act = TelemetryAsync(system), ActionAsync(system)
        wait = asyncio.wait_for
        await wait(_first(tel.subscribe_health(), lambda h: h.is_armable), DEADLINE_S)
        # PX4: PARAM_SET MIS_TAKEOFF_ALT; ArduPilot: MAVSDK keeps it for NAV_TAKEOFF's param7.
        await act.set_takeoff_altitude(TAKEOFF_ALT_M)
        seen["takeoff_alt"] = await act.get_takeoff_altitude()
        if personality == "ardupilot":
            # STABILIZE needs RC to arm and MAVSDK's hold() is BRAKE, which ArduCopter does
            # not arm in: its only way into GUIDED before take-off is offboard.start().
            off = OffboardAsync(system)
            await off.set_attitude(Attitude(0.0, 0.0, 0.0, 0.5))
            await off.start()
            await act.arm()
            await off.stop()  # the setpoint stream would otherwise override the take-off
            # MAVSDK decides from the last mode it saw whether take-off must select GUIDED.
            await wait(_first(tel.subscribe_flight_mode(), lambda f: f == FlightMode.HOLD),
                       DEADLINE_S)
        else:
            await act.arm()
        await act.takeoff()
        after = _AFTER_TAKEOFF[personality]
        seen["hold"] = await wait(_first(tel.subscribe_flight_mode(), lambda f: f == after),
                                  DEADLINE_S)
        if personality == "ardupilot":  # GUIDED was entered before the climb: wait for it
            await wait(_first(tel.subscribe_position(),
                              lambda p: p.relative_altitude_m > TAKEOFF_ALT_M - 0.1),
                       DEADLINE_S)
        seen["alt"] = (await wait(_first(tel.subscribe_position()), DEADLINE_S)
                       ).relative_altitude_m
        await act.land()
        seen["disarmed"] = await wait(_first(tel.subscribe_armed(), lambda a: not a),
                                      DEADLINE_S)
    return seen


@pytest.mark.parametrize("personality", ["px4", "ardupilot"])
def test_mavsdk_takeoff_to_its_parameter_altitude_then_land_and_auto_disarm(personality):
    port = free_port()
    with _vehicle(personality, port):
        seen = asyncio.run(_takeoff_and_land(port, personality))
    assert seen["takeoff_alt"] == pytest.approx(TAKEOFF_ALT_M, abs=1e-6)
    assert seen["hold"] == _AFTER_TAKEOFF[personality]
    assert seen["alt"] == pytest.approx(TAKEOFF_ALT_M, abs=TAKEOFF_TOL_M)
    assert seen["disarmed"] is False  # COM_DISARM_LAND after touchdown
