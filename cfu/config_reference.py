"""The configuration's reference, generated from the dataclasses themselves: every key with its
type, default, range and meaning (a Markdown table), and a JSON Schema for editors.

The dataclasses are the one source (:mod:`cfu.configuration` validates against them); the
meaning of a key is the comment above or beside its field, else its entry in the class
docstring's ``Args:``/``Attributes:`` list, else the class docstring's first line. Nothing here
is written by hand, so ``tests/test_config_reference.py`` can keep docs/config.md and
config/robot.schema.json in step with the code.
"""

from __future__ import annotations

import dataclasses
import inspect
import io
import json
import math
import re
import textwrap
import tokenize
import types
import typing
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any, Literal, get_args, get_origin, get_type_hints

__all__ = ["Row", "field_meanings", "reference_rows", "markdown_reference", "json_schema"]


@dataclass(frozen=True)
class Row:
    key: str  # dotted
    type: str
    default: str
    range: str
    meaning: str


def _is_config(tp) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


@cache
def field_meanings(cls: type) -> dict[str, str]:
    """``{field: meaning}`` from the comments of the class body (above a field, or beside it) and
    the class docstring's ``Args:``/``Attributes:`` entries."""
    out: dict[str, str] = {}
    doc = inspect.getdoc(cls) or ""
    listed = re.split(r"\n(?:Args|Attributes|Fields):\s*\n", doc, maxsplit=1)
    if len(listed) == 2:
        for m in re.finditer(r"^ {4}(\w+(?:\s*/\s*\w+)*)(?: \([^)]*\))?:\s*(.+(?:\n {8}.+)*)", listed[1], re.M):
            text = " ".join(part.strip() for part in m.group(2).splitlines())
            for name in re.split(r"\s*/\s*", m.group(1)):
                out.setdefault(name, text)
    try:
        source = textwrap.dedent(inspect.getsource(cls))
    except (OSError, TypeError):
        return out
    names = {f.name for f in dataclasses.fields(cls)}
    pending: list[str] = []
    body_indent = None
    line_of: dict[int, str] = {}
    comments: dict[int, str] = {}
    own_block: set[int] = set()  # lines of "#:" comments: they document the next field alone
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.COMMENT:
            comments[tok.start[0]] = tok.string.lstrip("#:").strip()
            if tok.string.startswith("#:"):
                own_block.add(tok.start[0])
    for i, line in enumerate(source.splitlines(), start=1):
        line_of[i] = line
    # A "#" comment block above a group of fields (no blank line between) covers the group; a "#:"
    # block (Sphinx's attribute docs) documents the field right below it only.
    shared = ""
    pending_own = False
    for i in sorted(line_of):
        line = line_of[i]
        stripped = line.strip()
        indent = len(line) - len(line.lstrip())
        if not stripped:
            pending, shared, pending_own = [], "", False
            continue
        if stripped.startswith("#") and i in comments:
            if not pending:
                pending_own = i in own_block
            pending.append(comments[i])
            continue
        key = re.match(r"(\w+)\s*:", stripped)
        if key and key.group(1) in names:
            if body_indent is None:
                body_indent = indent
            if indent == body_indent:
                above = shared
                if pending:
                    above = " ".join(pending)
                    shared = "" if pending_own else above
                own = comments.get(i, "")
                text = " ".join(t for t in (above, own) if t)
                if text:
                    out[key.group(1)] = text
        pending, pending_own = [], False
    return out


def _class_doc(cls: type) -> str:
    """The first line of the class docstring (not the signature dataclasses make up without one)."""
    doc = (inspect.getdoc(cls) or "").split("\n")[0]
    return "" if doc.startswith(cls.__name__ + "(") else doc


def _type_name(tp) -> str:
    origin, args = get_origin(tp), get_args(tp)
    if origin in (typing.Union, types.UnionType):
        return " | ".join("null" if a is type(None) else _type_name(a) for a in args)
    if origin is Literal:
        return " | ".join(json.dumps(a) for a in args)
    if origin is tuple:
        if args and args[-1] is Ellipsis:
            return f"list of {_type_name(args[0])}"
        return "[" + ", ".join(_type_name(a) for a in args) + "]"
    if origin is list:
        return f"list of {_type_name(args[0]) if args else 'any'}"
    if origin is dict:
        return "mapping"
    if _is_config(tp):
        return tp.__name__
    return {float: "number", int: "integer", bool: "boolean", str: "string", Path: "path"}.get(tp, getattr(tp, "__name__", str(tp)))


