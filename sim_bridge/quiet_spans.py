"""Quiet spans of the lockstep: control steps in which only the vehicles move, flown at once.

Between events nothing but the two vehicles changes: no datagram is in flight or due, and
either control unit, stepped, would return its state with a new step time only (its
``quiet_until``: ``onboard.units.giveway.quiet_until``, ``onboard.units.standon.quiet_until``).
Such steps cost the lockstep ~150 us each in Python (sense, unit step, radio, act, for two
agents), for what is two compiled calls per vehicle. :class:`QuietSpans` finds the longest
run of them from a step (``fly``) and flies it in one compiled call
(``sim_bridge.physics.closed_loop.span_kernel``): the same kernels, on the same inputs (the
reference of every step from the same trajectory call, the same standard normals from the
vehicle's stream, the same air), so the vehicles end bit for bit where the step-by-step
loop leaves them; the units are then told of the steps they skipped (``skip_quiet``).

A span ends at the first of: a step a unit may not take quietly, a radio's next retry,
timeout or hello, the channel's next arrival, a step at which the lockstep refreshes the
radios' retry spacing, the run's last step; and, found inside the kernel, a step whose
tracking error passes a unit's declared bound (its monitor then has work), which is left
for the step-by-step loop. Used only where the loop does nothing else per step: no run
folder (its logs are per step), no faults, no formation, quadrotor physics.
``tests/test_quiet_spans.py`` flies every shipped scenario both ways and compares.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from onboard.units.interfaces import QUIET_MARGIN_S
from sim_bridge.physics import closed_loop as _cl

#: Shortest span worth the kernel call [steps]: below it the loop's own steps are as fast.
MIN_SPAN_STEPS = 3
#: Longest span [steps]: the per-step inputs (references, noise, air) are built per span.
MAX_SPAN_STEPS = 1024
#: A span holds each tracking error this much inside the unit's declared bound, so that the
#: unit's own computation of it (numpy's, the kernel's order may round differently) is
#: within the bound too.
BOUND_SHARE = 1.0 - 1e-9


class QuietSpans:
    """The lockstep's span flier for one run: both vehicles (``sim_bridge.lockstep.
    QuadrotorVehicle``), both units, both radios and the channel, in the order of
    ``agents``; ``ahead`` is each agent's clock offset [s] (constant: no clock faults)."""

    def __init__(self, agents: Sequence[str], vehicles: dict, units: dict, radios: dict,
                 channel: Any, ahead: dict, dt_s: float, n_steps: int,
                 spacing_every: int) -> None:
        self._agents = tuple(agents)
        self._veh = [vehicles[a] for a in self._agents]
        self._units = [units[a] for a in self._agents]
        self._radios = [radios[a] for a in self._agents]
        self._chan = channel
        self._ahead = [float(ahead[a]) for a in self._agents]
        self._dt = dt_s
        self._n_steps = n_steps
        self._every = spacing_every
        c0, c1 = (v.span_consts() for v in self._veh)
        if c0.physics != c1.physics:
            raise ValueError("both vehicles of a span step the physics alike")
        self._n, self._dt_physics = c0.physics
        self._bufs = (c0.buffer, c1.buffer)
        self._kc, self._cs, self._vc, self._qc = (np.stack(pair) for pair in zip(
            (c0.kc, c0.cs, c0.vc, c0.qc), (c1.kc, c1.cs, c1.vc, c1.qc), strict=True))
        self._sigma = np.array([c0.sigma, c1.sigma])
        self._save = np.empty((2, _cl.BUFFER_SIZE))

    def _thresholds(self) -> tuple[list[tuple[float, float]], list[float]] | None:
        """Per agent: its clock offset and the time (its clock) before which its unit and
        radio stay quiet, and the tracking error its unit's quiet steps may measure;
        ``None`` when either agent's next step may not be quiet."""
        until, bounds = [], []
        for unit, radio, ahead in zip(self._units, self._radios, self._ahead, strict=True):
            t_unit, bound = unit.quiet_until()
            t_until = min(t_unit, radio.quiet_until() - QUIET_MARGIN_S)
            if t_until == -math.inf:
                return None
            until.append((ahead, t_until))
            bounds.append(bound)
        return until, bounds

    def _last_step(self, k: int, until: list[tuple[float, float]]) -> int:
        """The last step from ``k`` on that may be flown quietly (``< k``: none)."""
        dt = self._dt
        # The run's last step acts on nothing, and the loop refreshes the radios' retry
        # spacing at every multiple of the refresh period: a span ends before the first
        # such step from k on, k itself included (one that began there skipped it, and
        # campaign run 1188 retried 0.1 s apart where the long way retried 0.245 s apart).
        refresh = -(-k // self._every) * self._every
        last = min(self._n_steps - 1, refresh - 1, k + MAX_SPAN_STEPS - 1)
        nxt = self._chan.next_arrival_s()
        if nxt < math.inf:
            last = min(last, math.floor((nxt - QUIET_MARGIN_S) / dt))
        for ahead, t_until in until:
            if t_until < math.inf:
                last = min(last, math.floor((t_until - ahead) / dt))
        # Every threshold is a time the state reaches once: the span's last step (on the
        # loop's own k * dt + ahead) decides for all before it.
        while last >= k and not self._quiet_at(last, until, nxt):
            last -= 1
        return last

    def _quiet_at(self, j: int, until: list[tuple[float, float]], nxt: float) -> bool:
        t = j * self._dt
        return nxt > t + 1e-12 and all(t + ahead < t_until for ahead, t_until in until)

    def fly(self, k: int, trajs: dict, fixes: dict, flown: np.ndarray, p_ref: np.ndarray
            ) -> int:
        """Fly the quiet steps from ``k`` at once; the steps flown (0: take step ``k`` the
        long way). Fills ``flown`` and ``p_ref`` (agents, steps, 3) for them, as the loop."""
        quiet = self._thresholds()
        m = 0 if quiet is None else self._last_step(k, quiet[0]) - k + 1
        if m < MIN_SPAN_STEPS:
            return 0
        dt, n = self._dt, self._n
        t = (k + np.arange(m)) * dt  # the loop's k * dt, step by step
        tj = t.tolist()
        ref = np.empty((m, 2, 5, 3))
        air = np.zeros((m, 2, n, 3))
        n_air = np.zeros(2, dtype=np.int64)
        z = np.empty((m, 2, 6))
        bound = np.array(quiet[1]) * BOUND_SHARE
        tls = []  # each agent's clock at the span's steps
        for a, (name, veh, ahead) in enumerate(zip(self._agents, self._veh, self._ahead,
                                                   strict=True)):
            traj, tl = trajs[name], [tt + ahead for tt in tj]
            tls.append(tl)
            many = getattr(traj, "flat_outputs_many", None)
            if many is not None:
                many(tl, ref[:, a])
            else:
                for j, tt in enumerate(tl):
                    ref[j, a] = traj.flat_outputs(tt)
            n_air[a] = veh.air_span(t, air[:, a])
            z[:, a] = veh.noise.peek(m)
        p_out, e_out = np.empty((m, 2, 3)), np.empty((m, 2, 3))
        done = _cl.span_kernel(*self._bufs, z, t, ref, air, n_air, n, self._dt_physics,
                               self._kc, self._sigma, self._cs, self._vc, self._qc, bound,
                               p_out, e_out, self._save)
        if done == 0:
            return 0
        t_last = tj[done - 1]  # the fixes' time
        for a, (name, veh, unit) in enumerate(zip(self._agents, self._veh, self._units,
                                                  strict=True)):
            veh.noise.take(done)
            flown[a, k:k + done] = p_out[:done, a]
            p_ref[a, k:k + done] = ref[:done, a, 0]
            unit.skip_quiet(tls[a][:done], e_out[:done, a], ref[:done, a, 0])
            fixes[name].fresh(t_last)
        return done
