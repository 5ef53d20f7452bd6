"""Frozen config dataclasses to and from JSON, dotted command-line overrides, and a CLI runner.

Generic over any tree of frozen dataclasses (nested dataclasses as fields) validated in
``__post_init__`` by raising ``ValueError``. Field types understood: ``int``, ``float``, ``bool``,
``str``, ``enum.Enum`` subclasses, ``typing.Literal``, unions (``X | None`` and e.g.
``int | bool``), ``tuple[X, ...]`` and fixed ``tuple[X, Y, Z]`` (nested too, elements may be
dataclasses), nested dataclasses and ``typing.Any``. Fields declared with ``init=False`` are
derived and left out everywhere.

Serialisation rules (``to_dict``, inverted exactly by ``from_dict``):
  - a dataclass becomes a dict of its ``init`` fields, in declaration order;
  - an enum member becomes its ``.value`` if that is a ``str``, else its ``.name.lower()``
    (``Target.FORCE = "force"`` -> ``"force"``; ``Task.DRESSING = 0`` -> ``"dressing"``);
  - a tuple becomes a list; ``None``, bools, ints, strs stay as they are;
  - a value in a field typed ``float`` becomes a ``float`` (so ``1`` and ``1.0`` hash alike);
    NumPy scalars become Python scalars.

Command-line values (``apply_overrides``), parsed by the field's annotated type:
  - ``int``: ``int(text)`` (``1.5`` and ``1e3`` are rejected); ``float``: ``float(text)``;
  - ``bool``: ``true/false``, ``1/0``, ``yes/no``, ``on/off`` (any case);
  - enums and literals: by value or by name, any case (``task=bathing``, ``task=1``);
  - ``X | None``: ``none`` or ``null`` (any case) gives ``None``, else ``X``; other unions
    try their members in declaration order;
  - tuples: comma separated (``64,32``; an empty value is the empty tuple), or a JSON or Python
    literal (``[[0.1, 0.2], [0.3, 0.4]]``), which nested tuples and dataclass elements need;
  - a dataclass-typed field: a JSON object (missing fields take their defaults), or ``none``
    where it is optional. Setting a field below an optional dataclass that is ``None`` first
    builds that dataclass from its defaults.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import difflib
import enum
import functools
import hashlib
import inspect
import json
import re
import sys
import textwrap
import types
import typing
from collections.abc import Callable, Mapping, Sequence
from typing import Any

#: Hex digits of sha256 kept by ``config_hash`` (64 bits: collisions are not a concern).
HASH_LENGTH = 16
#: Exit status for bad command-line input (argparse uses the same) and for Ctrl-C (128 + SIGINT).
USAGE_EXIT_CODE = 2
INTERRUPT_EXIT_CODE = 130
#: Words for True / False / None on the command line (compared lower-cased).
TRUE_WORDS = ("true", "1", "yes", "on")
FALSE_WORDS = ("false", "0", "no", "off")
NONE_WORDS = ("none", "null")
#: difflib similarity below which a name is not offered as "did you mean".
SUGGESTION_CUTOFF = 0.6
#: Width the ``--help`` field docs are wrapped to.
HELP_WIDTH = 88

_INVALID = object()  # a value that failed to decode; its error is already recorded


class ConfigError(ValueError):
    """One or more invalid config values; ``errors`` holds one message per problem.

    ``str`` joins them with newlines; ``run_cli`` prints each as an ``error:`` line.
    """

    def __init__(self, errors: str | Sequence[str]):
        self.errors = [errors] if isinstance(errors, str) else list(errors)
        super().__init__(self.errors)

    def __str__(self) -> str:
        return "\n".join(self.errors)


# ----------------------------------------------------------------------------------------------
# Types
# ----------------------------------------------------------------------------------------------


@functools.cache
def _init_fields(cls: type) -> dict[str, Any]:
    """{name: resolved type} of the ``init`` fields of dataclass ``cls``, in declaration order."""
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls) if f.init}


def _is_dataclass_type(tp: Any) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def _is_union(tp: Any) -> bool:
    return typing.get_origin(tp) in (typing.Union, types.UnionType)


def _split_optional(tp: Any) -> tuple[list[Any], bool]:
    """(the non-None members of ``tp``, whether None is allowed)."""
    if _is_union(tp):
        members = typing.get_args(tp)
        return [m for m in members if m is not type(None)], type(None) in members
    if tp is type(None):
        return [], True
    return [tp], False


def _dataclass_of(tp: Any) -> type | None:
    """The dataclass ``tp`` or ``tp | None`` names, else None."""
    members, _ = _split_optional(tp)
    if len(members) == 1 and _is_dataclass_type(members[0]):
        return members[0]
    return None


def _tuple_items(tp: Any) -> tuple[Any, ...] | None:
    """Element types of a tuple type: ``(X, ...)`` for variadic, ``(A, B)`` for fixed; else None."""
    if tp is tuple:
        return (Any, ...)
    if typing.get_origin(tp) is tuple:
        return typing.get_args(tp) or (Any, ...)
    return None


def _tuple_item_type(items: tuple[Any, ...], index: int) -> Any:
    return items[0] if len(items) == 2 and items[1] is Ellipsis else items[index]


def _choices(tp: Any) -> list[str] | None:
    """The accepted spellings (canonical form) of an enum or Literal type, else None."""
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        return [_encode_enum(member) for member in tp]
    if typing.get_origin(tp) is typing.Literal:
        return [str(arg) for arg in typing.get_args(tp)]
    return None


def type_name(tp: Any) -> str:
    """A short readable name of a field type: ``float``, ``tuple[int, ...]``, ``{force,contact}``."""
    choices = _choices(tp)
    if choices is not None:
        return "{" + ",".join(choices) + "}"
    if _is_union(tp):
        members, optional = _split_optional(tp)
        return " | ".join([type_name(m) for m in members] + (["None"] if optional else []))
    items = _tuple_items(tp)
    if items is not None:
        return "tuple[" + ", ".join("..." if i is Ellipsis else type_name(i) for i in items) + "]"
    if tp is Any:
        return "Any"
    if isinstance(tp, type):
        return tp.__name__
    return str(tp).replace("typing.", "")


# ----------------------------------------------------------------------------------------------
# Serialisation
# ----------------------------------------------------------------------------------------------


def _encode_enum(member: enum.Enum) -> str:
    return member.value if isinstance(member.value, str) else member.name.lower()


def _encode(value: Any, tp: Any, path: str) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        fields = _init_fields(type(value))
        return {
            name: _encode(getattr(value, name), field_tp, _join(path, name))
            for name, field_tp in fields.items()
        }
    if isinstance(value, enum.Enum):
        return _encode_enum(value)
    members = _split_optional(tp)[0]
    if isinstance(value, (tuple, list)):
        items = next((_tuple_items(m) for m in members if _tuple_items(m) is not None), None)
        out = []
        for i, item in enumerate(value):
            item_tp = Any
            if items is not None and (items[-1] is Ellipsis or i < len(items)):
                item_tp = _tuple_item_type(items, i)
            out.append(_encode(item, item_tp, f"{path}[{i}]"))
        return out
    if isinstance(value, Mapping):
        return {str(k): _encode(v, Any, f"{path}[{k!r}]") for k, v in value.items()}
    if hasattr(value, "item") and hasattr(value, "dtype") and getattr(value, "ndim", None) == 0:
        value = value.item()  # a NumPy scalar
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, int):
        return float(value) if float in members and int not in members else value
    if isinstance(value, float):
        return value
    raise TypeError(f"{path or 'config'}: a {type(value).__name__} cannot be serialised to JSON")


def to_dict(config: Any) -> dict[str, Any]:
    """The JSON-ready dict of a config dataclass (rules in the module docstring)."""
    if not (dataclasses.is_dataclass(config) and not isinstance(config, type)):
        raise TypeError(f"to_dict needs a dataclass instance, got {type(config).__name__}")
    return _encode(config, type(config), "")


def config_hash(config: Any) -> str:
    """The first ``HASH_LENGTH`` hex digits of sha256 over the canonical JSON of ``to_dict``.

    Canonical: sorted keys, no whitespace, ASCII; equal configs hash equal in any process.
    """
    text = json.dumps(to_dict(config), sort_keys=True, separators=(",", ":"), ensure_ascii=True)
    return hashlib.sha256(text.encode("ascii")).hexdigest()[:HASH_LENGTH]


def _join(prefix: str, name: str) -> str:
    return f"{prefix}.{name}" if prefix else name


def _suggest(name: str, candidates: Sequence[str]) -> str:
    """"; did you mean ...?" with the closest match to ``name``, else "; valid keys: ..."."""
    matches = difflib.get_close_matches(name, list(candidates), n=1, cutoff=SUGGESTION_CUTOFF)
    if matches:
        return f"; did you mean {matches[0]}?"
    return "; valid keys: " + ", ".join(candidates)


def _decode_choice(tp: Any, data: Any) -> Any:
    """The enum member or Literal value ``data`` names (value or name, any case), else _INVALID."""
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        if isinstance(data, tp):
            return data
        if isinstance(data, bool):
            return _INVALID
        for member in tp:  # exact value first: IntEnum 1, or a str value
            if type(member.value) is type(data) and member.value == data:
                return member
        if isinstance(data, str):
            key = data.strip().lower()
            for member in tp:
                if key in (_encode_enum(member).lower(), str(member.value).lower()):
                    return member
            for member in tp:
                if key == member.name.lower():
                    return member
        return _INVALID
    for arg in typing.get_args(tp):  # Literal
        if type(arg) is type(data) and arg == data:
            return arg
    if isinstance(data, str):
        for arg in typing.get_args(tp):
            if str(arg).lower() == data.strip().lower():
                return arg
    return _INVALID


def _describe_value(data: Any) -> str:
    text = repr(data)
    return text if len(text) <= 60 else text[:57] + "..."


def _decode(tp: Any, data: Any, path: str, errors: list[str]) -> Any:
    """``data`` (JSON-like) converted to type ``tp``; on failure appends to ``errors``."""
    label = path or "config"
    if tp is Any:
        return data
    if _is_union(tp) or tp is type(None):
        members, optional = _split_optional(tp)
        if data is None:
            if optional:
                return None
            errors.append(f"{label}: expected {type_name(tp)}, got None")
            return _INVALID
        for member in members:
            trial: list[str] = []
            value = _decode(member, data, path, trial)
            if not trial:
                return value
            if len(members) == 1 and not _is_scalar_type(member):
                errors.extend(trial)  # structural detail (tuple length, a nested field) helps
                return _INVALID
        errors.append(f"{label}: expected {type_name(tp)}, got {_describe_value(data)}")
        return _INVALID
    if _is_dataclass_type(tp):
        if isinstance(data, tp):
            return data
        if not isinstance(data, Mapping):
            errors.append(f"{label}: expected a {tp.__name__} object, got {_describe_value(data)}")
            return _INVALID
        return _decode_dataclass(tp, data, path, errors)
    choices = _choices(tp)
    if choices is not None:
        value = _decode_choice(tp, data)
        if value is _INVALID:
            errors.append(f"{label}: expected one of {', '.join(choices)}, got {_describe_value(data)}")
        return value
    items = _tuple_items(tp)
    if items is not None:
        if not isinstance(data, (list, tuple)):
            errors.append(f"{label}: expected {type_name(tp)}, got {_describe_value(data)}")
            return _INVALID
        variadic = len(items) == 2 and items[1] is Ellipsis
        if not variadic and len(data) != len(items):
            errors.append(f"{label}: expected {len(items)} values ({type_name(tp)}), got {len(data)}")
            return _INVALID
        count = len(errors)
        values = tuple(
            _decode(_tuple_item_type(items, i), item, f"{label}[{i}]", errors) for i, item in enumerate(data)
        )
        return _INVALID if len(errors) > count else values
    if tp is bool:
        if isinstance(data, bool):
            return data
    elif tp is int:
        if isinstance(data, int) and not isinstance(data, bool):
            return data
    elif tp is float:
        if isinstance(data, (int, float)) and not isinstance(data, bool):
            return float(data)
    elif tp is str:
        if isinstance(data, str):
            return data
    elif isinstance(tp, type):
        if isinstance(data, tp):
            return data
    else:
        errors.append(f"{label}: unsupported field type {type_name(tp)}")
        return _INVALID
    errors.append(f"{label}: expected {type_name(tp)}, got {_describe_value(data)}")
    return _INVALID


def _decode_dataclass(cls: type, data: Mapping, path: str, errors: list[str]) -> Any:
    fields = _init_fields(cls)
    count = len(errors)
    for key in data:
        if key not in fields:
            errors.append(f"{_join(path, str(key))}: unknown key{_suggest(str(key), list(fields))}")
    kwargs = {}
    required = {f.name for f in dataclasses.fields(cls)
                if f.init and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING}
    for name, field_tp in fields.items():
        if name in data:
            kwargs[name] = _decode(field_tp, data[name], _join(path, name), errors)
        elif name in required:
            errors.append(f"{_join(path, name)}: missing (no default)")
    if len(errors) > count:
        return _INVALID
    try:
        return cls(**kwargs)
    except ValueError as error:
        errors.append(f"{path or 'config'}: {error}")
        return _INVALID


def from_dict(cls: type, data: Mapping[str, Any]) -> Any:
    """The ``cls`` config that ``to_dict`` made ``data`` from: ``from_dict(type(c), to_dict(c)) == c``.

    Missing keys take the field's default. Unknown keys, missing required fields, values of the
    wrong type and ``__post_init__`` failures are all collected into one ``ConfigError``.
    """
    if not _is_dataclass_type(cls):
        raise TypeError(f"from_dict needs a dataclass type, got {cls!r}")
    errors: list[str] = []
    if not isinstance(data, Mapping):
        raise ConfigError([f"config: expected a {cls.__name__} object, got {_describe_value(data)}"])
    value = _decode_dataclass(cls, data, "", errors)
    if errors:
        raise ConfigError(errors)
    return value


# ----------------------------------------------------------------------------------------------
# Field docs
# ----------------------------------------------------------------------------------------------

_ENTRY = re.compile(r"^(?P<names>[A-Za-z_]\w*(?:\s*,\s*[A-Za-z_]\w*)*)\s*(?:\([^)]*\))?\s*:\s*(?P<doc>.*)$")
# "fx, fy: focal lengths [px]. cx, cy: principal point [px]" documents four fields on one line.
_INLINE_ENTRY = re.compile(r"(?<=\.)\s+(?P<names>[A-Za-z_]\w*(?:\s*,\s*[A-Za-z_]\w*)*)\s*:\s+")


def _parse_attributes(doc: str, field_names: set[str]) -> dict[str, str]:
    """{field name: description} from the Google-style ``Attributes:`` section of ``doc``."""
    lines = inspect.cleandoc(doc).splitlines()
    try:
        start = next(i for i, line in enumerate(lines) if line.strip() == "Attributes:")
    except StopIteration:
        return {}
    header_indent = len(lines[start]) - len(lines[start].lstrip())
    entries: list[tuple[list[str], list[str]]] = []
    entry_indent = None
    for line in lines[start + 1:]:
        if not line.strip():
            continue
        indent = len(line) - len(line.lstrip())
        if indent <= header_indent:
            break
        if entry_indent is None:
            entry_indent = indent
        match = _ENTRY.match(line.strip()) if indent == entry_indent else None
        if match:
            names = [n.strip() for n in match["names"].split(",")]
            entries.append((names, [match["doc"].strip()]))
        elif entries:
            entries[-1][1].append(line.strip())
    docs: dict[str, str] = {}
    for names, parts in entries:
        text = " ".join(p for p in parts if p)
        pieces = [(names, text)]
        while True:  # split off inline entries whose names are all fields of this class
            names_now, text_now = pieces[-1]
            inline = next((m for m in _INLINE_ENTRY.finditer(text_now)
                           if all(n.strip() in field_names for n in m["names"].split(","))), None)
            if inline is None:
                break
            pieces[-1] = (names_now, text_now[:inline.start()].strip())
            pieces.append(([n.strip() for n in inline["names"].split(",")], text_now[inline.end():].strip()))
        for piece_names, piece_text in pieces:
            for name in piece_names:
                docs.setdefault(name, piece_text)
    return docs


@functools.cache
def _field_docs(cls: type) -> dict[str, str]:
    names = set(_init_fields(cls))
    docs: dict[str, str] = {}
    for klass in cls.__mro__:  # a subclass's docstring wins over its bases'
        if klass.__dict__.get("__doc__") and dataclasses.is_dataclass(klass):
            for name, text in _parse_attributes(klass.__doc__, names).items():
                docs.setdefault(name, text)
    return docs


def describe(cls: type) -> list[tuple[str, str, str]]:
    """(dotted path, type name, doc) of every field ``apply_overrides`` can set, depth first.

    Leaves are fields that are not dataclasses; a dataclass field is recursed into, and is
    listed itself too where it is optional (it can be set to ``none``).
    """
    out: list[tuple[str, str, str]] = []

    def walk(klass: type, prefix: str) -> None:
        docs = _field_docs(klass)
        for name, tp in _init_fields(klass).items():
            path = _join(prefix, name)
            sub = _dataclass_of(tp)
            if sub is None or _split_optional(tp)[1]:
                out.append((path, type_name(tp), docs.get(name, "")))
            if sub is not None:
                walk(sub, path)

    walk(cls, "")
    return out


def _paths(cls: type) -> list[str]:
    """Every settable dotted path, sections (nested dataclass fields) included."""
    out: list[str] = []

    def walk(klass: type, prefix: str) -> None:
        for name, tp in _init_fields(klass).items():
            path = _join(prefix, name)
            out.append(path)
            sub = _dataclass_of(tp)
            if sub is not None:
                walk(sub, path)

    walk(cls, "")
    return out


# ----------------------------------------------------------------------------------------------
# Overrides
# ----------------------------------------------------------------------------------------------


def _literal(text: str) -> Any:
    """A JSON value, else a Python literal; raises ValueError."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        pass
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError, TypeError, MemoryError, RecursionError) as error:
        raise ValueError(f"cannot read {text!r} as a JSON or Python literal") from error


