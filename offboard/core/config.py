"""Loading and validating the TOML files in ``configs/``.

A scenario file may say ``extends = "other.toml"``: it is then the other file, deep-merged with this
one. Every section is read through :class:`Fields`, which refuses unknown keys and out-of-range values
with an error that names the file, the field and the value. Each section's dataclass lives next to
the code that uses it (``offboard.core.control.Gains``, ``offboard.core.vehicle.VehicleParams`` ...); this
module only knows how to read and where to look.
"""

from __future__ import annotations

import math
import os
import sys
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on 3.10 only
    import tomli as tomllib


class ConfigError(ValueError):
    """A config value is missing, of the wrong type or out of range. The message names the field."""


_MISSING = object()


class Fields:
    """Typed, validated access to one TOML table; ``where`` is the dotted path used in errors."""

    def __init__(self, table: Mapping[str, Any], where: str, source: str = "") -> None:
        if not isinstance(table, Mapping):
            raise ConfigError(f"{source}{where}: expected a table, got {table!r}")
        self._table = dict(table)
        self._where = where
        self._source = source
        self._used: set[str] = set()

    # -- errors ---------------------------------------------------------------------------------
    def name(self, key: str) -> str:
        return f"{self._where}.{key}" if self._where else key

    def error(self, key: str, value: Any, why: str) -> ConfigError:
        return ConfigError(f"{self._source}{self.name(key)} = {value!r}: {why}")

    def section_error(self, why: str) -> ConfigError:
        return ConfigError(f"{self._source}{self._where or 'top level'}: {why}")

    def _get(self, key: str, default: Any) -> Any:
        self._used.add(key)
        if key in self._table:
            return self._table[key]
        if default is _MISSING:
            raise ConfigError(f"{self._source}{self.name(key)}: missing (required)")
        return default

    def has(self, key: str) -> bool:
        return key in self._table

    # -- typed readers ----------------------------------------------------------------------------
    def optional_float(self, key: str, **bounds: float) -> float | None:
        if key not in self._table:
            self._used.add(key)
            return None
        return self.float(key, **bounds)

    def vector(self, key: str, size: int, default: Any = _MISSING, *, unit: bool = False) -> np.ndarray:
        value = self._get(key, default)
        if isinstance(value, np.ndarray):
            value = value.tolist()
        if (
            not isinstance(value, (list, tuple))
            or len(value) != size
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)
        ):
            raise self.error(key, value, f"must be a list of {size} numbers")
        arr = np.array(value, dtype=float)
        if not np.all(np.isfinite(arr)):
            raise self.error(key, value, "must be finite")
        if unit:
            n = float(np.linalg.norm(arr))
            if n < 1e-9:
                raise self.error(key, value, "must be a non-zero vector")
            arr = arr / n
        return arr

    def section(self, key: str, default: Any = _MISSING) -> Fields:
        value = self._get(key, {} if default is _MISSING else default)
        if key not in self._table and default is _MISSING:
            raise ConfigError(f"{self._source}{self.name(key)}: missing section")
        return Fields(value, self.name(key), self._source)

    def tables(self, key: str) -> list[Fields]:
        value = self._get(key, _MISSING)
        if not isinstance(value, list) or not value:
            raise self.error(key, value, "must be a non-empty array of tables")
        return [Fields(v, f"{self.name(key)}[{i}]", self._source) for i, v in enumerate(value)]

    def owned_elsewhere(self, *keys: str) -> None:
        """Mark tables that another module parses (so :meth:`done` does not refuse them)."""
        self._used.update(keys)

    def done(self) -> None:
        """Refuse keys that nobody read (typos must not be silently ignored)."""
        unknown = sorted(set(self._table) - self._used)
        if unknown:
            where = self._where or "top level"
            raise ConfigError(f"{self._source}{where}: unknown field(s) {', '.join(unknown)}")


# -- files ---------------------------------------------------------------------------------------


    # The scalar readers last: in the class body below them, float/int/bool/str name these methods.
    def float(
        self,
        key: str,
        default: Any = _MISSING,
        *,
        gt: float | None = None,
        ge: float | None = None,
        lt: float | None = None,
        le: float | None = None,
    ) -> float:
        value = self._get(key, default)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.error(key, value, "must be a number")
        x = float(value)
        if not math.isfinite(x):
            raise self.error(key, value, "must be finite")
        if gt is not None and not x > gt:
            raise self.error(key, value, f"must be > {gt}")
        if ge is not None and not x >= ge:
            raise self.error(key, value, f"must be >= {ge}")
        if lt is not None and not x < lt:
            raise self.error(key, value, f"must be < {lt}")
        if le is not None and not x <= le:
            raise self.error(key, value, f"must be <= {le}")
        return x

    def int(self, key: str, default: Any = _MISSING, *, ge: int | None = None, le: int | None = None) -> int:
        value = self._get(key, default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(key, value, "must be an integer")
        if ge is not None and value < ge:
            raise self.error(key, value, f"must be >= {ge}")
        if le is not None and value > le:
            raise self.error(key, value, f"must be <= {le}")
        return value

    def bool(self, key: str, default: Any = _MISSING) -> bool:
        value = self._get(key, default)
        if not isinstance(value, bool):
            raise self.error(key, value, "must be true or false")
        return value

    def str(self, key: str, default: Any = _MISSING, *, choices: Iterable[str] | None = None) -> str:
        value = self._get(key, default)
        if not isinstance(value, str):
            raise self.error(key, value, "must be a string")
        if choices is not None and value not in tuple(choices):
            raise self.error(key, value, f"must be one of {', '.join(choices)}")
        return value


def config_dirs() -> list[Path]:
    """Where scenario names are looked up: $OFFBOARD_CONFIGS, ./configs, the repository's configs/."""
    dirs = []
    env = os.environ.get("OFFBOARD_CONFIGS")
    if env:
        dirs.append(Path(env))
    dirs.append(Path.cwd() / "configs")
    dirs.append(Path(__file__).resolve().parents[2] / "configs")
    return dirs


def resolve_config(name: str | os.PathLike[str], what: str = "scenario") -> Path:
    """A path to an existing file, or a config name looked up in :func:`config_dirs`; ``what`` names it in the
    error."""
    p = Path(name)
    if p.suffix == ".toml" and p.is_file():
        return p
    for d in config_dirs():
        candidate = d / (p.name if p.suffix == ".toml" else f"{p.name}.toml")
        if candidate.is_file():
            return candidate
    known = sorted({c.stem for d in config_dirs() if d.is_dir() for c in d.glob("*.toml")})
    raise ConfigError(f"{what} {str(name)!r} not found (known: {', '.join(known) or 'none'})")


def deep_merge(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """``over`` on top of ``base``, table by table (as ``extends`` merges TOML files)."""
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = deep_merge(out[k], v)
        else:
            out[k] = v
    return out


def load_toml(path: str | os.PathLike[str], _seen: tuple[Path, ...] = ()) -> dict[str, Any]:
    """Read a TOML file and resolve its ``extends`` chain (relative to the file)."""
    path = Path(path).resolve()
    if path in _seen:
        raise ConfigError(f"{path}: 'extends' cycle through {', '.join(str(s) for s in _seen)}")
    try:
        with open(path, "rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such config file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    parent = data.pop("extends", None)
    if parent is None:
        return data
    if not isinstance(parent, str):
        raise ConfigError(f"{path}: extends = {parent!r}: must be a file name")
    base = load_toml(path.parent / parent, (*_seen, path))
    return deep_merge(base, data)
