"""Vessel files (``deploy/vessels/*.yaml``): coefficients read field by field."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from service.config import fields as val
from service.config.fields import ConfigError
from service.core.errors import ParameterError
from service.core.model import ADDED_MASS, DAMPING, VesselParameters


def load_vessel(path: Path) -> VesselParameters:
    """Read a vessel file (see ``deploy/vessels/``).

    Raises
    ------
    ConfigError
        Naming the file and the field for any missing or invalid coefficient.
    """
    return val.load_file(path, vessel_from_mapping)


def vessel_from_mapping(data: Any, path: str = "") -> VesselParameters:
    """Build :class:`VesselParameters` from a parsed vessel document."""
    data = val.mapping(data, path)
    val.check_keys(data, path, ("rigid_body", "added_mass", "damping"), ("name", "source", "frame"))
    body = val.mapping(data["rigid_body"], val.join(path, "rigid_body"))
    val.check_keys(body, val.join(path, "rigid_body"), ("m", "Iz", "xg"))
    added = val.mapping(data["added_mass"], val.join(path, "added_mass"))
    val.check_keys(added, val.join(path, "added_mass"), ADDED_MASS)
    damp = val.mapping(data["damping"], val.join(path, "damping"))
    val.check_keys(damp, val.join(path, "damping"), DAMPING)
    values: dict[str, Any] = {
        "m": val.number(body["m"], val.join(path, "rigid_body.m"), positive=True),
        "Iz": val.number(body["Iz"], val.join(path, "rigid_body.Iz"), positive=True),
        "xg": val.number(body["xg"], val.join(path, "rigid_body.xg")),
    }
    for key in ADDED_MASS:
        values[key] = val.number(added[key], val.join(path, f"added_mass.{key}"))
    for key in DAMPING:
        values[key] = val.number(damp[key], val.join(path, f"damping.{key}"))
    name = val.text(data.get("name", "vessel"), val.join(path, "name"))
    source = val.text(data.get("source", ""), val.join(path, "source"))
    try:
        return VesselParameters(name=name, source=source, **values)
    except ParameterError as exc:
        raise ConfigError(val.join(path, exc.path), exc.message) from None
