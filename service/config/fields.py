"""Readers for configuration fields that name the field they reject.

Every configuration file of the project (vessel, scenario, guidance) is read through these
functions, so that a bad value always produces one line of the form ``FILE: a.b.c: what is
wrong`` and never a traceback. A path is the dotted location of a field inside the YAML
document, with list indices in brackets (``guidance.gains.C1[2]``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import yaml

from protocol.types import Mat3, Vec3
from service.core.errors import ParameterError
from service.core.vec3 import as_mat3


class ConfigError(ParameterError):
    """A configuration value is missing or invalid.

    Parameters
    ----------
    path : str
        Dotted location of the offending field (empty for the whole document).
    message : str
        What is wrong, in a few words.
    source : str, optional
        The file the field came from.
    """

    def __init__(self, path: str, message: str, source: str | None = None) -> None:
        self.source = source
        super().__init__(path, message)

    def __str__(self) -> str:
        where = f"{self.path}: " if self.path else ""
        head = f"{self.source}: " if self.source else ""
        return f"{head}{where}{self.message}"

    def in_file(self, source: str | Path) -> ConfigError:
        """Return the same error attributed to ``source`` (keeps an existing attribution)."""
        if self.source is not None:
            return self
        return ConfigError(self.path, self.message, str(source))


def join(path: str, key: str | int) -> str:
    """Extend a dotted field path by a key or a list index."""
    if isinstance(key, int):
        return f"{path}[{key}]"
    return f"{path}.{key}" if path else key


def load_yaml(path: Path) -> dict[str, Any]:
    """Read a YAML mapping from ``path``, raising :class:`ConfigError` for any failure."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError("", "file not found", str(path)) from None
    except OSError as exc:
        raise ConfigError("", f"cannot read: {exc.strerror}", str(path)) from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(exc, "problem", None) or "invalid YAML"
        raise ConfigError("", f"not valid YAML{where}: {problem}", str(path)) from None
    if not isinstance(data, dict):
        raise ConfigError("", "expected a YAML mapping at the top level", str(path))
    return data


T = TypeVar("T")


def load_file(path: Path, build: Callable[[dict[str, Any]], T]) -> T:
    """``build`` the YAML mapping in ``path``; a `ConfigError` from either names the file."""
    doc = load_yaml(path)
    try:
        return build(doc)
    except ConfigError as exc:
        raise exc.in_file(path) from None


def mapping(value: Any, path: str) -> Mapping[str, Any]:
    """Require a mapping."""
    if not isinstance(value, Mapping):
        raise ConfigError(path, f"expected a mapping, got {_kind(value)}")
    return value


def check_keys(
    data: Mapping[str, Any], path: str, required: Sequence[str], optional: Sequence[str] = ()
) -> None:
    """Reject missing required keys and unknown keys (a typo must not pass silently)."""
    for key in required:
        if key not in data:
            raise ConfigError(join(path, key), "missing required field")
    allowed = set(required) | set(optional)
    for key in data:
        if key not in allowed:
            choices = ", ".join(sorted(allowed))
            raise ConfigError(join(path, str(key)), f"unknown field (expected one of: {choices})")


def number(
    value: Any,
    path: str,
    *,
    positive: bool = False,
    nonnegative: bool = False,
    minimum: float | None = None,
    maximum: float | None = None,
) -> float:
    """Read a finite real number, optionally bounded."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(path, f"expected a number, got {_kind(value)}")
    x = float(value)
    if not math.isfinite(x):
        raise ConfigError(path, f"must be finite, got {x}")
    if positive and x <= 0.0:
        raise ConfigError(path, f"must be positive, got {x:g}")
    if nonnegative and x < 0.0:
        raise ConfigError(path, f"must not be negative, got {x:g}")
    if minimum is not None and x < minimum:
        raise ConfigError(path, f"must be at least {minimum:g}, got {x:g}")
    if maximum is not None and x > maximum:
        raise ConfigError(path, f"must be at most {maximum:g}, got {x:g}")
    return x


def integer(value: Any, path: str, *, minimum: int | None = None) -> int:
    """Read an integer, optionally bounded below."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(path, f"expected an integer, got {_kind(value)}")
    if minimum is not None and value < minimum:
        raise ConfigError(path, f"must be at least {minimum}, got {value}")
    return int(value)


def boolean(value: Any, path: str) -> bool:
    """Read a YAML boolean (``true`` or ``false``)."""
    if not isinstance(value, bool):
        raise ConfigError(path, f"expected true or false, got {_kind(value)}")
    return value


def text(value: Any, path: str, choices: Sequence[str] | None = None) -> str:
    """Read a string, optionally one of ``choices``."""
    if not isinstance(value, str):
        raise ConfigError(path, f"expected a string, got {_kind(value)}")
    if choices is not None and value not in choices:
        raise ConfigError(path, f"expected one of {', '.join(choices)}, got {value!r}")
    return value


def vector(value: Any, path: str, length: int, **bounds: Any) -> tuple[float, ...]:
    """Read a list of ``length`` finite numbers."""
    if not isinstance(value, list | tuple):
        raise ConfigError(path, f"expected a list of {length} numbers, got {_kind(value)}")
    if len(value) != length:
        raise ConfigError(path, f"expected {length} numbers, got {len(value)}")
    return tuple(number(x, join(path, i), **bounds) for i, x in enumerate(value))


def vec3(value: Any, path: str, **bounds: Any) -> Vec3:
    """Read a 3-vector."""
    x = vector(value, path, 3, **bounds)
    return (x[0], x[1], x[2])


def spd_matrix(value: Any, path: str) -> Mat3:
    """Read a symmetric positive definite 3x3 design matrix.

    A list of three numbers is its diagonal; a list of three lists of three is the full matrix.
    """
    if (
        isinstance(value, list | tuple)
        and len(value) == 3
        and all(isinstance(row, list | tuple) for row in value)
    ):
        rows = [vec3(row, join(path, i)) for i, row in enumerate(value)]
        a = np.array(rows, dtype=float)
    elif isinstance(value, list | tuple) and len(value) == 3:
        a = np.diag(vec3(value, path))
    else:
        raise ConfigError(
            path, f"expected a diagonal [a, b, c] or a 3x3 matrix, got {_kind(value)}"
        )
    if not np.allclose(a, a.T, rtol=1e-12, atol=1e-12):
        raise ConfigError(path, "must be symmetric")
    eig = np.linalg.eigvalsh(a)
    if eig[0] <= 0.0:
        raise ConfigError(path, f"must be positive definite (smallest eigenvalue {eig[0]:.6g})")
    return as_mat3(a)


def relative_path(value: Any, path: str, base: Path) -> Path:
    """Read a file path, relative to the directory of the file that names it."""
    name = text(value, path)
    p = Path(name).expanduser()
    return p if p.is_absolute() else base / p


def _kind(value: Any) -> str:
    if value is None:
        return "nothing"
    if isinstance(value, bool):
        return f"a boolean ({value})"
    if isinstance(value, str):
        return f"a string ({value!r})"
    if isinstance(value, Mapping):
        return "a mapping"
    if isinstance(value, list | tuple):
        return f"a list of {len(value)}"
    return f"{type(value).__name__} ({value!r})"