def _plain(value) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value) if f.init}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    return value


def _default_text(value) -> str:
    text = json.dumps(_plain(value), separators=(", ", ": "))
    return text if len(text) <= 60 else text[:57] + "..."


def _range_text(meta) -> str:
    parts = []
    rng = meta.get("range")
    if rng is not None:
        lo, hi = rng
        parts.append(f"[{'-inf' if lo is None else lo}, {'inf' if hi is None else hi}]")
    if meta.get("choices") is not None:
        parts.append("one of " + ", ".join(json.dumps(c) for c in meta["choices"]))
    return "; ".join(parts)


def reference_rows(cls: type, instance=None, prefix: str = "") -> list[Row]:
    """Every key of ``cls`` (nested sections flattened to dotted keys), at ``instance``'s values."""
    instance = instance if instance is not None else cls()
    hints = get_type_hints(cls)
    meanings = field_meanings(cls)
    rows = []
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        key = f"{prefix}{f.name}"
        tp, value = hints[f.name], getattr(instance, f.name)
        if _is_config(tp) and dataclasses.is_dataclass(value):
            doc = meanings.get(f.name) or _class_doc(tp)
            rows.append(Row(key, "section", "", "", doc))
            rows.extend(reference_rows(tp, value, key + "."))
            continue
        rows.append(Row(key, _type_name(tp), _default_text(value), _range_text(f.metadata), meanings.get(f.name, "")))
    return rows


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def markdown_reference(cls: type, title: str, intro: str = "") -> str:
    """The reference as a Markdown page: one table of ``key | type | default | range | meaning``."""
    lines = [f"# {title}", "", intro.strip(), "", "| key | type | default | range | meaning |", "|---|---|---|---|---|"]
    for r in reference_rows(cls):
        key = f"**{r.key}**" if r.type == "section" else f"`{r.key}`"
        default = f"`{_cell(r.default)}`" if r.default else ""
        lines.append(f"| {key} | {_cell(r.type)} | {default} | {_cell(r.range)} | {_cell(r.meaning)} |")
    return "\n".join(line for line in lines) + "\n"


def _schema_of(tp, meta=None, definitions=None) -> dict:
    meta = meta or {}
    origin, args = get_origin(tp), get_args(tp)
    if origin in (typing.Union, types.UnionType):
        return {"anyOf": [{"type": "null"} if a is type(None) else _schema_of(a, meta, definitions) for a in args]}
    if origin is Literal:
        return {"enum": list(args)}
    if _is_config(tp):
        return _object_schema(tp, definitions)
    if origin is tuple:
        if args and args[-1] is Ellipsis:
            return {"type": "array", "items": _schema_of(args[0], meta, definitions)}
        return {"type": "array", "prefixItems": [_schema_of(a, meta, definitions) for a in args], "minItems": len(args), "maxItems": len(args)}
    if origin is list:
        return {"type": "array", "items": _schema_of(args[0], meta, definitions) if args else {}}
    if origin is dict:
        return {"type": "object"}
    out: dict = {"type": {float: "number", int: "integer", bool: "boolean", str: "string", Path: "string"}.get(tp, "string")}
    rng = meta.get("range")
    if rng is not None and out["type"] in ("number", "integer"):
        if rng[0] is not None:
            out["minimum"] = rng[0]
        if rng[1] is not None:
            out["maximum"] = rng[1]
    if meta.get("choices") is not None:
        out["enum"] = list(meta["choices"])
    return out


def _object_schema(cls: type, definitions: dict | None) -> dict:
    hints = get_type_hints(cls)
    meanings = field_meanings(cls)
    props = {}
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        s = _schema_of(hints[f.name], f.metadata, definitions)
        if meanings.get(f.name):
            s = {"description": meanings[f.name], **s}
        props[f.name] = s
    doc = _class_doc(cls)
    return {"type": "object", **({"description": doc} if doc else {}), "properties": props, "additionalProperties": False}


def json_schema(cls: type, title: str) -> dict:
    """A JSON Schema (2020-12) of the YAML ``cls`` loads: types, ranges, choices, no unknown keys."""
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": title, **_object_schema(cls, None)}
