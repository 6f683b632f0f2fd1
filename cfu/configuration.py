"""Typed configuration: dataclasses built from YAML mappings, validated, errors naming the key.

A configuration class is a plain (frozen) dataclass. Field types come from the annotations;
a field's ``metadata`` may add ``range=(lo, hi)`` (inclusive, ``None`` = open),
``choices=(...)`` and ``allow_nonfinite=True`` (a float field that may be ``.inf``/``.nan``;
every other float must be finite). :func:`from_mapping` refuses unknown keys, wrong types
(``true`` is not a number, ``1`` is not a boolean) and out-of-range values with a
:class:`ConfigError` whose message starts with the dotted key path, e.g.
``control.rate_hz: must be >= 1, got 0``.

:func:`load_yaml` reads a file strictly before any of that: at most :data:`MAX_CONFIG_BYTES`,
safe tags only, no duplicated keys, no anchors/aliases (they can expand a small file into a huge
structure), no nesting deeper than :data:`MAX_NESTING_DEPTH`, and not empty. Its errors also
name the file: ``/etc/cfu-onboard/robot.yaml: safety.deadman_timeout_s: duplicate key ...``.
"""

from __future__ import annotations

import dataclasses
import math
import re
import types
import typing
from collections.abc import Hashable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, TypeVar, get_args, get_origin, get_type_hints

import yaml

__all__ = ["ConfigError", "MAX_CONFIG_BYTES", "MAX_NESTING_DEPTH", "from_mapping", "to_mapping", "read_yaml", "load_yaml"]

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

T = TypeVar("T", bound="DataclassInstance")

# A robot configuration is a few kB. The pure-Python YAML parser needs ~3 s per 256 KiB of
# worst-case input (a 28 MB file took 200 s and 854 MB), so anything larger is refused unread.
MAX_CONFIG_BYTES = 256 * 1024
# Real configurations nest 5 levels; the parser recurses per level and would overflow the stack.
MAX_NESTING_DEPTH = 32


class ConfigError(ValueError):
    """A configuration value is unknown, of the wrong type or out of range, or its file is unusable.

    ``key`` is the dotted key path (``""`` when the problem is the file as a whole), ``message``
    what is wrong, ``path`` the file when the configuration came from one.
    """

    def __init__(self, key: str, message: str, path: str | Path | None = None):
        self.key = key
        self.message = message
        self.path = None if path is None else Path(path)
        super().__init__(": ".join(part for part in (str(path or ""), key, message) if part))

    @property
    def detail(self) -> str:
        """The message without the file: ``key: message``."""
        return f"{self.key}: {self.message}" if self.key else self.message

    def in_file(self, path: str | Path | None) -> ConfigError:
        """The same error, naming ``path``."""
        return ConfigError(self.key, self.message, path)


def _join(where: str, key: str) -> str:
    return f"{where}.{key}" if where else key


# YAML 1.1 (PyYAML) reads 1e-3 as a string: a float needs a dot (1.0e-3).
_DOTLESS_EXPONENT = re.compile(r"[-+]?[0-9]+[eE][-+]?[0-9]+")


def _number_hint(value: Any) -> str:
    if isinstance(value, str) and _DOTLESS_EXPONENT.fullmatch(value.strip()):
        mantissa, exponent = re.split("[eE]", value.strip())
        return f" (YAML reads {value} as text: write {mantissa}.0e{exponent})"
    return ""


def _is_one_of(value: Any, options: typing.Iterable[Any]) -> bool:
    """``value in options``, except that ``True``, ``1`` and ``1.0`` do not match each other."""
    return any(type(value) is type(option) and value == option for option in options)


