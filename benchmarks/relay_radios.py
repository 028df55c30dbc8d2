"""The relay flown over each radio profile (issue 15): S_S delivered, fragments, separation.

    .venv/bin/python benchmarks/relay_radios.py [--scenario relay] [--seed 1]
        [--vehicle kinematic] [--channels default,sik433,...] [--mtu-override 1472]

Prints one Markdown row per channel file (docs/channel.md section 9 quotes it). With
``--mtu-override`` every channel also runs with that MTU, to separate what the fragments
cost from what the radio's delay costs.
"""

from __future__ import annotations

import argparse
import dataclasses

from sim_bridge.lockstep import load_scenario, run


def row(scen, seed: int, vehicle: str, channel: str, overrides: dict) -> str:
    ch = dataclasses.replace(scen.channel, file=channel,
                             overrides={**dict(scen.channel.overrides), **overrides})
    s = run(dataclasses.replace(scen, channel=ch), seed=seed, vehicle_model=vehicle)
    tx, rx = s["messages"]["tx"], s["messages"]["rx"]
    frags = s.get("fragments_sent", {}).get("stand_on", 0)
    label = channel + (f" (MTU {overrides['mtu_bytes']})" if "mtu_bytes" in overrides else "")
    return (f"| {label} | {tx.get('stand_on_data', 0)} | {rx.get('stand_on_data', 0)} | "
            f"{frags} | {s['messages_total']} | {s['min_separation_m']:.2f} | "
            f"{s['max_separation_m']:.2f} | {s['violations_min']} | {s['violations_max']} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="relay")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--vehicle", default="kinematic", choices=("kinematic", "quadrotor"))
    ap.add_argument("--channels", default="default,sik433")
    ap.add_argument("--mtu-override", type=int, default=None)
    a = ap.parse_args()
    scen = load_scenario(a.scenario)
    print(f"{a.scenario}, seed {a.seed}, {a.vehicle}")
    print("| channel | S_S sent | S_S received | fragments | datagrams | s least [m] | "
          "s most [m] | steps < s_min | steps > s_max |")
    print("|---|---|---|---|---|---|---|---|---|")
    for ch in a.channels.split(","):
        print(row(scen, a.seed, a.vehicle, ch, {}), flush=True)
        if a.mtu_override is not None:
            print(row(scen, a.seed, a.vehicle, ch, {"mtu_bytes": a.mtu_override}), flush=True)


if __name__ == "__main__":
    main()
