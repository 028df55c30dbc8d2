"""Area of a ground robot's planar inclusions: the heading set against the speed +
acceleration set (onboard.units.planar_sets), for the TurtleBot3 Burger's limits.

    .venv/bin/python benchmarks/planar_sets.py

Prints, per elapsed time tau, both areas [m^2] (grid count, 1201^2 points over the reach
disc) and their ratio, for a robot seen at 0.15 m/s with 5 mm / 5 mm/s errors and the
relay_robots give-way's planning limits of the stand-on (v 0.15 m/s, a 0.3 m/s^2,
omega 2 rad/s) and of a gentler stand-on (omega 1 rad/s).
"""

from __future__ import annotations

import numpy as np

from onboard.units.planar_sets import PlanarSample, heading_set, speed_accel_set


def area_m2(ps, n: int = 1201) -> float:
    r = ps.reach_m + ps.grow_m
    g = np.linspace(-r, r, n)
    x, y = np.meshgrid(g + ps.cx_m, g + ps.cy_m)
    return float(ps.contains(x, y).mean()) * (2 * r) ** 2


def main() -> None:
    s = PlanarSample(0.0, 0.0, 0.15, 0.0, 0.005, 0.005)
    print("omega_max  tau_s  speed_accel_m2  heading_m2  ratio")
    for w in (2.0, 1.0):
        for tau in (0.25, 0.5, 1.0, 1.5):
            a = area_m2(speed_accel_set(s, 0.15, 0.3, tau))
            h = area_m2(heading_set(s, 0.15, 0.3, w, tau))
            print(f"{w:9.1f}  {tau:5.2f}  {a:14.5f}  {h:10.5f}  {h / a:5.3f}")


if __name__ == "__main__":
    main()
