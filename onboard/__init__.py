"""giveway onboard: what runs on each companion computer.

The pure core (``trajectories``, ``planning``, ``units``, ``control``, ``link``: no clock, socket
or file), the file parsing edge (``config``) and the shell (``autopilot``, ``logs``,
``runtime``); tests/test_dependency_direction.py pins the direction of their imports.

Conventions used in every module (see docs/conventions.md):
world frame ENU (x east, y north, z up), body frame FLU, SI units, time in seconds (float),
quaternions ordered (w, x, y, z) rotating body vectors into the world frame.
"""

__version__ = "0.1.0"
