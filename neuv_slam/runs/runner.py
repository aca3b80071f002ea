"""`run_slam`: a whole sequence into a run folder, in the mode `slam.mode` names."""

from __future__ import annotations

from pathlib import Path

from neuv_slam.config import Config
from neuv_slam.datasets.base import RGBDDataset
from neuv_slam.runs.multiprocess import run_multiprocess
from neuv_slam.runs.sequential import run_sequential

__all__ = ["run_slam"]


def run_slam(cfg: Config, dataset: RGBDDataset, out_dir: Path, resume: bool = False) -> dict:
    """Process the sequence into `out_dir`: one process (`slam.mode: sequential`, deterministic)
    or a tracker and a mapper process (`multiprocess`). Returns metrics.json's content; raises
    runs.folder.Interrupted after Ctrl-C, with a checkpoint to `--resume` from."""
    if cfg.slam.mode == "multiprocess":
        return run_multiprocess(cfg, dataset, out_dir, resume)
    return run_sequential(cfg, dataset, out_dir, resume)
