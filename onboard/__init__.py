"""giveway onboard: the pure control core that runs on each companion computer.

Conventions used in every module (see docs/conventions.md):
world frame ENU (x east, y north, z up), body frame FLU, SI units, time in seconds (float),
quaternions ordered (w, x, y, z) rotating body vectors into the world frame.
"""

__version__ = "0.1.0"