def _is_scalar_type(tp: Any) -> bool:
    members, _ = _split_optional(tp)
    return all(_tuple_items(m) is None and not _is_dataclass_type(m) for m in members)


def _parse(tp: Any, text: str, path: str, errors: list[str]) -> Any:
    """Command-line ``text`` converted to type ``tp``; on failure appends to ``errors``."""
    stripped = text.strip()
    if _is_union(tp) or tp is type(None):
        members, optional = _split_optional(tp)
        if optional and stripped.lower() in NONE_WORDS:
            return None
        for member in members:
            trial: list[str] = []
            value = _parse(member, text, path, trial)
            if not trial:
                return value
            if len(members) == 1 and not _is_scalar_type(member):
                errors.extend(trial)  # structural detail (tuple length, a nested field) helps
                return _INVALID
        errors.append(f"{path}: expected {type_name(tp)}, got {text!r}")
        return _INVALID
    if tp is Any or tp is str:
        return text
    if tp is bool:
        if stripped.lower() in TRUE_WORDS:
            return True
        if stripped.lower() in FALSE_WORDS:
            return False
        errors.append(f"{path}: expected bool (true/false, 1/0, yes/no), got {text!r}")
        return _INVALID
    if tp is int:
        try:
            return int(stripped)
        except ValueError:
            errors.append(f"{path}: expected int, got {text!r}")
            return _INVALID
    if tp is float:
        try:
            return float(stripped)
        except ValueError:
            errors.append(f"{path}: expected float, got {text!r}")
            return _INVALID
    if _choices(tp) is not None:
        value = _decode_choice(tp, stripped)
        if value is _INVALID:
            errors.append(f"{path}: expected one of {', '.join(_choices(tp))}, got {text!r}")
        return value
    items = _tuple_items(tp)
    if items is not None and not stripped.startswith(("[", "(")):
        item_types = [i for i in items if i is not Ellipsis]
        if not all(_is_scalar_type(i) for i in item_types):
            errors.append(f"{path}: expected {type_name(tp)} as a literal, e.g. [[1, 2], [3, 4]], "
                          f"got {text!r}")
            return _INVALID
        pieces = [p for p in stripped.split(",")] if stripped else []
        variadic = len(items) == 2 and items[1] is Ellipsis
        if not variadic and len(pieces) != len(items):
            errors.append(f"{path}: expected {len(items)} comma-separated values ({type_name(tp)}), "
                          f"got {len(pieces)} in {text!r}")
            return _INVALID
        count = len(errors)
        values = tuple(_parse(_tuple_item_type(items, i), piece, f"{path}[{i}]", errors)
                       for i, piece in enumerate(pieces))
        return _INVALID if len(errors) > count else values
    if items is not None or _is_dataclass_type(tp):
        try:
            data = _literal(stripped)
        except ValueError as error:
            errors.append(f"{path}: {error} ({type_name(tp)})")
            return _INVALID
        return _decode(tp, data, path, errors)
    errors.append(f"{path}: fields of type {type_name(tp)} cannot be set from the command line")
    return _INVALID


