"""Nested config dataclasses to and from plain dicts (JSON, TOML), checked by field names and types.

Generic: it knows dataclasses and the field types our configs use (``int``, ``float``, ``str``, ``bool``,
``Path``, ``X | None``, ``tuple[X, ...]`` and nested dataclasses), not any particular config class, so it
imports nothing of gsc-replay but its errors and loaders. A class's quirks come in as hooks: ``parsers`` turn a string
into an instance (a constraint written ``"strict"``), ``readers`` turn a stored field form into the field's
value (a sweep stores ``eval_seeds`` as the list of seeds, the config holds their count), and ``derived``
names keys that a class's ``as_dict`` writes but that follow from its fields (a twin's ``kp``): accepted
when they agree with what the fields give, an error otherwise. Every error is one line naming the key.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, TypeVar

from gsc_replay.errors import ConfigError
from gsc_replay.loaders import load_json, load_toml

T = TypeVar("T")

Parsers = Mapping[type, Callable[[str], Any]]
Readers = Mapping[tuple[type, str], Callable[[Any], Any]]
Derived = Mapping[type, Mapping[str, Callable[[Any], Any]]]


def load_config_file(path: str | Path) -> dict[str, Any]:
    """Read a TOML (``.toml``) or JSON (anything else) file holding one table/object, through the guarded
    loaders (:mod:`gsc_replay.loaders`: a regular file, bounded in size and nesting, UTF-8).

    Raises:
        ConfigError: the file is missing, not a regular file, not valid TOML/JSON, or not a table.
    """
    p = Path(path)
    data = load_toml(p, "config file", error=ConfigError) if p.suffix == ".toml" else \
        load_json(p, "config file", error=ConfigError)
    if not isinstance(data, dict):
        raise ConfigError(f"{p} must hold one table (a JSON object), not {type(data).__name__}")
    return data


def to_dict(obj: Any) -> Any:
    """A dataclass (nested) as plain JSON/TOML values: tuples as lists, paths as strings."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_dict(x) for x in obj]
    if isinstance(obj, Path):
        return str(obj)
    return obj


def merge(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` with ``over`` on top, tables merged key by key (``over`` wins)."""
    out = dict(base)
    for k, v in over.items():
        out[k] = merge(out[k], v) if isinstance(v, Mapping) and isinstance(out.get(k), Mapping) else v
    return out


def set_path(d: dict[str, Any], path: str, value: Any) -> None:
    """Set ``d["a"]["b"] = value`` for ``path == "a.b"``, making the tables on the way."""
    *head, last = path.split(".")
    for k in head:
        d = d.setdefault(k, {})
    d[last] = value


def from_dict(cls: type[T], data: Mapping[str, Any], *, where: str = "", parsers: Parsers | None = None,
              readers: Readers | None = None, derived: Derived | None = None) -> T:
    """Build ``cls`` from a (nested) dict; missing fields take their defaults.

    Raises:
        ConfigError: an unknown key, a value of the wrong type, a missing required field, a derived key that
            disagrees, or the class's own validation (its message prefixed with the table's key).
    """
    parsers, readers, derived = parsers or {}, readers or {}, derived or {}
    if not isinstance(data, Mapping):
        raise ConfigError(f"config key {where or '(top)'} must be a table, not {_kind(data)}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}  # type: ignore[arg-type]
    extra = derived.get(cls, {})
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        name = f"{where}.{key}" if where else str(key)
        if key in fields:
            default = fields[key].default
            if value is None and isinstance(default, float) and math.isinf(default):
                # standard JSON has no Infinity: a stored unbounded setting (e.g. integral_max) reads back as null
                kwargs[key] = default
                continue
            read = readers[(cls, key)](value) if (cls, key) in readers and value is not None else value
            kwargs[key] = _convert(hints[key], read, name, parsers, readers, derived)
        elif key not in extra:
            known = ", ".join(sorted([*fields, *extra]))
            raise ConfigError(f"unknown config key {name!r}; {where or 'the top level'} takes: {known}")
    missing = [n for n, f in fields.items() if n not in kwargs and f.default is dataclasses.MISSING
               and f.default_factory is dataclasses.MISSING]
    if missing:
        raise ConfigError(f"config key {(where + '.' if where else '') + missing[0]!r} is required")
    try:
        obj = cls(**kwargs)
    except ConfigError as exc:
        raise ConfigError(f"{exc} (in config table {where!r})" if where else str(exc)) from None
    for key, fn in extra.items():
        if key in data and data[key] != fn(obj):
            name = f"{where}.{key}" if where else key
            raise ConfigError(f"config key {name!r} = {data[key]!r} disagrees with the other settings, which give "
                              f"{fn(obj)!r} (it is derived from them; leave it out or make it agree)")
    return obj


def _kind(value: Any) -> str:
    return {dict: "a table", list: "a list", str: "a string", bool: "a boolean", int: "an integer",
            float: "a number", type(None): "null"}.get(type(value), type(value).__name__)


def _convert(tp: Any, value: Any, name: str, parsers: Parsers, readers: Readers, derived: Derived) -> Any:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        if len(inner) == 1:
            return _convert(inner[0], value, name, parsers, readers, derived)
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"config key {name!r} must be a list, not {_kind(value)}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{name}[{i}]", parsers, readers, derived) for i, v in enumerate(value))
        if len(args) != len(value):
            raise ConfigError(f"config key {name!r} must be a list of {len(args)} values, not {len(value)}")
        return tuple(_convert(a, v, f"{name}[{i}]", parsers, readers, derived)
                     for i, (a, v) in enumerate(zip(args, value, strict=True)))
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if isinstance(value, str) and tp in parsers:
            return parsers[tp](value)
        return from_dict(tp, value, where=name, parsers=parsers, readers=readers, derived=derived)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"config key {name!r} must be true or false, not {_kind(value)}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"config key {name!r} must be a whole number, not {_kind(value)}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"config key {name!r} must be a number, not {_kind(value)}")
        return float(value) if not (isinstance(value, float) and math.isnan(value)) else value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"config key {name!r} must be a string, not {_kind(value)}")
        return value
    if tp is Path:
        if not isinstance(value, (str, Path)):
            raise ConfigError(f"config key {name!r} must be a path (a string), not {_kind(value)}")
        return Path(value)
    raise ConfigError(f"config key {name!r}: type {tp!r} is not supported in config files")
