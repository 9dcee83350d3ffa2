"""Validated reading of the project's YAML parameter files.

Every file (robot description, gains, scenarios) goes through these helpers once, at start-up, so an
invalid file is refused with the key path and the offending value in the message, and nothing
downstream re-parses a file.
"""
from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any, Iterable, Sequence

import yaml

CONFIG_DIR = Path(__file__).resolve().parent / "config"
SCENARIO_DIR = CONFIG_DIR / "scenarios"

_ANGLE_UNITS = {"rad": 1.0, "deg": math.pi / 180.0}


class ParameterError(ValueError):
    """A parameter file or value is invalid; the message names the key and the value."""


def find_config(name: str | os.PathLike, base: Path | None = None) -> Path:
    """Resolve a config file name: an existing path, else relative to ``base``, else CONFIG_DIR."""
    p = Path(name)
    candidates = [p]
    if base is not None and not p.is_absolute():
        candidates.append(base / p)
    if not p.is_absolute():
        candidates += [CONFIG_DIR / p, SCENARIO_DIR / p]
    for c in candidates:
        if c.is_file():
            return c.resolve()
    raise ParameterError(f"parameter file {str(name)!r} not found (looked in: "
                         f"{', '.join(str(c) for c in candidates)})")


def load_yaml(path: str | os.PathLike) -> dict:
    """Read a YAML mapping; a syntax error or a non-mapping top level names the file."""
    path = Path(path)
    try:
        with open(path, encoding="utf-8") as fh:
            data = yaml.safe_load(fh)
    except yaml.YAMLError as exc:
        raise ParameterError(f"{path}: malformed YAML: {exc}") from None
    except OSError as exc:
        raise ParameterError(f"{path}: cannot read: {exc}") from None
    if not isinstance(data, dict):
        raise ParameterError(f"{path}: top level must be a mapping, got {type(data).__name__}")
    return data


class Section:
    """A typed view of one mapping of a parameter file, remembering its key path for errors."""

    def __init__(self, data: Any, path: str, source: str = ""):
        if not isinstance(data, dict):
            raise ParameterError(f"{source}{path}: expected a mapping, got {data!r}")
        self.data, self.path, self.source = data, path, source

    def _key(self, key: str) -> str:
        return f"{self.source}{self.path}.{key}" if self.path else f"{self.source}{key}"

    def has(self, key: str) -> bool:
        return key in self.data

    def section(self, key: str, default: dict | None = None) -> "Section":
        if key not in self.data:
            if default is None:
                raise ParameterError(f"{self._key(key)}: missing key")
            return Section(default, f"{self.path}.{key}" if self.path else key, self.source)
        return Section(self.data[key], f"{self.path}.{key}" if self.path else key, self.source)

    def raw(self, key: str, default: Any = ...) -> Any:
        if key not in self.data:
            if default is ...:
                raise ParameterError(f"{self._key(key)}: missing key")
            return default
        return self.data[key]

    def string(self, key: str, default: Any = ..., choices: Iterable[str] | None = None) -> str:
        v = self.raw(key, default)
        if isinstance(v, (int, float)) and not isinstance(v, bool) and choices is not None:
            v = str(v)  # law: 3.1 written without quotes
        if not isinstance(v, str):
            raise ParameterError(f"{self._key(key)}: expected a string, got {v!r}")
        if choices is not None and v not in choices:
            raise ParameterError(f"{self._key(key)}: {v!r} is not one of {sorted(choices)}")
        return v

    def _unwrap(self, key: str, v: Any, unit: str | None) -> tuple[Any, float]:
        """Accept ``x`` or ``{value: x, unit: u}``; return (value, scale to SI)."""
        scale = 1.0
        if isinstance(v, dict):
            if "value" not in v:
                raise ParameterError(f"{self._key(key)}: missing key 'value' in {v!r}")
            u = v.get("unit")
            if unit == "angle":
                if u not in _ANGLE_UNITS:
                    raise ParameterError(f"{self._key(key)}.unit: {u!r} is not 'rad' or 'deg'")
                scale = _ANGLE_UNITS[u]
            v = v["value"]
        return v, scale

    def number(self, key: str, default: Any = ..., *, positive: bool = False,
               nonnegative: bool = False, unit: str | None = None) -> float:
        v, scale = self._unwrap(key, self.raw(key, default), unit)
        return _check_number(self._key(key), v, positive, nonnegative) * scale

    def vector(self, key: str, length: int, default: Any = ..., *, positive: bool = False,
               nonnegative: bool = False, unit: str | None = None) -> list[float]:
        v, scale = self._unwrap(key, self.raw(key, default), unit)
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            v = [v] * length  # a scalar applies to every element
        if not isinstance(v, (list, tuple)) or len(v) != length:
            raise ParameterError(f"{self._key(key)}: expected a list of {length} numbers, got {v!r}")
        return [_check_number(f"{self._key(key)}[{i}]", x, positive, nonnegative) * scale
                for i, x in enumerate(v)]


def _check_number(key: str, v: Any, positive: bool, nonnegative: bool) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ParameterError(f"{key}: expected a number, got {v!r}")
    x = float(v)
    if not math.isfinite(x):
        raise ParameterError(f"{key}: must be finite, got {v!r}")
    if positive and not x > 0:
        raise ParameterError(f"{key}: must be > 0, got {v!r}")
    if nonnegative and x < 0:
        raise ParameterError(f"{key}: must be >= 0, got {v!r}")
    return x


def check_finite_vector(key: str, values: Sequence[float], length: int) -> None:
    """Reject a wrong-length or non-finite vector, naming ``key`` (used for runtime inputs too)."""
    if len(values) != length:
        raise ParameterError(f"{key}: expected {length} values, got {len(values)}")
    for i, x in enumerate(values):
        if not math.isfinite(x):
            raise ParameterError(f"{key}[{i}]: must be finite, got {x!r}")
