"""Typed configuration: dataclasses filled from YAML (``yaml.safe_load``) and ``--set key=value``."""

from __future__ import annotations

import dataclasses
import typing
import warnings
from pathlib import Path
from typing import Any, Iterable

import yaml

from .errors import InputError, InputWarning

__all__ = ["parse_value", "apply_overrides", "build_dataclass", "NoOptions", "build_preset", "load_yaml",
           "dump_yaml", "deep_merge"]


def parse_value(text: str) -> Any:
    """A ``--set`` value: YAML scalars and lists (``3``, ``0.1``, ``true``, ``[1, 2]``), else the string."""
    try:
        value = yaml.safe_load(text)
    except yaml.YAMLError:
        return text
    if isinstance(value, str):  # YAML 1.1 reads "1e-4" (no dot) as a string; users mean a number
        try:
            return float(value)
        except ValueError:
            return value
    return value


def apply_overrides(config: dict, overrides: Iterable[str]) -> dict:
    """Apply ``dotted.key=value`` strings to a nested dict (in place; returned for chaining)."""
    for item in overrides:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise InputError("--set", f"expected key=value, got {item!r}")
        node = config
        parts = key.split(".")
        for part in parts[:-1]:
            child = node.get(part)
            if child is None:
                child = node[part] = {}
            if not isinstance(child, dict):
                raise InputError("--set", f"{key!r}: {part!r} is not a section")
            node = child
        node[parts[-1]] = parse_value(value)
    return config


def deep_merge(base: dict, update: dict) -> dict:
    """A new dict: ``update`` merged into ``base`` recursively."""
    out = dict(base)
    for key, value in update.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = value
    return out


def load_yaml(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "config file not found")
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    except UnicodeDecodeError as exc:
        raise InputError(path, f"not a text file (byte {exc.start} is not UTF-8)") from None
    except yaml.YAMLError as exc:
        raise InputError(path, f"not valid YAML ({str(exc).splitlines()[0]})") from None
    if not isinstance(data, dict):
        raise InputError(path, "config must be a mapping at the top level")
    if not data:
        warnings.warn(f"{path}: config file is empty; using the defaults", InputWarning, stacklevel=2)
    return data


def dump_yaml(data: Any) -> str:
    return yaml.safe_dump(data, sort_keys=False)


def _coerce(value: Any, hint: Any, where: str) -> Any:
    origin = typing.get_origin(hint)
    if hint is float and isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    if hint is int and isinstance(value, int) and not isinstance(value, bool):
        return value
    if hint is bool and isinstance(value, bool):
        return value
    if hint is str and isinstance(value, str):
        return value
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        args = typing.get_args(hint)
        if value is None and type(None) in args:
            return None
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, where)
            except InputError:
                continue
    if origin in (list, tuple) and isinstance(value, (list, tuple)):
        (inner, *_) = typing.get_args(hint) or (Any,)
        items = [(_coerce(v, inner, where) if inner is not Any else v) for v in value]
        return tuple(items) if origin is tuple else items  # a tuple field stays a tuple (hashable, frozen)
    if dataclasses.is_dataclass(hint) and isinstance(hint, type):  # a nested section
        if isinstance(value, hint):
            return value
        return build_dataclass(hint, value, where)
    if hint is Any or origin is dict and isinstance(value, dict):
        return value
    raise InputError("--set", f"{where}: expected {getattr(hint, '__name__', hint)}, got {value!r}")


@dataclasses.dataclass
class NoOptions:
    """The options of a plugin that takes none: ``build_dataclass(NoOptions, options, where)`` refuses any key."""


def build_dataclass(cls: type, values: dict, where: str = "") -> Any:
    """Instantiate dataclass ``cls`` from ``values``, type-checked; unknown keys are an error."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    if not isinstance(values, dict):  # e.g. "io:" with nothing under it in a YAML file
        raise InputError("--config/--set", f"{where or cls.__name__} must be a mapping of options, got {values!r:.60}")
    unknown = sorted(set(values) - names)
    if unknown:
        raise InputError("--set", f"unknown option(s) for {where or cls.__name__}: {', '.join(unknown)}; "
                                  f"known: {', '.join(sorted(names))}")
    kwargs = {k: _coerce(v, hints[k], f"{where}.{k}" if where else k) for k, v in values.items()}
    return cls(**kwargs)


def build_preset(cls: type, table: dict, name: object, overrides: dict | None = None, *, where: str,
                 name_field: str | None = None) -> Any:
    """The dataclass ``cls`` of preset ``name``: the project's one preset convention.

    A preset is an override dict on the dataclass defaults (``table[name]``; nested dicts for nested dataclass
    sections); ``overrides`` are merged over it (:func:`deep_merge`) and the result is built and type-checked by
    :func:`build_dataclass`. ``name_field``, when given, is the field that records the preset's name (set to
    ``name``). ``ndp.config``, ``diffpcr.config`` and ``nonrigid.synth.presets`` each expose ``PRESETS`` (name ->
    override dict) and ``preset(name, **overrides)`` built on this.

    Raises:
        InputError: an unknown preset (``"<where>: preset: unknown preset 'x'; known: a, b"``), an unknown key or
            a value of the wrong type.
    """
    if not isinstance(name, str) or name not in table:
        raise InputError(where, f"preset: unknown preset {name!r}; known: {', '.join(table)}")
    values = deep_merge(table[name], dict(overrides or {}))
    if name_field is not None:
        values[name_field] = name
    return build_dataclass(cls, values, where=where)
