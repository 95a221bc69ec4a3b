"""Frozen, validated config dataclasses from YAML mappings.

``load_config(cls, mapping, source)`` builds a (possibly nested) frozen dataclass from a mapping,
rejecting unknown keys and wrong types with a message that names the source file and the key.
Range checks live in each dataclass's ``__post_init__`` and raise :class:`UserError` through
:func:`check_range` / :func:`check_choice`, so a bad value fails at load time.
"""

from __future__ import annotations

import dataclasses
import enum
import hashlib
import json
import types
import typing
from pathlib import Path
from typing import Any, Mapping, TypeVar

import yaml

from vo_data.errors import UserError

C = TypeVar("C")


def check_range(name: str, value: float, lo: float | None = None, hi: float | None = None,
                *, lo_open: bool = False, hi_open: bool = False) -> None:
    """Raise UserError unless lo <= value <= hi (open ends when asked)."""
    bad = False
    if lo is not None:
        bad |= value <= lo if lo_open else value < lo
    if hi is not None:
        bad |= value >= hi if hi_open else value > hi
    if bad or value != value:  # NaN fails too
        lo_s = "-inf" if lo is None else repr(lo)
        hi_s = "inf" if hi is None else repr(hi)
        lb = "(" if lo_open or lo is None else "["
        hb = ")" if hi_open or hi is None else "]"
        raise UserError(f"{name} = {value!r} is out of range; expected a value in {lb}{lo_s}, {hi_s}{hb}")


def check_choice(name: str, value: Any, choices: typing.Iterable[Any]) -> None:
    """Raise UserError unless value is one of choices."""
    choices = list(choices)
    if value not in choices:
        raise UserError(f"{name} = {value!r} is not allowed; expected one of {choices}")


