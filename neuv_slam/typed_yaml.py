"""Typed YAML for dataclass schemas: inheritance chains, overrides, checked coercion.

Generic machinery behind `neuv_slam.config` (which holds the schema itself): it knows nothing about
any particular section, so a field added to a dataclass is loadable, overridable and type-checked
with no other change. Values are checked against the field annotations: bool, int, float (finite),
str, Literal[...], X | None, list[X] and nested dataclasses.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from pathlib import Path
from typing import Any, Literal

import yaml

__all__ = [
    "ConfigError",
    "build_dataclass",
    "describe_yaml_error",
    "leaf_sources",
    "load_yaml_chain",
    "nest",
    "overlay",
    "parse_override",
]


class ConfigError(ValueError):
    """A config file, preset or override is invalid (unknown key, wrong type, bad value)."""


# ---------------------------------------------------------------------------------------------------
# Raw YAML loading. `sources` maps a dotted key to where its value came from, for error messages.


def describe_yaml_error(e: yaml.YAMLError) -> str:
    """One line for a YAML error: 'line L, column C: problem' where PyYAML knows the place."""
    mark = getattr(e, "problem_mark", None)
    problem = getattr(e, "problem", None) or str(e)
    where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark is not None else ""
    return where + " ".join(str(problem).split())


def _read_yaml(path: Path) -> dict:
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError as e:
        raise ConfigError(f"{path}: not UTF-8 text (byte {e.start}); expected a YAML file") from e
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: invalid YAML: {describe_yaml_error(e)}") from e
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: top level must be a mapping, got {type(data).__name__}")
    return data


def _merge(base: dict, child: dict) -> dict:
    """Child overrides base; nested mappings are merged key by key, anything else is replaced."""
    out = dict(base)
    for key, value in child.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def leaf_sources(data: dict, source: str, prefix: str = "") -> dict[str, str]:
    """Every dotted leaf key of `data` mapped to `source`."""
    out: dict[str, str] = {}
    for key, value in data.items():
        if isinstance(value, dict) and value:
            out.update(leaf_sources(value, source, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = source
    return out


def overlay(
    data: dict, sources: dict[str, str], child: dict, child_sources: dict[str, str]
) -> tuple[dict, dict[str, str]]:
    """Merge `child` over `data`, keeping `sources` (dotted leaf key -> file) in step."""

    def related(a: str, b: str) -> bool:
        return a == b or a.startswith(b + ".") or b.startswith(a + ".")

    kept = {k: v for k, v in sources.items() if not any(related(k, b) for b in child_sources)}
    return _merge(data, child), {**kept, **child_sources}


def load_yaml_chain(
    path: Path, ignore: tuple[str, ...] = (), stack: tuple[Path, ...] = ()
) -> tuple[dict, dict[str, str]]:
    """One YAML file merged over its `inherit_from` parents (paths relative to the file).

    Returns (data, sources): the merged nested dict and, per dotted leaf key, the file that set it.
    Top-level keys in `ignore` are dropped from every file of the chain.
    """
    path = path.resolve()
    if path in stack:
        chain = " -> ".join(str(p) for p in (*stack, path))
        raise ConfigError(f"inherit_from cycle: {chain}")
    data = _read_yaml(path)
    for key in ignore:
        data.pop(key, None)
    parents = data.pop("inherit_from", None)
    if parents is None:
        parents = []
    elif isinstance(parents, str):
        parents = [parents]
    elif not (isinstance(parents, list) and all(isinstance(p, str) for p in parents)):
        raise ConfigError(f"{path}: inherit_from must be a path or a list of paths")
    merged: dict = {}
    sources: dict[str, str] = {}
    for parent in parents:
        if not (path.parent / parent).is_file():
            raise ConfigError(
                f"{path}: inherit_from: {parent!r} not found (expected a file at "
                f"{path.parent / parent}, relative to this file)"
            )
        merged, sources = overlay(
            merged, sources, *load_yaml_chain(path.parent / parent, ignore, (*stack, path))
        )
    return overlay(merged, sources, data, leaf_sources(data, str(path)))


# ---------------------------------------------------------------------------------------------------
# Typing values against the schema (one recursive function for all sections).


def _type_name(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(tp))
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_type_name(a) for a in typing.get_args(tp))
    if origin is not None:
        return str(tp).replace("typing.", "")
    if tp is type(None):
        return "null"
    return getattr(tp, "__name__", str(tp))


def _coerce(value: Any, tp: Any, key: str, sources: dict) -> Any:
    """Check/convert one value to the schema type `tp`; raise ConfigError naming key and source."""

    def fail(expected: str) -> typing.NoReturn:
        where = _source_of(key, sources)
        raise ConfigError(f"{key}{where}: expected {expected}, got {value!r}")

    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            fail(f"a mapping of {tp.__name__} keys")
        return build_dataclass(tp, value, sources, key + ".")
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        non_none = [a for a in args if a is not type(None)]
        if len(non_none) == 1:
            return _coerce(value, non_none[0], key, sources)
        fail(_type_name(tp))
    if origin is Literal:
        options = typing.get_args(tp)
        # YAML 1.1 reads a bare off / on as false / true: give them back their word.
        word = {False: "off", True: "on"}.get(value) if isinstance(value, bool) else None
        if word in options:
            return word
        if isinstance(value, bool) or value not in options:
            fail(_type_name(tp))
        return value
    if origin is list:
        if not isinstance(value, list):
            fail(_type_name(tp))
        (item,) = typing.get_args(tp)
        return [_coerce(v, item, f"{key}[{i}]", sources) for i, v in enumerate(value)]
    if tp is bool:
        if not isinstance(value, bool):
            fail("bool (true/false)")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            fail("int")
        return value
    if tp is float:
        # PyYAML reads exponents without a dot ("1e-5") as strings, so accept numeric strings.
        if isinstance(value, str):
            try:
                value = float(value)
            except ValueError:
                fail("float")
        if isinstance(value, bool) or not isinstance(value, int | float):
            fail("float")
        if not math.isfinite(value):
            fail("a finite float")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            fail("str")
        return value
    raise TypeError(f"config schema field {key} has unsupported type {tp!r}")


def _source_of(key: str, sources: dict[str, str]) -> str:
    """' (from FILE)' for a dotted key, looking at the key, its parents, then its children."""
    key = key.split("[")[0]  # a list item comes from wherever its list does
    probe = key
    while probe:
        if sources.get(probe):
            return f" (from {sources[probe]})"
        probe = probe.rpartition(".")[0]
    for k, v in sources.items():
        if k.startswith(key + "."):
            return f" (from {v})"
    return ""


def build_dataclass(cls: type, data: dict, sources: dict[str, str], prefix: str = "") -> Any:
    """An instance of dataclass `cls` from a nested dict; missing keys keep their defaults."""
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = [k for k in data if k not in fields]
    if unknown:
        key = f"{prefix}{unknown[0]}"
        raise ConfigError(
            f"unknown config key {key!r}{_source_of(key, sources)}; "
            f"valid keys{' in ' + prefix[:-1] if prefix else ''}: {', '.join(fields)}"
        )
    kwargs = {name: _coerce(v, hints[name], f"{prefix}{name}", sources) for name, v in data.items()}
    return cls(**kwargs)


# ---------------------------------------------------------------------------------------------------
# Overrides.


def parse_override(text: str, root: type) -> tuple[str, Any]:
    """`a.b=value` -> ("a.b", value): YAML-parsed, except str-typed keys (kept raw); keys of `root`."""
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ConfigError(f"override {text!r} must look like section.key=value")
    tp = _schema_type(key, root)
    if _is_str_type(tp):
        if raw.strip().lower() in ("null", "none", "~") and _allows_none(tp):
            return key, None
        return key, raw
    try:
        value = yaml.safe_load(raw) if raw.strip() else None
    except yaml.YAMLError as e:
        raise ConfigError(
            f"override {text!r}: value is not valid YAML: {describe_yaml_error(e)}"
        ) from e
    if isinstance(value, str) and value.lower() == "none" and _allows_none(tp):
        value = None
    return key, value


def _schema_type(key: str, root: type) -> Any:
    cls: Any = root
    parts = key.split(".")
    for depth, part in enumerate(parts):
        names = [f.name for f in dataclasses.fields(cls)]
        if part not in names:
            where = ".".join(parts[:depth])
            raise ConfigError(
                f"unknown config key {key!r} (from --set); "
                f"valid keys{' in ' + where if where else ''}: {', '.join(names)}"
            )
        tp = typing.get_type_hints(cls)[part]
        if depth < len(parts) - 1:
            if not dataclasses.is_dataclass(tp):
                raise ConfigError(
                    f"override key {key!r}: {'.'.join(parts[: depth + 1])} is a value"
                )
            cls = tp
    return tp


def _allows_none(tp: Any) -> bool:
    return typing.get_origin(tp) in (typing.Union, types.UnionType) and type(
        None
    ) in typing.get_args(tp)


def _is_str_type(tp: Any) -> bool:
    if tp is str:
        return True
    return _allows_none(tp) and [a for a in typing.get_args(tp) if a is not type(None)] == [str]


def nest(key: str, value: Any) -> dict:
    """ "a.b.c", v -> {"a": {"b": {"c": v}}}."""
    out: Any = value
    for part in reversed(key.split(".")):
        out = {part: out}
    return out


# ---------------------------------------------------------------------------------------------------
