"""Configuration as data: TOML files validated into frozen dataclasses.

Nothing in a configuration file is evaluated as code. :func:`from_mapping` checks every
key against the dataclass's fields (unknown keys are rejected with the allowed ones
listed), every value's type, and the bounds/choices declared in the field's metadata::

    @dataclass(frozen=True)
    class Subjects:
        poses: int = field(default=12, metadata=spec(min=1, doc="poses in the pose data set"))

Errors are :class:`ConfigError` (an :class:`~scape_core.io.InputError`) naming the file,
the dotted key and what is allowed, so the CLI prints them as one line.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from pathlib import Path
from typing import Any

from scape_core.errors import InputError
from scape_core.validate import read_toml


class ConfigError(InputError):
    """A configuration value is unknown, of the wrong type or out of range."""


def spec(min: float | None = None, max: float | None = None, choices: tuple | None = None,
         doc: str = "", min_exclusive: bool = False) -> dict:
    """Field metadata: numeric bounds, allowed choices and a one-line description."""
    return {"min": min, "max": max, "choices": choices, "doc": doc, "min_exclusive": min_exclusive}


def _type_name(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if origin in (list, tuple):
        args = typing.get_args(tp)
        return f"list of {_type_name(args[0])}" if args else "list"
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_type_name(a) for a in typing.get_args(tp) if a is not type(None))
    return {int: "integer", float: "number", str: "string", bool: "true/false"}.get(tp, getattr(tp, "__name__", str(tp)))


def _coerce(value: Any, tp: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None and type(None) in typing.get_args(tp):
            return None
        if len(args) == 1:                      # Optional[X]: X's own error names the key
            return _coerce(value, args[0], where)
        errors = []
        for a in args:
            try:
                return _coerce(value, a, where)
            except ConfigError as exc:
                errors.append(exc)
        raise ConfigError(f"{where}: expected {_type_name(tp)}, got {type(value).__name__} {value!r}")
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a table, got {type(value).__name__}")
        return _build(tp, value, where)
    if origin in (list, tuple):
        if not isinstance(value, list):
            raise ConfigError(f"{where}: expected {_type_name(tp)}, got {type(value).__name__} {value!r}")
        (arg, *rest) = typing.get_args(tp) or (Any,)
        items = [_coerce(v, arg, f"{where}[{i}]") for i, v in enumerate(value)]
        return tuple(items)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true/false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {type(value).__name__} {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {type(value).__name__} {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {type(value).__name__} {value!r}")
        return value
    if tp is Any:
        return value
    raise TypeError(f"unsupported config type {tp!r} at {where}")


def _check(value: Any, meta: dict, where: str) -> None:
    if not meta:
        return
    vals = value if isinstance(value, tuple) else (value,)
    for v in vals:
        if v is None:
            continue
        if meta.get("choices") is not None and v not in meta["choices"]:
            raise ConfigError(f"{where}: {v!r} is not allowed; allowed: {', '.join(map(str, meta['choices']))}")
        lo, hi = meta.get("min"), meta.get("max")
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            if v != v:  # NaN
                raise ConfigError(f"{where}: NaN is not allowed")
            if lo is not None and (v < lo or (meta.get("min_exclusive") and v == lo)):
                op = ">" if meta.get("min_exclusive") else ">="
                raise ConfigError(f"{where}: {v!r} is out of range; must be {op} {lo}" + (f" and <= {hi}" if hi is not None else ""))
            if hi is not None and v > hi:
                raise ConfigError(f"{where}: {v!r} is out of range; must be <= {hi}" + (f" and >= {lo}" if lo is not None else ""))


def _build(cls: type, data: dict, where: str) -> Any:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = [k for k in data if k not in fields]
    if unknown:
        key = f"{where}.{unknown[0]}" if where else unknown[0]
        raise ConfigError(f"{key}: unknown key; allowed: {', '.join(fields)}")
    kwargs = {}
    for name, f in fields.items():
        key = f"{where}.{name}" if where else name
        if name not in data:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise ConfigError(f"{key}: required key is missing")
            continue
        value = _coerce(data[name], hints[name], key)
        _check(value, dict(f.metadata), key)
        kwargs[name] = value
    try:
        obj = cls(**kwargs)
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"{where or cls.__name__}: {exc}") from None
    validate = getattr(obj, "validate", None)
    if callable(validate):
        try:
            validate()
        except ConfigError:
            raise
        except ValueError as exc:
            raise ConfigError(f"{where or cls.__name__}: {exc}") from None
    return obj


def from_mapping(cls: type, data: dict, source: str = "<config>") -> Any:
    """Validate a plain mapping into the dataclass ``cls``; errors are prefixed by ``source``."""
    try:
        return _build(cls, data, "")
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None


def load_toml(path: str | Path, cls: type) -> Any:
    """Read a TOML file and validate it into ``cls``. Errors name the file and the key."""
    path = Path(path)
    try:
        data = read_toml(path)
    except InputError as exc:
        raise ConfigError(str(exc)) from None
    return from_mapping(cls, data, str(path))


def to_dict(obj: Any) -> Any:
    """A dataclass (nested) as plain dicts/lists, for manifests and hashing."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    return obj
