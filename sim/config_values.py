"""Value checks and the plain-dict / TOML conversion shared by the parts of :class:`labrig.sim.config.WorldConfig`.

The parts validate their numbers with :func:`check_finite` and :func:`check_rgb` (a :class:`ConfigError`
naming the key); :func:`to_plain`, :func:`from_plain` and :func:`emit_toml_table` turn the frozen dataclass
tree into plain dicts and TOML text and back.
"""

from __future__ import annotations

import dataclasses
import json
import math
import types
import typing
from typing import Any

from labrig.errors import ConfigError

RGB = tuple[float, float, float]


def check_finite(name: str, value: float, *, lo: float | None = None, hi: float | None = None,
                 lo_open: bool = False) -> None:
    """Raise ConfigError unless ``value`` is a finite number within [lo, hi] (``lo_open``: (lo, hi])."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"{name} must be a finite number, got {value!r}")
    if lo is not None and (value <= lo if lo_open else value < lo):
        raise ConfigError(f"{name} must be {'>' if lo_open else '>='} {lo}, got {value!r}")
    if hi is not None and value > hi:
        raise ConfigError(f"{name} must be <= {hi}, got {value!r}")


def check_rgb(name: str, value: tuple[float, ...], *, lo: float | None = None, hi: float | None = None,
              lo_open: bool = False) -> None:
    """Raise ConfigError unless ``value`` is three finite numbers (R, G, B), each as :func:`check_finite` asks."""
    if not isinstance(value, tuple) or len(value) != 3:
        raise ConfigError(f"{name} must be three numbers (R, G, B), got {value!r}")
    for c, v in zip("RGB", value, strict=True):
        check_finite(f"{name}[{c}]", v, lo=lo, hi=hi, lo_open=lo_open)


def to_plain(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (tuple, list)):
        return [to_plain(v) for v in obj]
    return obj


def _convert(value: Any, hint: Any, path: str) -> Any:
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(hint)
        if value is None and type(None) in args:
            return None
        (inner,) = [a for a in args if a is not type(None)]
        return _convert(value, inner, path)
    if dataclasses.is_dataclass(hint):
        if not isinstance(value, dict):
            raise ConfigError(f"{path} must be a table, got {value!r}")
        return from_plain(hint, value, path)
    if origin is tuple:
        args = typing.get_args(hint)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{path} must be an array, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(v, args[0], f"{path}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{path} must have {len(args)} elements, got {len(value)}")
        return tuple(_convert(v, a, f"{path}[{i}]") for i, (v, a) in enumerate(zip(value, args, strict=True)))
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{path} must be a number, got {value!r}")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{path} must be an integer, got {value!r}")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path} must be true or false, got {value!r}")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path} must be a string, got {value!r}")
        return value
    raise ConfigError(f"{path}: cannot convert {value!r} to {hint!r}")  # pragma: no cover


def from_plain(cls: Any, data: dict[str, Any], path: str) -> Any:
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"{path}: unknown key(s) {unknown}; known keys are {sorted(names)}")
    kwargs = {k: _convert(v, hints[k], f"{path}.{k}") for k, v in data.items()}
    try:
        return cls(**kwargs)
    except TypeError as err:
        raise ConfigError(f"{path}: {err}") from None


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ConfigError(f"cannot write the non-finite number {v!r} to TOML")
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise ConfigError(f"cannot write {v!r} to TOML")  # pragma: no cover


def _is_table_array(v: Any) -> bool:
    return isinstance(v, list) and len(v) > 0 and all(isinstance(x, dict) for x in v)


def emit_toml_table(d: dict[str, Any], prefix: str, lines: list[str]) -> None:
    for k, v in d.items():
        if v is None or isinstance(v, dict) or _is_table_array(v):
            continue
        lines.append(f"{k} = {_toml_value(v)}")
    for k, v in d.items():
        if isinstance(v, dict):
            lines.append(f"\n[{prefix}{k}]")
            emit_toml_table(v, f"{prefix}{k}.", lines)
    for k, v in d.items():
        if _is_table_array(v):
            for item in v:
                lines.append(f"\n[[{prefix}{k}]]")
                emit_toml_table(item, f"{prefix}{k}.", lines)