def _convert(value: Any, tp: Any, where: str, finite: bool = True) -> Any:
    """``value`` checked against (and, for numbers and paths, converted to) type ``tp``.

    ``finite=False`` lets float values be ``inf`` or ``nan`` (the field's ``allow_nonfinite``).
    """
    origin = get_origin(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        options = [arg for arg in args if arg is not type(None)]
        if len(options) == 1:  # Optional[X]: X's own error names the element that is wrong
            return _convert(value, options[0], where, finite)
        for arg in options:
            try:
                return _convert(value, arg, where, finite)
            except ConfigError:
                pass
        raise ConfigError(where, f"expected {tp}, got {value!r}")
    if origin is Literal:
        if not _is_one_of(value, get_args(tp)):
            raise ConfigError(where, f"must be one of {list(get_args(tp))}, got {value!r}")
        return value
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):  # a dataclass type (a hint is never an instance)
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
            items = [_convert(v, a, f"{where}[{i}]", finite) for i, (v, a) in enumerate(zip(value, args))]
        else:
            item_tp = args[0] if args else Any
            items = [_convert(v, item_tp, f"{where}[{i}]", finite) for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin is dict:
        if not isinstance(value, Mapping):
            raise ConfigError(where, f"expected a mapping, got {type(value).__name__}")
        kt, vt = get_args(tp) or (Any, Any)
        return {_convert(k, kt, where, finite): _convert(v, vt, _join(where, str(k)), finite) for k, v in value.items()}
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(where, f"expected true/false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(where, f"expected an integer, got {value!r}{_number_hint(value)}")
        return value
    if tp is float:
        return _to_float(value, where, finite)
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


def _to_float(value: Any, where: str, finite: bool) -> float:
    """A YAML int or float as a float; ``true`` is refused, and ``inf``/``nan`` unless not ``finite``."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(where, f"expected a number, got {value!r}{_number_hint(value)}")
    try:
        number = float(value)
    except OverflowError:
        raise ConfigError(where, "must be finite, got an integer too large for a float") from None
    if finite and not math.isfinite(number):
        raise ConfigError(where, f"must be finite, got {number!r}")
    return number


def _check_meta(value: Any, meta: Mapping[str, Any], where: str) -> None:
    if value is None:
        return
    rng = meta.get("range")
    if rng is not None:
        lo, hi = rng
        vals = value if isinstance(value, (list, tuple)) else (value,)
        for v in vals:
            if isinstance(v, (int, float)) and not isinstance(v, bool):
                if math.isnan(v):  # compares false with both bounds
                    raise ConfigError(where, f"must be a number in [{lo}, {hi}], got nan")
                if lo is not None and v < lo:
                    raise ConfigError(where, f"must be >= {lo}, got {v}")
                if hi is not None and v > hi:
                    raise ConfigError(where, f"must be <= {hi}, got {v}")
    choices = meta.get("choices")
    if choices is not None and not _is_one_of(value, choices):
        raise ConfigError(where, f"must be one of {list(choices)}, got {value!r}")


def _field_base(f: dataclasses.Field, base: Any) -> Any:
    """The instance a nested mapping is merged into: the parent's value, else the field's default."""
    if base is not None:
        return getattr(base, f.name)
    if dataclasses.is_dataclass(f.default) and not isinstance(f.default, type):
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        value = f.default_factory()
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
    unknown = sorted(str(k) for k in set(data) - set(fields))
    if unknown:
        raise ConfigError(_join(where, unknown[0]), f"unknown key (expected one of {sorted(fields)})")
    hints = get_type_hints(cls)
    kwargs = {}
    for name, value in data.items():
        key = _join(where, name)
        tp = hints[name]
        meta = fields[name].metadata
        nested_base = _field_base(fields[name], base)
        if isinstance(tp, type) and dataclasses.is_dataclass(tp) and isinstance(value, Mapping) and nested_base is not None:
            converted = from_mapping(tp, value, key, nested_base)
        else:
            converted = _convert(value, tp, key, finite=not meta.get("allow_nonfinite", False))
        _check_meta(converted, meta, key)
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


# ----------------------------------------------------------------------------------------------
# Strict YAML
# ----------------------------------------------------------------------------------------------

_MERGE_TAG = "tag:yaml.org,2002:merge"


class _StrictLoader(yaml.SafeLoader):
    """PyYAML's safe loader (standard tags only) that also refuses what hides or multiplies values.

    * a key repeated in one mapping (PyYAML silently keeps the last one), at any depth;
    * aliases (``*name``): one line can stand for an arbitrarily large structure;
    * merge keys (``<<``), which need aliases and override keys silently;
    * nesting deeper than :data:`MAX_NESTING_DEPTH`.

    Errors are :class:`ConfigError` with the dotted key path where there is one.
    """

    def __init__(self, stream: bytes | str):
        super().__init__(stream)
        self._depth = 0
        self._where: dict[int, str] = {}  # id(node) -> dotted key path, set by the parent

    def compose_node(self, parent: yaml.Node | None, index: Any) -> yaml.Node:
        self._depth += 1
        try:
            if self._depth > MAX_NESTING_DEPTH:
                line = self.peek_event().start_mark.line + 1
                raise ConfigError("", f"line {line}: nested deeper than {MAX_NESTING_DEPTH} levels")
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1

    def construct_object(self, node: yaml.Node, deep: bool = False) -> Any:
        # Without aliases every node is constructed exactly once; a second time is an alias.
        if node in self.constructed_objects or node in self.recursive_objects:
            raise ConfigError(
                self._where.get(id(node), ""),
                f"YAML aliases are not allowed (this repeats the value anchored at line {node.start_mark.line + 1})",
            )
        try:
            return super().construct_object(node, deep)
        except ConfigError:
            raise
        except ValueError as exc:  # a 5000-digit integer, the date 2026-02-30
            where = self._where.get(id(node), "")
            raise ConfigError(where, f"line {node.start_mark.line + 1}: unreadable value ({exc})") from exc

    def construct_sequence(self, node: yaml.Node, deep: bool = False) -> list[Any]:
        if not isinstance(node, yaml.SequenceNode):
            raise yaml.constructor.ConstructorError(None, None, f"expected a sequence node, but found {node.id}", node.start_mark)
        where = self._where.get(id(node), "")
        items = []
        for i, child in enumerate(node.value):
            self._where[id(child)] = f"{where}[{i}]"
            items.append(self.construct_object(child, deep=deep))
        return items

    def construct_mapping(self, node: yaml.Node, deep: bool = False) -> dict[Any, Any]:
        if not isinstance(node, yaml.MappingNode):
            raise yaml.constructor.ConstructorError(None, None, f"expected a mapping node, but found {node.id}", node.start_mark)
        where = self._where.get(id(node), "")
        first_line: dict[Any, int] = {}
        mapping: dict[Any, Any] = {}
        for key_node, value_node in node.value:
            line = key_node.start_mark.line + 1
            if key_node.tag == _MERGE_TAG:
                raise ConfigError(_join(where, "<<"), f"line {line}: YAML merge keys are not allowed; write the keys out")
            key = self.construct_object(key_node, deep=True)
            if not isinstance(key, Hashable):
                raise yaml.constructor.ConstructorError(
                    "while constructing a mapping", node.start_mark, "found unhashable key", key_node.start_mark
                )
            dotted = _join(where, str(key))
            if key in first_line:
                raise ConfigError(dotted, f"duplicate key (lines {first_line[key]} and {line}); each key may appear once")
            first_line[key] = line
            self._where[id(value_node)] = dotted
            mapping[key] = self.construct_object(value_node, deep=deep)
        return mapping


def _read_capped(path: Path, limit: int) -> bytes:
    """The file's bytes, refusing it unparsed when it holds more than ``limit`` bytes."""
    try:
        with path.open("rb") as f:
            data = f.read(limit + 1)  # not stat(): a FIFO or /dev/zero reports size 0
    except OSError as exc:
        raise ConfigError("", f"cannot read ({exc.strerror or exc})", path) from exc
    if len(data) > limit:
        raise ConfigError("", f"larger than {limit} bytes (MAX_CONFIG_BYTES): not a configuration file, not parsed", path)
    return data


def read_yaml(path: str | Path, max_bytes: int = MAX_CONFIG_BYTES) -> Any:
    """Parse one YAML document strictly (see :class:`_StrictLoader`); ``None`` for an empty file.

    Every problem is a :class:`ConfigError` naming ``path``.
    """
    path = Path(path)
    data = _read_capped(path, max_bytes)
    try:
        loader = _StrictLoader(data)  # already decodes the first characters
        loader.name = str(path)  # YAML's own messages say 'in "<path>", line N'
        try:
            return loader.get_single_data()
        finally:
            loader.dispose()
    except ConfigError as exc:
        raise exc.in_file(path) from None
    except yaml.YAMLError as exc:
        raise ConfigError("", f"not valid YAML ({exc})", path) from exc


def load_yaml(path: str | Path, cls: type[T]) -> T:
    """Parse a YAML file into ``cls``; every problem is a :class:`ConfigError` naming the file.

    The file must hold a mapping with at least one key: an empty or comment-only file is refused
    rather than run on defaults.
    """
    path = Path(path)
    data = read_yaml(path)
    if data is None:
        raise ConfigError("", "empty configuration (no keys, only comments or nothing)", path)
    if not isinstance(data, Mapping):
        raise ConfigError("", f"the top level must be a mapping of keys, got {type(data).__name__} {data!r:.60}", path)
    try:
        return from_mapping(cls, data)
    except ConfigError as exc:
        raise exc.in_file(path) from None
