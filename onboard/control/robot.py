"""Physical parameters of a differential-drive ground robot (the ``diff_drive`` vehicle type).

The robot counterpart of :class:`onboard.control.vehicle.VehicleParams`: a vehicle file with
``type = "diff_drive"`` loads into :class:`RobotParams` (``onboard.config.vehicles``). The
simulator's model (``sim_bridge.physics.diffdrive``) is built from these fields; the
planner and the prediction unit use :meth:`RobotParams.body_limits`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from onboard.control.vehicle import VehicleParamsError

#: Field -> (lo, hi) of a robot vehicle file; a value outside is a unit slip, not a robot.
ROBOT_RANGES: dict[str, tuple[float, float]] = {
    "track_width_m": (0.01, 5.0),
    "wheel_speed_max_mps": (0.01, 20.0),
    "wheel_accel_max_mps2": (0.01, 50.0),
    "wheel_time_constant_s": (0.0, 2.0),
    "slip": (0.0, 0.5),
    "noise_mps": (0.0, 1.0),
    "tracking_bound_m": (1e-3, 10.0),
}
ROBOT_TEXT_FIELDS = ("name", "description", "source", "type")
ROBOT_OPTIONAL = {"wheel_time_constant_s": 0.0, "slip": 0.0, "noise_mps": 0.0}


@dataclass(frozen=True, slots=True)
class RobotParams:
    """A differential-drive robot (SI units; docs/vehicle.md, robot section).

    ``track_width_m`` is the distance between the wheel contact points; the wheel limits are
    rim speeds and accelerations; ``wheel_time_constant_s`` the first-order lag of a wheel's
    speed loop; ``slip`` the longitudinal slip share; ``noise_mps`` the wheel ground-speed
    noise of the simulator; ``tracking_bound_m`` the declared position tracking bound.
    """

    name: str
    track_width_m: float
    wheel_speed_max_mps: float
    wheel_accel_max_mps2: float
    tracking_bound_m: float
    wheel_time_constant_s: float = 0.0
    slip: float = 0.0
    noise_mps: float = 0.0
    description: str = ""
    source: str = ""
    type: str = "diff_drive"

    def __post_init__(self) -> None:
        for name, (lo, hi) in ROBOT_RANGES.items():
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise VehicleParamsError(name, f"must be a number in [{lo:g}, {hi:g}], "
                                               f"got {value!r}")
            if not (math.isfinite(value) and lo <= value <= hi):
                raise VehicleParamsError(name, f"must be in [{lo:g}, {hi:g}], got {value!r}")
            object.__setattr__(self, name, float(value))
        for name in ROBOT_TEXT_FIELDS:
            if not isinstance(getattr(self, name), str):
                raise VehicleParamsError(name, "must be a string")
        if not self.name:
            raise VehicleParamsError("name", "must be a non-empty string")
        if self.type != "diff_drive":
            raise VehicleParamsError("type", f"must be 'diff_drive', got {self.type!r}")

    @property
    def planar(self) -> bool:
        """Ground robots move on their ground plane only."""
        return True

    def body_limits(self) -> tuple[float, float]:
        """Largest body speed [m/s] and turn rate [rad/s] the wheels allow, each alone."""
        return self.wheel_speed_max_mps, 2.0 * self.wheel_speed_max_mps / self.track_width_m

    def to_dict(self) -> dict[str, Any]:
        return {name: getattr(self, name) for name in self.__slots__}
