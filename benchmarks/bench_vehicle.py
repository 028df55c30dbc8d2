"""Benchmarks of the sim_bridge MAVLink vehicle (a script: ``python benchmarks/bench_vehicle.py``).

1. Setpoint-to-telemetry round trip on loopback: a client sends SET_ATTITUDE_TARGET with a
   distinct thrust and times the first ATTITUDE_TARGET that reports it. ATTITUDE_TARGET is
   raised to 250 Hz with SET_MESSAGE_INTERVAL so the figure is the vehicle's latency
   (receive -> next control period -> telemetry), not PX4's 10 Hz stream period.
   PING round trip alongside, as the floor (socket + loop, no control period).
2. CPU share of the vehicle process at real time, hovering in OFFBOARD under a 100 Hz
   attitude setpoint stream (utime + stime from /proc over wall time), and the same idle
   on the ground.
3. In-process cost of one control period (commander tick, position controller, 4 physics
   steps, telemetry) of ``Px4Vehicle`` in HOLD in the air.

Options: ``--samples N`` (round trips, default 500), ``--cpu-seconds S`` (default 10).
"""

from __future__ import annotations

import argparse
import os
import socket
import statistics
import time

from pymavlink.dialects.v20 import common as mavlink2

from onboard.config.vehicles import load_vehicle
from sim_bridge.px4.vehicle import Px4Vehicle
from sim_bridge.vehicle_launcher import start_vehicle

_M = mavlink2
_TICK_S = os.sysconf("SC_CLK_TCK")


class RawClient:
    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(2.0)
        self.port = self.sock.getsockname()[1]
        self.mav = _M.MAVLink(None, srcSystem=200, srcComponent=191)
        self.parser = _M.MAVLink(None)
        self.vehicle_addr = None

    def send(self, msg) -> None:
        self.sock.sendto(msg.pack(self.mav), self.vehicle_addr)
        self.mav.seq = (self.mav.seq + 1) % 256

    def recv(self):
        data, addr = self.sock.recvfrom(65535)
        if self.vehicle_addr is None:
            self.vehicle_addr = addr
        return self.parser.parse_buffer(data) or []

    def wait(self, pred, timeout_s: float = 5.0):
        end = time.perf_counter() + timeout_s
        while time.perf_counter() < end:
            try:
                for m in self.recv():
                    if pred(m):
                        return m, time.perf_counter()
            except TimeoutError:
                pass
        raise TimeoutError("no matching reply")


def _pct(xs: list[float], q: float) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, int(q * len(s)))]


def _cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / _TICK_S  # utime + stime


def bench_round_trip(samples: int) -> dict[str, float]:
    c = RawClient()
    with start_vehicle(1, c.port):
        c.wait(lambda m: m.get_type() == "HEARTBEAT")
        c.send(_M.MAVLink_command_long_message(1, 1, _M.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                               _M.MAVLINK_MSG_ID_ATTITUDE_TARGET, 4000, 0, 0,
                                               0, 0, 0))
        c.wait(lambda m: m.get_type() == "COMMAND_ACK")
        # Setpoints act only armed in OFFBOARD; thrust below hover keeps it on the ground, and
        # COM_DISARM_PRFLT = -1 stops the auto-disarm while it sits there.
        c.send(_M.MAVLink_param_set_message(1, 1, b"COM_DISARM_PRFLT", -1.0, 9))
        c.send(_M.MAVLink_set_attitude_target_message(0, 1, 1, 7, [1, 0, 0, 0], 0, 0, 0, 0.0))
        for cmd, p1, p2 in ((_M.MAV_CMD_DO_SET_MODE, 1, 6), (_M.MAV_CMD_COMPONENT_ARM_DISARM, 1,
                                                            0)):
            c.send(_M.MAVLink_command_long_message(1, 1, cmd, 0, p1, p2, 0, 0, 0, 0, 0))
            ack, _ = c.wait(lambda m, cmd=cmd: m.get_type() == "COMMAND_ACK" and m.command == cmd)
            assert ack.result == 0, ack
        sp_ms, ping_ms = [], []
        for i in range(samples):
            thrust = 0.1 + 0.3 * ((i % 97) / 97.0)
            t0 = time.perf_counter()
            c.send(_M.MAVLink_set_attitude_target_message(0, 1, 1, 7, [1, 0, 0, 0], 0, 0, 0,
                                                          thrust))
            _, t1 = c.wait(lambda m, th=thrust: m.get_type() == "ATTITUDE_TARGET"
                           and abs(m.thrust - th) < 1e-6)
            sp_ms.append((t1 - t0) * 1e3)
            t0 = time.perf_counter()
            c.send(_M.MAVLink_ping_message(i, i & 0xFF, 0, 0))
            _, t1 = c.wait(lambda m, i=i: m.get_type() == "PING" and m.time_usec == i)
            ping_ms.append((t1 - t0) * 1e3)
    c.sock.close()
    return {"setpoint_p50_ms": statistics.median(sp_ms), "setpoint_p99_ms": _pct(sp_ms, 0.99),
            "ping_p50_ms": statistics.median(ping_ms), "ping_p99_ms": _pct(ping_ms, 0.99)}


