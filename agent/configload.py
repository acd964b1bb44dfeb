"""Typed loading of frozen dataclasses from YAML mappings, with errors that say what to do.

`load_dataclass(Cls, mapping, where="config")` builds `Cls` from a plain mapping. An unknown
key is an error naming the closest valid key; a value of the wrong type names the key, the
expected type and the value. Checks that need more than a type live in each class's
`__post_init__` and raise `ConfigError` with the key path and the fix.
"""

from __future__ import annotations

import dataclasses
import difflib
import types
import typing
from pathlib import Path
from typing import Any, Literal, Union, get_args, get_origin, get_type_hints

import yaml


class ConfigError(ValueError):
    """A config that cannot be used; the message names the key and the fix."""


def closest(name: str, valid) -> str:
    """' (did you mean `x`?)' for the closest valid key, or ''."""
    match = difflib.get_close_matches(name, list(valid), n=1, cutoff=0.5)
    return f" (did you mean `{match[0]}`?)" if match else ""


def load_dataclass(cls, data: Any, where: str):
    """`cls` built from the mapping `data`; `where` is the key path used in errors."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a mapping of keys, got {type(data).__name__} {data!r}")
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    hints = get_type_hints(cls)
    unknown = [k for k in data if k not in fields]
    if unknown:
        key = unknown[0]
        raise ConfigError(f"{where}: unknown key `{key}`{closest(str(key), fields)}; "
                          f"valid keys: {', '.join(sorted(fields))}")
    kwargs = {name: _convert(hints[name], value, f"{where}.{name}") for name, value in data.items()}
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except (TypeError, ValueError) as e:  # a required field left out, or a check in a package
        raise ConfigError(f"{where}: {e}") from None  # that imports nothing of ours (safety/)


def _convert(hint, value, where):
    origin, args = get_origin(hint), get_args(hint)
    if dataclasses.is_dataclass(hint):
        return load_dataclass(hint, value, where)
    if origin in (Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        non_none = [a for a in args if a is not type(None)]
        return _convert(non_none[0], value, where)
    if origin is Literal:
        if value not in args:
            options = ", ".join(repr(a) for a in args)
            raise ConfigError(f"{where}: {value!r} is not one of {options}"
                              f"{closest(str(value), [str(a) for a in args])}")
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{where}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}: {value!r}")
        return tuple(_convert(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    if hint is Any or hint is typing.Any:
        return value
    raise ConfigError(f"{where}: unsupported config type {hint!r}")


def read_yaml(path: Path) -> dict:
    """The mapping in `path`; `ConfigError` for a missing file or bad YAML."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such config file")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: not valid YAML: {e}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    return data


def as_dict(obj) -> dict:
    """A dataclass as plain data (tuples as lists), for logging and JSON."""
    def plain(v):
        if dataclasses.is_dataclass(v):
            return {f.name: plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, (tuple, list)):
            return [plain(x) for x in v]
        return v
    return plain(obj)


def require(condition: bool, where: str, message: str) -> None:
    """Raise `ConfigError(f"{where}: {message}")` unless `condition`."""
    if not condition:
        raise ConfigError(f"{where}: {message}")
