"""The simulated side of fault injection (issue 12): the ``tracking_disturbance`` push as a
wind force, shared by the lockstep and the bench vehicle. The specs, their parser and the
fault model are in ``onboard.config.faults`` (docs/faults.md).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from onboard.config.faults import Fault


class PushWind:
    """A wind model with the ``tracking_disturbance`` pushes of one agent added.

    A push of ``a`` [m/s^2] on a vehicle of mass ``m`` with the linear drag ``k``
    [N/(m/s)] of ``sim_bridge.physics.wind`` is an air velocity of ``a m / k`` along
    ``direction``: the vehicle feels the force ``m a`` (plus the drag of its own speed,
    which the wind model always has). ``base`` is the scenario's wind (None: calm);
    ``t_offset_s`` turns the physics' time into mission time (the bench vehicle's clock
    starts at its boot).
    """

    def __init__(self, base: Any, pushes: Sequence[Fault], direction: np.ndarray,
                 mass_kg: float, drag_n_per_mps: float, t_offset_s: float = 0.0) -> None:
        d = np.asarray(direction, dtype=float)
        n = float(np.linalg.norm(d))
        if not n > 0.0:
            raise ValueError("PushWind needs a nonzero push direction")
        self._base = base
        self._pushes = [p for p in pushes if p.kind == "tracking_disturbance"]
        self._dir = d / n
        self.drag_n_per_mps = float(drag_n_per_mps if base is None else base.drag_n_per_mps)
        self._scale = float(mass_kg) / self.drag_n_per_mps
        self._t_offset = float(t_offset_s)  # mission time - the physics' time

    def air_velocity_mps(self, t: float, p: Any) -> np.ndarray:
        w = np.zeros(3) if self._base is None else np.asarray(
            self._base.air_velocity_mps(t, p), dtype=float)
        tm = t + self._t_offset
        a = sum(float(f.amount) for f in self._pushes if f.t0_s <= tm < f.t0_s + f.duration_s)
        return w + (self._scale * a) * self._dir if a else w


def push_direction(own_start_m: Any, peer_start_m: Any) -> np.ndarray:
    """Horizontal unit vector from the agent's start point towards the peer's."""
    d = np.asarray(peer_start_m, dtype=float)[:3] - np.asarray(own_start_m, dtype=float)[:3]
    d[2] = 0.0
    n = float(np.linalg.norm(d))
    return d / n if n > 0.0 else np.array([1.0, 0.0, 0.0])