def _coerce(tp: Any, value: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, Mapping):
            raise UserError(f"{where}: expected a mapping for {tp.__name__}, got {type(value).__name__}")
        return _build(tp, value, where)
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        try:
            return tp(value)
        except ValueError:
            raise UserError(f"{where} = {value!r} is not allowed; expected one of "
                            f"{[m.value for m in tp]}") from None
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(a, value, where)
            except UserError as e:
                errors.append(str(e))
        raise UserError(errors[0] if errors else f"{where}: bad value {value!r}")
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise UserError(f"{where}: expected a list, got {value!r}")
        args = typing.get_args(tp)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(args) != len(value):
                raise UserError(f"{where}: expected {len(args)} items, got {len(value)}")
            items = [_coerce(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value))]
        else:
            a = args[0] if args else Any
            items = [_coerce(a, v, f"{where}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin is dict or tp is dict:
        if not isinstance(value, Mapping):
            raise UserError(f"{where}: expected a mapping, got {value!r}")
        return dict(value)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise UserError(f"{where} = {value!r}: expected a number")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise UserError(f"{where} = {value!r}: expected an integer")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise UserError(f"{where} = {value!r}: expected true or false")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise UserError(f"{where} = {value!r}: expected a string")
        return value
    return value


def _build(cls: type[C], mapping: Mapping[str, Any], where: str) -> C:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(mapping) - set(fields))
    if unknown:
        raise UserError(f"{where}: unknown key(s) {unknown}; expected some of {sorted(fields)}")
    kwargs = {}
    for name, value in mapping.items():
        kwargs[name] = _coerce(hints[name], value, f"{where}.{name}" if where else name)
    try:
        return cls(**kwargs)
    except UserError as e:
        raise UserError(f"{where}: {e}" if where else str(e)) from None
    except TypeError as e:  # missing required keys
        raise UserError(f"{where}: {e}") from None


def load_config(cls: type[C], mapping: Mapping[str, Any] | None = None, source: str = "") -> C:
    """Build the frozen dataclass ``cls`` from ``mapping`` (None: all defaults)."""
    return _build(cls, dict(mapping or {}), source)


class _UniqueKeyLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` that refuses a mapping with a repeated key (PyYAML keeps the last one
    silently; a config that says a value twice is a mistake, not a choice)."""


def _construct_unique_mapping(loader: _UniqueKeyLoader, node: yaml.MappingNode, deep: bool = False) -> dict:
    seen: dict[Any, Any] = {}
    for key_node, _ in node.value:
        if key_node.tag == "tag:yaml.org,2002:merge":  # "<<: *anchor" merges, no key of its own
            continue
        key = loader.construct_object(key_node, deep=deep)
        try:
            first = seen.get(key)
        except TypeError:  # an unhashable key: SafeLoader reports it below
            continue
        if first is not None:
            raise yaml.constructor.ConstructorError(
                None, None, f"duplicate key {key!r} (first on line {first.line + 1}, again on line "
                f"{key_node.start_mark.line + 1}); expected each key once", key_node.start_mark)
        seen[key] = key_node.start_mark
    return yaml.SafeLoader.construct_mapping(loader, node, deep=deep)


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_unique_mapping)


def safe_load(text: str) -> Any:
    """``yaml.safe_load`` that refuses duplicate keys (raises ``yaml.YAMLError``)."""
    return yaml.load(text, Loader=_UniqueKeyLoader)  # noqa: S506 - a SafeLoader subclass


def read_yaml_mapping(path: str | Path, allow_empty: bool = False) -> dict[str, Any]:
    """The top-level mapping of a YAML config file; UserError naming the file otherwise.

    Refused, each with one line: a missing file or a folder, bytes that are not UTF-8 text (a binary
    file), invalid YAML, a key given twice in one mapping, a top level that is not a mapping, and
    an empty file (or one holding only comments / ``null``) unless ``allow_empty``: callers whose
    defaults are a long run (the paper's training) must not start it from an empty file.
    """
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: config file not found" + ("; it is a folder" if path.is_dir() else ""))
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as e:
        raise UserError(f"{path}: not a text file (byte {e.start} is not UTF-8); expected a YAML "
                        "config") from None
    except OSError as e:
        raise UserError(f"{path}: cannot read the config ({e.strerror})") from None
    try:
        data = safe_load(text)
    except yaml.YAMLError as e:
        lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
        mark = getattr(e, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        problem = getattr(e, "problem", None) or (lines[0] if lines else type(e).__name__)
        raise UserError(f"{path}: not valid YAML{where} ({problem})") from None
    if data is None:
        if not allow_empty:
            raise UserError(f"{path}: empty config (no settings); expected a mapping of settings "
                            "(an empty file would silently mean all defaults)")
        data = {}
    if not isinstance(data, Mapping):
        raise UserError(f"{path}: expected a mapping at the top level, got {type(data).__name__}")
    return dict(data)


def load_yaml_config(cls: type[C], path: str | Path, section: str | None = None,
                     allow_empty: bool = False) -> C:
    """Load ``cls`` from a YAML file (optionally one top-level ``section`` of it).

    ``allow_empty`` as for :func:`read_yaml_mapping` (the file, not the section).
    """
    data = read_yaml_mapping(path, allow_empty=allow_empty)
    if section is not None:
        data = data.get(section, {}) or {}
    return load_config(cls, data, f"{path}" + (f":{section}" if section else ""))


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """A plain, YAML/JSON-serialisable dict of a config dataclass (enums as values)."""
    def conv(v: Any) -> Any:
        if dataclasses.is_dataclass(v):
            return {f.name: conv(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, enum.Enum):
            return v.value
        if isinstance(v, (list, tuple)):
            return [conv(x) for x in v]
        if isinstance(v, dict):
            return {k: conv(x) for k, x in v.items()}
        return v
    return conv(cfg)


def json_digest(obj: Any) -> str:
    """SHA-256 (hex) of ``obj`` as canonical JSON (sorted keys, ``str`` for what JSON lacks): the
    key of a cache entry or a fingerprint over settings and data identities."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()