@dataclasses.dataclass
class _Node:
    """Overrides below one dataclass: leaf values by field name and child nodes."""

    values: dict[str, Any] = dataclasses.field(default_factory=dict)
    children: dict[str, _Node] = dataclasses.field(default_factory=dict)
    keys: list[str] = dataclasses.field(default_factory=list)  # flags set at or below this node


def _resolve(config: Any, path: str, all_paths: list[str]) -> tuple[Any, str | None]:
    """(the field type at dotted ``path`` of ``config``, None), or (None, error message)."""
    cls = type(config)
    segments = path.split(".")
    for i, segment in enumerate(segments):
        fields = _init_fields(cls)
        prefix = ".".join(segments[:i])
        if segment not in fields:
            same_depth = [p for p in all_paths if p.count(".") == path.count(".")]
            matches = difflib.get_close_matches(path, same_depth, n=1, cutoff=SUGGESTION_CUTOFF)
            if matches:
                hint = f"did you mean {matches[0]}?"
            else:
                hint = f"{prefix or 'the config'} has " + ", ".join(fields)
            return None, f"{path}: unknown config option; {hint}"
        tp = fields[segment]
        if i == len(segments) - 1:
            return tp, None
        sub = _dataclass_of(tp)
        if sub is None:
            return None, f"{path}: {_join(prefix, segment)} is a {type_name(tp)}, not a config section"
        cls = sub
    raise AssertionError("unreachable")


