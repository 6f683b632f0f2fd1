"""Typed configuration: dataclasses built from YAML mappings, validated, errors naming the key.

A configuration class is a plain (frozen) dataclass. Field types come from the annotations;
a field's ``metadata`` may add ``range=(lo, hi)`` (inclusive, ``None`` = open) and
``choices=(...)``. :func:`from_mapping` refuses unknown keys, wrong types and out-of-range
values with a :class:`ConfigError` whose message starts with the dotted key path, e.g.
``control.rate_hz: must be >= 1, got 0``.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from pathlib import Path
from typing import Any, Literal, Mapping, TypeVar, get_args, get_origin, get_type_hints

__all__ = ["ConfigError", "from_mapping", "to_mapping", "load_yaml"]

T = TypeVar("T")


class ConfigError(ValueError):
    """A configuration value is unknown, of the wrong type or out of range."""

    def __init__(self, key: str, message: str):
        self.key = key
        super().__init__(f"{key}: {message}" if key else message)


def _join(where: str, key: str) -> str:
    return f"{where}.{key}" if where else key


def _convert(value: Any, tp: Any, where: str) -> Any:
    origin = get_origin(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _convert(value, arg, where)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(where, f"expected {tp}, got {value!r}")
    if origin is Literal:
        if value not in get_args(tp):
            raise ConfigError(where, f"must be one of {list(get_args(tp))}, got {value!r}")
        return value
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        return from_mapping(tp, value, where)
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(where, f"expected a list, got {type(value).__name__} {value!r}")
        args = get_args(tp)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise ConfigError(where, f"expected {len(args)} values, got {len(value)}")
            items = [_convert(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args))]
        else:
            item_tp = args[0] if args else Any
            items = [_convert(v, item_tp, f"{where}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin is dict:
        if not isinstance(value, Mapping):
            raise ConfigError(where, f"expected a mapping, got {type(value).__name__}")
        kt, vt = get_args(tp) or (Any, Any)
        return {_convert(k, kt, where): _convert(v, vt, _join(where, str(k))) for k, v in value.items()}
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(where, f"expected true/false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(where, f"expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(where, f"expected a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(where, f"must be finite, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(where, f"expected a string, got {value!r}")
        return value
    if tp is Path:
        if not isinstance(value, (str, Path)):
            raise ConfigError(where, f"expected a path, got {value!r}")
        return Path(value)
    if isinstance(tp, type) and isinstance(value, tp):
        return value
    raise ConfigError(where, f"unsupported type {tp} for value {value!r}")


def _check_meta(value: Any, meta: Mapping[str, Any], where: str) -> None:
    if value is None:
        return
    rng = meta.get("range")
    if rng is not None:
        lo, hi = rng
        vals = value if isinstance(value, (list, tuple)) else (value,)
        for v in vals:
            if isinstance(v, (int, float)) and not isinstance(v, bool):
                if lo is not None and v < lo:
                    raise ConfigError(where, f"must be >= {lo}, got {v}")
                if hi is not None and v > hi:
                    raise ConfigError(where, f"must be <= {hi}, got {v}")
    choices = meta.get("choices")
    if choices is not None and value not in choices:
        raise ConfigError(where, f"must be one of {list(choices)}, got {value!r}")


def _field_base(f: dataclasses.Field, base: Any) -> Any:
    """The instance a nested mapping is merged into: the parent's value, else the field's default."""
    if base is not None:
        return getattr(base, f.name)
    if dataclasses.is_dataclass(f.default) and not isinstance(f.default, type):
        return f.default
    if f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
        value = f.default_factory()  # type: ignore[misc]
        return value if dataclasses.is_dataclass(value) else None
    return None


def from_mapping(cls: type[T], data: Any, where: str = "", base: T | None = None) -> T:
    """Build and validate ``cls`` from a mapping.

    Missing keys keep their values in ``base`` (or the class defaults); a nested mapping is
    merged into the nested default instance, so ``actuator: {vesc: {controller_id: 2}}`` changes
    one field and keeps the others.
    """
    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        raise ConfigError(where, f"expected a mapping for {cls.__name__}, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(_join(where, str(unknown[0])), f"unknown key (expected one of {sorted(fields)})")
    hints = get_type_hints(cls)
    kwargs = {}
    for name, value in data.items():
        key = _join(where, name)
        tp = hints[name]
        nested_base = _field_base(fields[name], base)
        if dataclasses.is_dataclass(tp) and isinstance(value, Mapping) and nested_base is not None:
            converted = from_mapping(tp, value, key, nested_base)
        else:
            converted = _convert(value, tp, key)
        _check_meta(converted, fields[name].metadata, key)
        kwargs[name] = converted
    try:
        return dataclasses.replace(base, **kwargs) if base is not None else cls(**kwargs)
    except ConfigError:
        raise
    except (TypeError, ValueError) as exc:
        raise ConfigError(where or cls.__name__, str(exc)) from exc


def to_mapping(obj: Any) -> Any:
    """A dataclass (nested) as plain YAML/JSON-ready data."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_mapping(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_mapping(v) for v in obj]
    if isinstance(obj, dict):
        return {k: to_mapping(v) for k, v in obj.items()}
    if isinstance(obj, Path):
        return str(obj)
    return obj


def load_yaml(path: str | Path, cls: type[T]) -> T:
    """Parse a YAML file into ``cls``; syntax errors become :class:`ConfigError` too."""
    import yaml

    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except OSError as exc:
        raise ConfigError("", f"{path}: cannot read ({exc.strerror or exc})") from exc
    except yaml.YAMLError as exc:
        raise ConfigError("", f"{path}: not valid YAML ({exc})") from exc
    return from_mapping(cls, data)

