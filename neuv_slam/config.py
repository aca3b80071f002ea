"""Typed run configuration: dataclass schema, YAML loading with inheritance, overrides, validation.

A config file is YAML whose keys mirror the dataclasses below. `inherit_from: PATH` (relative to the
including file; a list is merged in order) names parent files: the child overrides its parents and nested
mappings are merged key by key. On top of the chain come an optional preset (`configs/presets/NAME.yaml`)
and then command-line overrides `a.b=value`, parsed as YAML and typed by the schema. Every key is checked
against the schema, so a typo is an error naming the key, the file it came from and the valid keys.

The loading machinery is generic over dataclasses (neuv_slam/typed_yaml.py): adding a field to a
section of the schema (neuv_slam/config_schema.py) is all it takes to make it loadable, overridable
and type-checked; its range checks are in neuv_slam/config_checks.py.
"""

from __future__ import annotations

import dataclasses
import typing
from pathlib import Path
from typing import Any

import yaml

from neuv_slam import typed_yaml
from neuv_slam.config_checks import validate
from neuv_slam.config_schema import (
    Config,
    DataConfig,
    EvalConfig,
    FieldConfig,
    LossConfig,
    MapConfig,
    MappingConfig,
    OutputConfig,
    RenderConfig,
    RosbagConfig,
    SlamConfig,
    SyntheticConfig,
    TrackingConfig,
)
from neuv_slam.typed_yaml import (
    ConfigError,
    build_dataclass,
    leaf_sources,
    load_yaml_chain,
    nest,
    overlay,
)

__all__ = [
    "Config",
    "ConfigError",
    "DataConfig",
    "EvalConfig",
    "FieldConfig",
    "LossConfig",
    "MapConfig",
    "MappingConfig",
    "OutputConfig",
    "RenderConfig",
    "RosbagConfig",
    "SlamConfig",
    "SyntheticConfig",
    "TrackingConfig",
    "config_from_dict",
    "config_to_dict",
    "load_config",
    "parse_override",
    "save_config",
]

DEFAULT_CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"
RUN_INFO_KEY = "_run"  # top-level key of a saved config holding run metadata; ignored when loading


# ---------------------------------------------------------------------------------------------------
# Public entry points.


def _find_preset(name: str, config_path: Path) -> Path:
    """A .yaml path as given, else presets/NAME.yaml in a folder above the config or in configs/."""
    candidate = Path(name)
    if candidate.suffix in (".yaml", ".yml") and candidate.is_file():
        return candidate
    search = [p / "presets" for p in config_path.resolve().parents] + [
        DEFAULT_CONFIG_DIR / "presets"
    ]
    for folder in search:
        if (folder / f"{name}.yaml").is_file():
            return folder / f"{name}.yaml"
    known = sorted({p.stem for folder in search if folder.is_dir() for p in folder.glob("*.yaml")})
    raise ConfigError(f"unknown preset {name!r}; available presets: {', '.join(known) or 'none'}")


def config_from_dict(data: dict, sources: dict[str, str] | None = None) -> Config:
    """Build and validate a Config from a nested dict (missing keys take the schema defaults)."""
    cfg = build_dataclass(Config, data, sources or {})
    validate(cfg)
    return cfg


def parse_override(text: str) -> tuple[str, Any]:
    """`section.key=value` -> (dotted key, value typed for the Config schema)."""
    return typed_yaml.parse_override(text, Config)


def load_config(
    path: str | Path, overrides: typing.Sequence[str] = (), preset: str | None = None
) -> Config:
    """Load a YAML config with its inherit_from chain, an optional preset, then `key=value` overrides.

    Raises ConfigError naming the offending key and file for unknown keys, wrong types and bad values.
    """
    path = Path(path)
    data, sources = load_yaml_chain(path, ignore=(RUN_INFO_KEY,))
    if preset:
        preset_chain = load_yaml_chain(_find_preset(preset, path), ignore=(RUN_INFO_KEY,))
        data, sources = overlay(data, sources, *preset_chain)
    for text in overrides:
        key, value = parse_override(text)
        child = nest(key, value)
        data, sources = overlay(data, sources, child, leaf_sources(child, f"--set {text}"))
    cfg = config_from_dict(data, sources)
    if not cfg.name:
        cfg.name = path.stem
    return cfg


def config_to_dict(cfg: Config) -> dict:
    """Plain nested dict of a Config (lists and scalars only), loadable by config_from_dict."""
    return dataclasses.asdict(cfg)


def save_config(cfg: Config, path: str | Path, extra: dict | None = None) -> None:
    """Write the resolved config as YAML; `extra` (e.g. git commit) goes under the ignored `_run` key."""
    data = config_to_dict(cfg)
    if extra:
        data[RUN_INFO_KEY] = extra
    Path(path).write_text(yaml.safe_dump(data, sort_keys=False, default_flow_style=False))