def _rebuild(obj: Any, cls: type, node: _Node, prefix: str, errors: list[str]) -> Any:
    """``obj`` (of dataclass ``cls``, or None) with ``node``'s overrides; _INVALID on failure."""
    if obj is None:
        try:
            obj = cls()
        except (TypeError, ValueError):
            errors.append(f"{', '.join(node.keys)}: {prefix} is none and {cls.__name__} has no default; "
                          f"set {prefix} whole (a JSON object)")
            return _INVALID
    changes = dict(node.values)
    keys = [_join(prefix, name) for name in node.values]
    failed = False
    for name, child in node.children.items():
        sub = _dataclass_of(_init_fields(type(obj))[name])
        current = getattr(obj, name)
        value = _rebuild(current, type(current) if current is not None else sub, child,
                         _join(prefix, name), errors)
        if value is _INVALID:
            failed = True
        else:
            changes[name] = value
            keys.extend(child.keys)
    if not changes:
        return _INVALID if failed else obj
    # Still validated when a child failed (with that child unchanged), so that this level's
    # own errors are reported in the same run; a cross-field check then sees the old child.
    try:
        result = dataclasses.replace(obj, **changes)
    except ValueError as error:
        errors.append(f"{', '.join(keys)}: {error}")
        return _INVALID
    return _INVALID if failed else result


