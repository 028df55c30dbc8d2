"""What the escape search tries, and why no contingency verifies (issue 19 diagnosis).

``python benchmarks/diag_escape_search.py start corridor``: from the scenario's start state,
every escape the search offers at a few switch times and the time ``check_plan`` finds it
within ``s_min + e_G`` of ``P_S`` (``None``: verified).

``python benchmarks/diag_escape_search.py run corridor kinematic 24``: a lockstep run of the
first 24 s with every ``schedule_next`` logged (time, plan position, ``t_k``, verified,
escape room, wall time, escapes planned and flyable) to ``/tmp/diag_escape_NAME.json``, and
the count of unverified schedules and the CPU time.

A diagnostic shell around the pure units: it wraps ``schedule_next`` and
``PlanningT._escape`` to record their calls, it changes nothing they compute.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time

import numpy as np

from onboard.config.channels import load_channel
from onboard.config.scenarios import load_scenario
from onboard.units.build import build_units
from onboard.units.events import check_plan
from onboard.units.prediction import predict


def start(name: str) -> None:
    scen = load_scenario(name)
    cfg = build_units(scen, "event", load_channel(scen.channel.file), (0.2, 0.2))["give_way"].cfg
    s = cfg.initial_sample
    for t_sw in (0.0, 0.85):
        centre = predict(s, cfg.standon_limits, t_sw).ellipsoids[0].center
        for i, esc in enumerate(cfg.planner.escapes(t_sw, cfg.desired, centre, s.velocity_mps)):
            cross = check_plan(s, cfg.standon_limits, esc, t_sw,
                               t_sw + cfg.events.verify_horizon_s, cfg.events)
            moved = np.round(esc.eval(esc.t1) - esc.eval(t_sw), 1).tolist()
            print(f"t_sw={t_sw} escape {i} moves {moved} m, crosses at {cross}")


def run_logged(name: str, model: str, duration_s: float) -> None:
    import onboard.units.giveway as gw
    import onboard.units.planning_unit as pu
    from sim_bridge.lockstep import run

    log, escapes = [], []
    plan_escape, schedule_next = pu.PlanningT._escape, gw.schedule_next

    def _escape(self, t0, traj, *args, **kw):
        res = plan_escape(self, t0, traj, *args, **kw)
        escapes.append(res is not None)
        return res

    def _schedule(sample, lim, traj, t, *args, **kw):
        escapes.clear()
        w0 = time.perf_counter()
        sch = schedule_next(sample, lim, traj, t, *args, **kw)
        log.append({"t": t, "p": np.asarray(traj.eval(t)).round(2).tolist(),
                    "t_k": sch.t_event_s, "verified": sch.verified, "room": sch.escape_room,
                    "wall_s": time.perf_counter() - w0, "planned": len(escapes),
                    "flyable": sum(escapes)})
        return sch

    pu.PlanningT._escape, gw.schedule_next = _escape, _schedule
    scen = dataclasses.replace(load_scenario(name), duration_s=duration_s)
    cpu0 = time.process_time()
    summary = run(scen, vehicle_model=model)
    cpu = time.process_time() - cpu0
    with open(f"/tmp/diag_escape_{name}.json", "w") as f:
        json.dump(log, f)
    print(f"cpu {cpu:.1f} s; schedules {len(log)}, unverified "
          f"{sum(not r['verified'] for r in log)}; first unverified at "
          f"{next((r['t'] for r in log if not r['verified']), None)}; events {summary['events']}")


if __name__ == "__main__":
    if sys.argv[1] == "start":
        start(sys.argv[2])
    else:
        run_logged(sys.argv[2], sys.argv[3], float(sys.argv[4]))
