"""Vehicle files: the shipped vehicle TOML files and the loader that validates one (format:
``docs/vehicle.md``)."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from onboard.control.vehicle import (
    _RANGES,
    _TEXT_FIELDS,
    _VEC_RANGES,
    VehicleParams,
    VehicleParamsError,
)

#: The vehicle a scenario, ``giveway sim-bridge`` and the launcher fly when none is named: the
#: class this stack is deployed on, a 1-2 kg PX4 quadrotor with a companion computer (issue
#: 11). Its declared tracking bound is a bound on a mission's maximum fitted from its bench
#: runs (docs/vehicle.md); the small ``crazyflie`` stays available by name.
DEFAULT_VEHICLE = "px4_sih_quad"

VEHICLE_DIR = Path(__file__).resolve().parents[1] / "data" / "vehicles"


def vehicle_names() -> list[str]:
    """Names of the vehicle files shipped in ``onboard/data/vehicles``."""
    return sorted(p.stem for p in VEHICLE_DIR.glob("*.toml"))


def load_vehicle(name_or_path: str | Path) -> VehicleParams:
    """Read and validate a vehicle TOML file.

    Parameters
    ----------
    name_or_path : str or Path
        A shipped vehicle name (``"crazyflie"``, ``"px4_sih_quad"``) or a path to a file.

    Raises
    ------
    FileNotFoundError
        No such vehicle / file.
    VehicleParamsError
        A field is missing, unknown, of the wrong type or out of range (message names it).
    """
    p = Path(name_or_path)
    if not p.suffix and not p.exists():
        p = VEHICLE_DIR / f"{p.name}.toml"
    if not p.is_file():
        raise FileNotFoundError(
            f"no vehicle file {p} (shipped vehicles: {', '.join(vehicle_names())})"
        )
    try:
        with p.open("rb") as fh:
            data = tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise VehicleParamsError("<file>", f"not valid TOML: {exc}", str(p)) from exc
    table = data.get("vehicle", data)
    allowed = set(_TEXT_FIELDS) | set(_RANGES) | set(_VEC_RANGES)
    for key in table:
        if key not in allowed:
            raise VehicleParamsError(key, f"unknown field (allowed: {sorted(allowed)})", str(p))
    required = set(_RANGES) | {"inertia_kgm2", "name"}
    for key in sorted(required):
        if key not in table:
            raise VehicleParamsError(key, "missing", str(p))
    try:
        return VehicleParams(**table)
    except VehicleParamsError as exc:
        raise VehicleParamsError(exc.field, str(exc).split(": ", 1)[1], str(p)) from exc




def declared_tracking_bounds_m(scen: Any) -> tuple[float, float]:
    """``(e_S, e_G)`` [m]: the declared tracking bounds of the stand-on's and the give-way's
    vehicles, or the scenario's ``tracking_error_m`` for both when it sets one (an explicit
    override: studies of the margin, tests).

    Raises
    ------
    FileNotFoundError, VehicleParamsError
        A vehicle of the scenario does not load (the message names the file and field).
    """
    if scen.tracking_error_m is not None:
        return float(scen.tracking_error_m), float(scen.tracking_error_m)
    return (load_vehicle(scen.standon.vehicle).tracking_bound_m,
            load_vehicle(scen.giveway.vehicle).tracking_bound_m)