def apply_overrides(config: Any, overrides: Sequence[str]) -> Any:
    """``config`` with each ``dotted.path=value`` override applied (values parsed by field type).

    A later override of the same path wins. Every problem (not ``key=value``, unknown path with
    a "did you mean", unparsable value naming the expected type, a ``ValueError`` from a
    ``__post_init__`` while rebuilding each level with ``dataclasses.replace``) is collected and
    raised as one ``ConfigError`` whose messages each start with the flag(s) involved.
    """
    if not (dataclasses.is_dataclass(config) and not isinstance(config, type)):
        raise TypeError(f"apply_overrides needs a dataclass instance, got {type(config).__name__}")
    errors: list[str] = []
    all_paths = _paths(type(config))
    parsed: dict[str, Any] = {}
    for override in overrides:
        key, sep, text = override.partition("=")
        key = key.strip()
        if not sep or not key:
            errors.append(f"{override!r}: expected key=value, e.g. train.learning_rate=3e-4")
            continue
        tp, problem = _resolve(config, key, all_paths)
        if problem:
            errors.append(problem)
            continue
        value = _parse(tp, text, key, errors)
        if value is not _INVALID:
            parsed.pop(key, None)
            parsed[key] = value

    root = _Node()
    keys = list(parsed)
    for key in keys:
        conflict = next((k for k in keys if k != key and k.startswith(key + ".")), None)
        if conflict:
            errors.append(f"{key}, {conflict}: set either a section or fields inside it, not both")
            continue
        *parents, leaf = key.split(".")
        node = root
        node.keys.append(key)
        for segment in parents:
            node = node.children.setdefault(segment, _Node())
            node.keys.append(key)
        node.values[leaf] = parsed[key]
    result = _rebuild(config, type(config), root, "", errors)
    if errors:
        raise ConfigError(errors)
    return result


