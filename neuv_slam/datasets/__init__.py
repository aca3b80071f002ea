"""RGB-D datasets behind one registry; every loader yields `Frame`s (docs/conventions.md, section 1).

`make_dataset(cfg.data)` builds the loader named by `cfg.data.dataset`. Loader modules are imported
lazily on first use, so an optional or missing module only matters to whoever asks for it; a module
registers its class with `@register_dataset("name")`.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable

from neuv_slam.config import DataConfig
from neuv_slam.datasets.base import DatasetError, RawImages, RGBDDataset
from neuv_slam.datasets.frame import Frame, Intrinsics

__all__ = [
    "DatasetError",
    "Frame",
    "Intrinsics",
    "RGBDDataset",
    "RawImages",
    "available_datasets",
    "make_dataset",
    "register_dataset",
]

# Where each built-in loader lives; imported only when that dataset is requested.
_MODULES = {
    "replica": "neuv_slam.datasets.replica",
    "scannet": "neuv_slam.datasets.scannet",
    "tum": "neuv_slam.datasets.tum",
    "folder": "neuv_slam.datasets.folder",
    "synthetic": "neuv_slam.datasets.synthetic",
    "rosbag": "neuv_slam.datasets.rosbag",
    "realsense": "neuv_slam.datasets.realsense",
}
_REGISTRY: dict[str, type[RGBDDataset]] = {}


def register_dataset(name: str) -> Callable[[type[RGBDDataset]], type[RGBDDataset]]:
    """Class decorator adding an RGBDDataset subclass to the registry under `name`."""

    def decorator(cls: type[RGBDDataset]) -> type[RGBDDataset]:
        if not (isinstance(cls, type) and issubclass(cls, RGBDDataset)):
            raise TypeError(
                f"register_dataset({name!r}) expects an RGBDDataset subclass, got {cls!r}"
            )
        if name in _REGISTRY and _REGISTRY[name] is not cls:
            raise ValueError(
                f"dataset {name!r} is already registered as {_REGISTRY[name].__name__}"
            )
        cls.name = name
        _REGISTRY[name] = cls
        return cls

    return decorator


def available_datasets() -> list[str]:
    """Names make_dataset accepts."""
    return sorted(set(_MODULES) | set(_REGISTRY))


def make_dataset(cfg: DataConfig) -> RGBDDataset:
    """The loader for `cfg.dataset`, opened on `cfg.root` (DatasetError on unknown names or bad data)."""
    name = cfg.dataset
    if name not in _REGISTRY:
        module = _MODULES.get(name)
        if module is None:
            raise DatasetError(
                f"unknown dataset {name!r}; valid datasets: {', '.join(available_datasets())}"
            )
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as e:
            if e.name != module:  # a dependency of the loader is missing: not ours to hide
                raise
            raise DatasetError(
                f"dataset {name!r} is not available: module {module} is missing"
            ) from e
        if name not in _REGISTRY:
            raise DatasetError(f"module {module} did not register a dataset named {name!r}")
    return _REGISTRY[name](cfg)
