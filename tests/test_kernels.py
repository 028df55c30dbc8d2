"""The hot kernels (onboard.control.jit) give the same numbers compiled and interpreted.

One Python source runs either way: numba-compiled where the ``fast`` extra is installed (the
test extra has it), interpreted on a companion computer without numba. Compiled kernels
keep IEEE evaluation order (no fast-math), so the pin is exact: bit for bit, not a
tolerance. A short closed loop (physics with wind and a touchdown, the flatness controller,
both command types of the simulated vehicle) is flown here and in a subprocess with
numba's own ``NUMBA_DISABLE_JIT=1``, and the two flights compared.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from onboard.control import jit

TESTS = Path(__file__).resolve().parent


def _fly() -> dict:
    """Floats (as hex) of a 1.5-s closed loop, an attitude-command hold and a touchdown."""
    from onboard.config.vehicles import load_vehicle
    from onboard.control.controller import FlatnessController, VehicleEstimate
    from onboard.control.estimation import PositionFilter
    from onboard.control.vehicle import allocate
    from sim_bridge.physics.quadrotor import (
        AttitudeCommand,
        Quadrotor,
        QuadState,
        RotorCommand,
        SensorNoise,
    )
    from sim_bridge.physics.wind import TurbulentWind

    params = load_vehicle("crazyflie")
    quad = Quadrotor(params, wind=TurbulentWind(3, 0.01, np.array([1.0, 0.0, 0.0])),
                     drag=True)
    ctrl = FlatnessController(params, tilt_max_deg=30.0)
    filt = PositionFilter(0.004, 5.0, 0.01, 0.02)
    noise = SensorNoise(0.01, 0.02)
    rng = np.random.default_rng(7)
    x = QuadState.hover_at([0.0, 0.0, 1.0], params)
    filt.reset(0.0, x.p_m)
    out: list[float] = []
    for k in range(375):
        t = k * 0.004
        # A step to 0.5 m away: tilt-limited and saturated steps are flown too.
        ref = np.zeros((5, 3))
        ref[0] = (0.5, 0.3, 1.2) if t > 0.2 else (0.0, 0.0, 1.0)
        p_meas, v_meas = noise.measure(x, rng)
        est, _ = filt.update(t, p_meas, v_meas)
        o = ctrl.update(t, ref, VehicleEstimate(est.p_m, est.v_mps, x.q_wxyz, x.w_radps))
        x = quad.advance(x, RotorCommand(o.rotor_radps), t, 0.004)
        out += [*x.p_m.tolist(), *x.q_wxyz.tolist(), *x.rotor_radps.tolist(),
                *o.rotor_radps.tolist(), o.thrust_n, o.tilt_deg]
    # The built-in attitude loop of the simulated autopilot, then a hard landing.
    att = AttitudeCommand(np.array([0.99, 0.1, 0.0, 0.0]), 0.3, np.array([0.1, 0.0, 0.2]))
    x = quad.advance(x, att, 1.5, 0.2)
    out += [*x.p_m.tolist(), *x.q_wxyz.tolist(), *x.w_radps.tolist()]
    fall = quad.advance(QuadState.hover_at([0.0, 0.0, 0.05], params),
                        RotorCommand(np.zeros(4)), 2.0, 0.5)
    out += [*fall.p_m.tolist(), *fall.rotor_radps.tolist(), float(fall.crashed)]
    out += allocate(params, 0.5, [1e-3, -2e-3, 1e-4]).rotor_radps.tolist()
    return {"compiled": jit.COMPILED, "floats": [float(v).hex() for v in out]}


def _fly_in_subprocess(env: dict[str, str], prelude: str = "") -> dict:
    code = (f"import json, sys; sys.path.insert(0, {str(TESTS)!r}); {prelude}"
            "from test_kernels import _fly; print(json.dumps(_fly()))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env={**os.environ, **env}, timeout=300)
    assert res.returncode == 0, res.stderr
    return json.loads(res.stdout.strip().splitlines()[-1])


def test_the_test_install_compiles_the_kernels() -> None:
    # numba is in the test extra: without it the comparison below compares Python with
    # itself and proves nothing.
    from sim_bridge.physics.quadrotor import _hold

    assert jit.COMPILED
    assert _hold.py_func is not _hold  # a numba dispatcher, keeping the original


def test_compiled_and_interpreted_kernels_fly_bit_identical() -> None:
    compiled = _fly()
    interpreted = _fly_in_subprocess({"NUMBA_DISABLE_JIT": "1"})
    assert compiled["compiled"] and not interpreted["compiled"]
    assert len(compiled["floats"]) > 5000
    diff = [i for i, (a, b) in enumerate(zip(compiled["floats"], interpreted["floats"],
                                             strict=True)) if a != b]
    assert not diff, f"{len(diff)} floats differ, first at {diff[0]}"


_NO_NUMBA = ("import importlib.abc\n"
             "class _NoNumba(importlib.abc.MetaPathFinder):\n"
             "    def find_spec(self, name, path, target=None):\n"
             "        if name.split('.')[0] in ('numba', 'llvmlite'):\n"
             "            raise ImportError('no numba here')\n"
             "sys.meta_path.insert(0, _NoNumba())\n")


def test_the_onboard_core_runs_without_numba() -> None:
    """A companion computer without numba (a fresh ARM image) flies the same code."""
    code = (f"import sys\n{_NO_NUMBA}"
            "from onboard.control import jit\n"
            "from onboard.runtime import process\n"  # what `giveway onboard` imports
            "assert not jit.COMPILED and 'numba' not in sys.modules\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stderr
    without = _fly_in_subprocess({}, prelude=f"exec({_NO_NUMBA!r}); ")
    assert not without["compiled"]
    assert without["floats"] == _fly()["floats"]