# ----------------------------------------------------------------------------------------------
# Command line
# ----------------------------------------------------------------------------------------------


def _format_default(value: Any, tp: Any) -> str:
    """A config value written the way the command line takes it."""
    data = _encode(value, tp, "")
    if data is None:
        return "none"
    if isinstance(data, bool):
        return "true" if data else "false"
    if isinstance(data, list) and all(isinstance(d, (int, float, str)) and not isinstance(d, bool) for d in data):
        return ",".join(str(d) for d in data)
    if isinstance(data, (list, dict)):
        return json.dumps(data)
    return str(data)


def _lookup(config: Any, path: str) -> tuple[Any, Any] | None:
    """(value, field type) at dotted ``path`` of ``config``; None below a section that is None."""
    value, tp = config, None
    for segment in path.split("."):
        if value is None:
            return None
        tp = _init_fields(type(value))[segment]
        value = getattr(value, segment)
    return value, tp


def options_help(config_cls: type, defaults: Any = None) -> str:
    """The ``--help`` text listing every field of ``describe(config_cls)``: path, type, default, doc."""
    if defaults is None:
        try:
            defaults = config_cls()
        except (TypeError, ValueError):  # required fields or defaults that do not validate
            defaults = None
    lines = ["config options (overrides as dotted.path=value):"]
    for path, tname, doc in describe(config_cls):
        head = f"  {path}: {tname}"
        found = _lookup(defaults, path) if defaults is not None else None
        if found is not None:
            head += f" = {_format_default(*found)}"
        lines.append(head)
        if doc:
            lines.extend(textwrap.wrap(doc, HELP_WIDTH, initial_indent=" " * 6, subsequent_indent=" " * 6))
    return "\n".join(lines)


