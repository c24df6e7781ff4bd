"""Settings dataclasses from JSON-like values: the one loader behind ``fusion.config`` (the
reconstruction's settings) and ``colde_core.train.config`` (training's).

Each value is checked against its field's annotation, and an error names the dotted key:
a nested dataclass takes an object, a list of dataclasses a list of objects, a tuple a list,
``float`` any number (JSON ``4`` for ``4.0``), ``int`` a whole number, ``bool`` and ``str``
only themselves, a ``Literal[...]`` one of its choices, and ``None`` (JSON null) only a field
annotated ``X | None``. :func:`check_choices` checks the ``Literal`` fields of a config built in code.
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from pathlib import Path


def from_dict(cls, data, where: str = "config"):
    """``cls(**data)`` with every value checked and nested dataclasses built."""
    if not isinstance(data, dict):
        raise ValueError(f"{where}: expected an object")
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {unknown}; known: {sorted(names)}")
    kwargs = {key: _value(hints[key], value, f"{where}.{key}") for key, value in data.items()}
    try:
        return cls(**kwargs)
    except TypeError as e:  # a required field left out
        raise ValueError(f"{where}: {e}") from None


def _value(tp, value, where: str):
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    null = ""
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        options = [a for a in args if a is not type(None)]
        if len(options) > 1:  # e.g. float | str: the first that takes the value
            errors = []
            for option in options:
                try:
                    return _value(option, value, where)
                except ValueError as e:
                    errors.append(str(e).removeprefix(f"{where}: "))
            raise ValueError(f"{where}: " + "; or ".join(errors))
        (tp,) = options
        origin, args = typing.get_origin(tp), typing.get_args(tp)
        null = " or null"
    if origin is typing.Literal:
        if isinstance(value, bool) or value not in args:
            raise ValueError(f"{where}: expected one of {', '.join(map(repr, args))}{null}, got {value!r}")
        return value
    if dataclasses.is_dataclass(tp):
        return from_dict(tp, value, where)
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ValueError(f"{where}: expected a list{null}, got {value!r}")
        item = args[0] if args else None
        if item is not None and dataclasses.is_dataclass(item):
            return origin(from_dict(item, v, f"{where}[{i}]") for i, v in enumerate(value))
        if origin is tuple and len(args) > 1 and args[1] is not Ellipsis and len(args) != len(value):
            raise ValueError(f"{where}: expected {len(args)} values, got {len(value)}")
        if item is not None and item in (int, float, str, bool):
            value = [
                _value(
                    args[i] if origin is tuple and len(args) > 1 and args[1] is not Ellipsis else item,
                    v,
                    f"{where}[{i}]",
                )
                for i, v in enumerate(value)
            ]
        return origin(value)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"{where}: expected a number{null}, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{where}: expected a whole number{null}, got {value!r}")
        return value
    if tp in (bool, str) and not isinstance(value, tp):
        raise ValueError(f"{where}: expected {tp.__name__}{null}, got {value!r}")
    return value


def check_choices(obj, where: str = "config") -> None:
    """Every ``Literal`` field of the dataclass ``obj`` and of the dataclasses inside it holds one of
    its choices (for configs built in code, which :func:`from_dict` did not see)."""
    hints = typing.get_type_hints(type(obj))
    for f in dataclasses.fields(obj):
        value, tp = getattr(obj, f.name), hints[f.name]
        if dataclasses.is_dataclass(value):
            check_choices(value, f"{where}.{f.name}")
            continue
        options = typing.get_args(tp) if typing.get_origin(tp) in (typing.Union, types.UnionType) else (tp,)
        literals = [o for o in options if typing.get_origin(o) is typing.Literal]
        if not literals or value is None and type(None) in options:
            continue
        others = [o for o in options if o not in literals and o is not type(None)]
        if any(isinstance(value, o) and not isinstance(value, bool) for o in others if isinstance(o, type)):
            continue
        choices = [c for lit in literals for c in typing.get_args(lit)]
        if value not in choices:
            raise ValueError(f"{where}.{f.name}: expected one of {', '.join(map(repr, choices))}, got {value!r}")


def read_json(path: str | Path) -> dict:
    """A settings file's JSON object; a ValueError names the file."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: cannot read settings ({e})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a JSON object")
    return data


def merged(base: dict, nested: dict) -> dict:
    """``base`` with ``nested``'s values laid over it, section by section."""
    out = dict(base)
    for key, value in nested.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merged(out[key], value)
        else:
            out[key] = value
    return out
