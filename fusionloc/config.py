"""Config dataclasses to and from plain YAML values, and the YAML files they live in.

- ``read_yaml_mapping(path)``: the top-level mapping of a YAML file (safe loader only).
- ``config_to_dict(cfg)``: a dataclass as plain values (tuples become lists), for ``yaml.safe_dump``.
- ``config_from_dict(cls, data, source)``: the dataclass back, refusing unknown keys and values whose
  kind does not match the field's annotation (bool, int, float, str, ``X | None``, ``tuple[...]``,
  ``list[...]``, ``dict[str, ...]``, ``Literal[...]``); ints are accepted for float fields.

Every error is one line naming the file (or ``source``) and the key.
"""

from __future__ import annotations

import dataclasses
import os
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import yaml

from fusionloc.errors import FormatError, FusionlocError

C = TypeVar("C")


def read_yaml_mapping(path: str | os.PathLike[str], error: type[FusionlocError] = FormatError) -> dict[str, Any]:
    """A YAML file whose top level is a mapping (safe loader); errors name the file."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as err:
        raise error(f"{p}: cannot read ({err.strerror})") from err
    except UnicodeDecodeError as err:
        raise error(f"{p}: not a UTF-8 text file") from err
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as err:
        first = str(err).splitlines()[0] if str(err) else "syntax error"
        raise error(f"{p}: invalid YAML ({first})") from err
    if not isinstance(data, dict):
        raise error(f"{p}: expected a mapping at the top level, got {type(data).__name__}")
    return data


def _plain(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, (tuple, list)):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    return value


def config_to_dict(config: Any) -> dict[str, Any]:
    """A config dataclass as plain YAML-ready values."""
    return {k: _plain(v) for k, v in dataclasses.asdict(config).items()}


def _matches(hint: Any, value: Any) -> bool:
    """Whether a plain YAML ``value`` has the kind the annotation ``hint`` asks for."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if hint is Any:
        return True
    if origin in (typing.Union, types.UnionType):
        return any(_matches(a, value) for a in args)
    if hint is type(None):
        return value is None
    if origin is typing.Literal:
        return value in args
    if hint is bool:
        return isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if hint is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if hint is str:
        return isinstance(value, str)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            return False
        if len(args) == 2 and args[1] is Ellipsis:
            return all(_matches(args[0], v) for v in value)
        return len(value) == len(args) and all(_matches(a, v) for a, v in zip(args, value, strict=True))
    if origin is list:
        return isinstance(value, list) and all(_matches(args[0], v) for v in value) if args else isinstance(value, list)
    if origin is dict:
        return isinstance(value, dict) and (not args or all(_matches(args[1], v) for v in value.values()))
    return isinstance(value, hint) if isinstance(hint, type) else True


def _converted(hint: Any, value: Any) -> Any:
    """``value`` in the field's type: ints to floats, lists to tuples, recursively."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        return next((_converted(a, value) for a in args if _matches(a, value)), value)
    if hint is float:
        return float(value)
    if origin is tuple:
        inner = [args[0]] * len(value) if len(args) == 2 and args[1] is Ellipsis else list(args)
        return tuple(_converted(a, v) for a, v in zip(inner, value, strict=True))
    if origin is list:
        return [_converted(args[0], v) for v in value] if args else list(value)
    if origin is dict:
        return {k: _converted(args[1], v) for k, v in value.items()} if args else dict(value)
    return value


def config_from_dict(cls: type[C], data: object, source: str, error: type[FusionlocError] = FormatError) -> C:
    """The dataclass ``cls`` from a mapping of its fields (missing keys take their defaults)."""
    if not isinstance(data, dict):
        raise error(f"{source}: expected a mapping of {cls.__name__} fields, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    known = [f.name for f in dataclasses.fields(cls)]  # type: ignore[arg-type]
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise error(f"{source}: unknown config keys {unknown} (known: {sorted(known)})")
    values = {}
    for key, value in data.items():
        if not _matches(hints[key], value):
            hint = getattr(hints[key], "__name__", str(hints[key]).replace("typing.", ""))
            raise error(f"{source}: {key}: expected {hint}, got {value!r}")
        values[key] = _converted(hints[key], value)
    return cls(**values)
