"""Vehicle files: the shipped vehicle TOML files and the loader that validates one (format:
``docs/vehicle.md``)."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from onboard.control.robot import ROBOT_OPTIONAL, ROBOT_RANGES, ROBOT_TEXT_FIELDS, RobotParams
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


def load_vehicle(name_or_path: str | Path) -> VehicleParams | RobotParams:
    """Read and validate a vehicle TOML file: a quadrotor, or with ``type = "diff_drive"`` a
    ground robot (:class:`onboard.control.robot.RobotParams`).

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
    kind = table.get("type", "quadrotor")
    if kind == "diff_drive":
        return _robot(table, str(p))
    if kind != "quadrotor":
        raise VehicleParamsError("type", f"must be 'quadrotor' or 'diff_drive', got {kind!r}",
                                 str(p))
    table = {k: v for k, v in table.items() if k != "type"}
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


def _robot(table: dict, path: str) -> RobotParams:
    allowed = set(ROBOT_TEXT_FIELDS) | set(ROBOT_RANGES)
    for key in table:
        if key not in allowed:
            raise VehicleParamsError(key, f"unknown field of a diff_drive vehicle (allowed: "
                                          f"{sorted(allowed)})", path)
    for key in sorted((set(ROBOT_RANGES) - set(ROBOT_OPTIONAL)) | {"name"}):
        if key not in table:
            raise VehicleParamsError(key, "missing", path)
    try:
        return RobotParams(**table)
    except VehicleParamsError as exc:
        raise VehicleParamsError(exc.field, str(exc).split(": ", 1)[1], path) from exc


def is_planar(name_or_path: str | Path) -> bool:
    """Whether the vehicle of this name or file moves on its ground plane (a robot)."""
    return isinstance(load_vehicle(name_or_path), RobotParams)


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