def add_override_argument(parser: argparse.ArgumentParser, config_cls: type, defaults: Any = None) -> None:
    """Add positional ``overrides`` (``key=value`` strings) and list every field in the epilog.

    ``defaults``: the config whose values ``--help`` shows (default: ``config_cls()`` where that
    constructs). Sets ``parser.formatter_class`` to ``argparse.RawDescriptionHelpFormatter``.
    """
    parser.add_argument(
        "overrides", nargs="*", default=[], metavar="key=value",
        help="config overrides, e.g. train.learning_rate=3e-4 (every option is listed below)",
    )
    text = options_help(config_cls, defaults)
    parser.epilog = f"{parser.epilog}\n\n{text}" if parser.epilog else text
    parser.formatter_class = argparse.RawDescriptionHelpFormatter


def _print_error(message: str) -> None:
    lines = message.splitlines() or [""]
    print(f"error: {lines[0]}", file=sys.stderr)
    for line in lines[1:]:
        print(f"  {line}", file=sys.stderr)


def run_cli(
    main: Callable[[argparse.Namespace], int | None],
    parser: argparse.ArgumentParser,
    argv: Sequence[str] | None = None,
    user_errors: tuple[type[BaseException], ...] = (),
) -> int:
    """Parse ``argv`` (default ``sys.argv[1:]``), call ``main(args)`` and return an exit status.

    argparse's own errors return 2 (and ``--help`` 0). A ``ConfigError``, or an exception of a
    class in ``user_errors``, prints ``error: <message>`` lines to stderr with no traceback and
    returns 2; ``KeyboardInterrupt`` returns 130; any other exception propagates (a bug).
    ``main`` returning None means 0. Use as ``sys.exit(run_cli(main, parser))``.
    """
    try:
        args = parser.parse_args(argv)
    except SystemExit as exit_:
        if exit_.code is None or isinstance(exit_.code, int):
            return exit_.code or 0
        _print_error(str(exit_.code))
        return USAGE_EXIT_CODE
    try:
        status = main(args)
    except ConfigError as error:
        for message in error.errors:
            _print_error(message)
        return USAGE_EXIT_CODE
    except user_errors as error:
        _print_error(str(error) or type(error).__name__)
        return USAGE_EXIT_CODE
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return INTERRUPT_EXIT_CODE
    return 0 if status is None else int(status)