def bench_cpu(seconds: float) -> dict[str, float]:
    c = RawClient()
    out = {}
    with start_vehicle(1, c.port) as v:
        c.wait(lambda m: m.get_type() == "HEARTBEAT")
        pid = v.proc.pid
        cpu0, wall0 = _cpu_s(pid), time.perf_counter()
        time.sleep(seconds)
        out["idle_cpu_pct"] = 100 * (_cpu_s(pid) - cpu0) / (time.perf_counter() - wall0)

        def sp(thrust: float) -> None:
            c.send(_M.MAVLink_set_attitude_target_message(0, 1, 1, 7, [1, 0, 0, 0], 0, 0, 0,
                                                          thrust))

        sp(0.0)
        c.send(_M.MAVLink_command_long_message(1, 1, _M.MAV_CMD_DO_SET_MODE, 0, 1, 6, 0, 0, 0,
                                               0, 0))
        c.send(_M.MAVLink_command_long_message(1, 1, _M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0,
                                               0, 0, 0, 0, 0))
        hover = load_vehicle("crazyflie").hover_thrust_norm
        t_end = time.perf_counter() + 1.0
        while time.perf_counter() < t_end:  # climb a little, then hover
            sp(hover + 0.05)
            time.sleep(0.01)
        cpu0, wall0 = _cpu_s(pid), time.perf_counter()
        next_t = wall0
        while time.perf_counter() < wall0 + seconds:
            sp(hover)
            next_t += 0.01
            while True:  # drain telemetry so the socket never backs up
                try:
                    c.sock.settimeout(max(1e-4, next_t - time.perf_counter()))
                    c.sock.recvfrom(65535)
                except TimeoutError:
                    break
        out["offboard_100hz_cpu_pct"] = 100 * (_cpu_s(pid) - cpu0) / (time.perf_counter() -
                                                                       wall0)
    c.sock.close()
    return out


def bench_control_period(n: int = 2000) -> dict[str, float]:
    v = Px4Vehicle(1, load_vehicle("crazyflie"))
    arm = _M.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
    takeoff = _M.MAVLink_command_long_message(1, 1, 22, 0, *[float("nan")] * 7)
    for m in (arm, takeoff):
        m._header = _M.MAVLink_header(m.id, srcSystem=200, srcComponent=191)
        v.receive(m, 0.0)
    v.advance(6.0)  # airborne, holding
    t0 = time.perf_counter()
    for _ in range(n):
        v.control_step()
    per = (time.perf_counter() - t0) / n
    return {"control_period_us": per * 1e6, "real_time_factor": v.dt_ctrl_s / per}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=500)
    ap.add_argument("--cpu-seconds", type=float, default=10.0)
    args = ap.parse_args()
    rows = {}
    rows.update(bench_control_period())
    rows.update(bench_round_trip(args.samples))
    rows.update(bench_cpu(args.cpu_seconds))
    print(f"load average before/after: {os.getloadavg()[0]:.2f}")
    for k, val in rows.items():
        print(f"{k:28s} {val:10.3f}")


if __name__ == "__main__":
    main()
