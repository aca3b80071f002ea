"""Command line: `python -m neuv_slam.run CONFIG [--output DIR] [--set KEY=VALUE ...] [--preset NAME]`.

Everything about the input is checked before the run folder is created (config, dataset, frame 0,
device), so a bad input leaves nothing behind. The run folder gets the resolved `config.yaml` (with the
git commit) at the start; `metrics.json` gets `"complete": true` only when the run finished: a folder
without it is not a finished run.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from neuv_slam.config import Config, ConfigError, config_to_dict, load_config, save_config
from neuv_slam.datasets import DatasetError, RGBDDataset, make_dataset
from neuv_slam.datasets.realsense import is_live_root
from neuv_slam.runs.folder import (
    CheckpointError,
    Interrupted,
    RunFailed,
    is_complete,
    load_checkpoint,
)

__all__ = ["add_config_options", "build_parser", "main"]

CONFIG_FILE = "config.yaml"
# Median depth of frame 0 outside this range (metres) means the depth scale is wrong, not the scene.
PLAUSIBLE_DEPTH = (0.3, 20.0)


def add_config_options(parser: argparse.ArgumentParser) -> None:
    """--set KEY=VALUE (repeatable, into `overrides`) and --preset NAME, as load_config takes them."""
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config value, dotted key, typed by the schema (repeatable), "
        "e.g. --set mapping.iters=20 --set data.root=PATH --set device=cuda",
    )
    parser.add_argument(
        "--preset",
        metavar="NAME",
        help="merge configs/presets/NAME.yaml over the config before the --set overrides "
        "(e.g. fast)",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m neuv_slam.run",
        description="Run NeuV-SLAM on an RGB-D sequence described by a YAML config.",
        epilog="Example: python -m neuv_slam.run configs/tum/fr1_xyz.yaml "
        "--set data.root=data/TUM/rgbd_dataset_freiburg1_xyz --set data.max_frames=100",
    )
    parser.add_argument(
        "config",
        nargs="?",
        help="YAML config file (e.g. configs/demo.yaml); optional with --resume, "
        "which then uses RUN_DIR/config.yaml",
    )
    parser.add_argument(
        "--output",
        metavar="DIR",
        help="run folder (default: output.dir, else outputs/<name>/<YYYYmmdd-HHMMSS>/); "
        "must not already hold a run",
    )
    add_config_options(parser)
    parser.add_argument(
        "--viewer",
        action="store_true",
        help="show the run live in the rerun viewer (same as --set output.viewer=rerun)",
    )
    parser.add_argument(
        "--resume",
        metavar="RUN_DIR",
        help="continue an unfinished run in RUN_DIR, with its saved config (plus any --set)",
    )
    return parser


def _open_log(path: Path) -> logging.Handler:
    handler = logging.FileHandler(path)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    logger = logging.getLogger("neuv_slam")
    logger.setLevel(logging.INFO)
    logger.addHandler(handler)
    return handler


def _close_log(handler: logging.Handler) -> None:
    logging.getLogger("neuv_slam").removeHandler(handler)
    handler.close()


def _git_commit() -> str:
    repo = Path(__file__).resolve().parent.parent
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=repo, capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=repo,
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return commit + ("-dirty" if dirty else "")


def _check_device(cfg: Config) -> None:
    for key, dev in [
        ("device", cfg.device),
        ("tracking.device", cfg.tracking.device),
        ("mapping.device", cfg.mapping.device),
    ]:
        if dev == "mps" and not torch.backends.mps.is_available():
            raise ConfigError(f"{key}={dev} but torch.backends.mps.is_available() is False")
        if dev is None or not dev.startswith("cuda"):
            continue
        if not torch.cuda.is_available():
            raise ConfigError(f"{key}={dev} but torch.cuda.is_available() is False")
        index = int(dev.partition(":")[2] or 0)
        if index >= torch.cuda.device_count():
            raise ConfigError(f"{key}={dev} but only {torch.cuda.device_count()} CUDA device(s)")


def _check_output(out_dir: Path) -> None:
    """The run folder can be created and written; checked before anything is created."""
    if out_dir.exists() and not out_dir.is_dir():
        raise ConfigError(f"output folder {out_dir} is an existing file; expected a folder")
    existing = next(p for p in (out_dir, *out_dir.absolute().parents) if p.exists())
    if not existing.is_dir():
        raise ConfigError(f"cannot create output folder {out_dir}: {existing} is a file")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise ConfigError(f"cannot write output folder {out_dir}: {existing} is not writable")


def _check_resume_data(cfg: Config, run_dir: Path) -> None:
    """A resumed run reads the same frames: refuse a data.* value that differs from the saved one."""
    saved = config_to_dict(load_config(run_dir / CONFIG_FILE))["data"]
    given = config_to_dict(cfg)["data"]

    def leaves(d: dict, prefix: str = "data.") -> dict:
        out = {}
        for k, v in d.items():
            out.update(leaves(v, f"{prefix}{k}.") if isinstance(v, dict) else {prefix + k: v})
        return out

    old, new = leaves(saved), leaves(given)
    for key in old:
        if old[key] != new[key]:
            raise ConfigError(
                f"--resume cannot change {key} (saved: {old[key]!r}, given: {new[key]!r})"
            )


def _check_first_depth(dataset: RGBDDataset, depth: np.ndarray) -> None:
    """Frame 0 has valid depth, and its median is in PLAUSIBLE_DEPTH; else a hint at the scale."""
    files = dataset.frame_files(0)
    where = f"frame 0 ({dataset.root / files['depth']})" if "depth" in files else "frame 0"
    valid = depth[depth > 0]
    if valid.size == 0:
        raise DatasetError(
            f"{where} has no valid depth (every pixel 0 or beyond data.max_depth); expected some > 0"
        )
    median = float(np.median(valid))
    lo, hi = PLAUSIBLE_DEPTH
    if not lo <= median <= hi:
        # The nearest power-of-ten rescale that brings the median to about 2 m.
        factor = 10.0 ** round(math.log10(median / 2.0))
        raise DatasetError(
            f"{where}: median depth {median:.4g} m, expected {lo:g}-{hi:g} m: check "
            f"data.depth_scale (raw units per metre, now {dataset.depth_scale:g}); "
            f"data.depth_scale={dataset.depth_scale * factor:g} would give {median / factor:.3g} m"
        )


def _prepare(args: argparse.Namespace) -> tuple[Config, RGBDDataset, Path]:
    """Load and check every input; raises ConfigError/DatasetError before anything is written."""
    if args.resume:
        out_dir = Path(args.resume)
        config_path = Path(args.config) if args.config else out_dir / CONFIG_FILE
        if not (out_dir / CONFIG_FILE).is_file():
            raise ConfigError(f"--resume {out_dir}: no {CONFIG_FILE} there (not a run folder)")
        if not (out_dir / "checkpoint.pt").is_file():
            raise ConfigError(f"--resume {out_dir}: no checkpoint.pt there (nothing to continue)")
        if is_complete(out_dir):
            raise ConfigError(f"--resume {out_dir}: that run already finished (metrics.json)")
        load_checkpoint(out_dir / "checkpoint.pt")  # refused before anything is touched
    elif args.config:
        config_path = Path(args.config)
    else:
        raise ConfigError("give a CONFIG file (or --resume RUN_DIR)")
    viewer = ["output.viewer=rerun"] if args.viewer else []
    cfg = load_config(config_path, [*args.overrides, *viewer], args.preset)
    _check_device(cfg)
    if cfg.data.dataset == "realsense" and is_live_root(cfg.data.root):
        if args.resume:
            raise ConfigError(f"--resume {args.resume}: a live camera's run cannot be continued")
        if cfg.slam.mode != "sequential":
            raise ConfigError(
                f"slam.mode={cfg.slam.mode}: a live camera (data.root={cfg.data.root!r}) needs "
                "slam.mode=sequential (the processes would each open the camera)"
            )
    if args.resume:
        out_dir = Path(args.resume)
        _check_resume_data(cfg, out_dir)
    elif args.output or cfg.output.dir:
        out_dir = Path(args.output or cfg.output.dir)
        if out_dir.is_dir() and any(out_dir.iterdir()):
            raise ConfigError(
                f"output folder {out_dir} is not empty; choose another or use --resume"
            )
    else:
        out_dir = Path("outputs") / cfg.name / time.strftime("%Y%m%d-%H%M%S")
    _check_output(out_dir)
    cfg.output.dir = str(out_dir)
    dataset = make_dataset(cfg.data)
    if len(dataset) == 0:
        raise DatasetError(f"{cfg.data.dataset} at {cfg.data.root!r}: no frames after slicing")
    # A first frame that loads, with depth at a plausible scale, is part of a valid input.
    _check_first_depth(dataset, dataset[0].depth)
    return cfg, dataset, out_dir


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the process exit code (0 ok, 2 bad input)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    try:
        cfg, dataset, out_dir = _prepare(args)
    except (ConfigError, DatasetError, CheckpointError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out_dir.mkdir(parents=True, exist_ok=True)
    if not args.resume:
        info = {
            "git_commit": _git_commit(),
            "command": " ".join(["python -m neuv_slam.run", *argv]),
            "started": time.strftime("%Y-%m-%dT%H:%M:%S"),
        }
        save_config(cfg, out_dir / CONFIG_FILE, extra=info)
    print(f"{cfg.name}: {len(dataset)} frames of {dataset.name} {dataset.sequence} -> {out_dir}")
    log_handler = _open_log(out_dir / "log.txt")
    # Imported here, not above: the two-process mode's children (spawn) import this module again
    # as their __main__, and the runner brings the outputs' meshing and plotting (1 s a process).
    from neuv_slam.runs.runner import run_slam

    try:
        metrics = run_slam(cfg, dataset, out_dir, resume=bool(args.resume))
    except (ConfigError, DatasetError, CheckpointError) as e:  # e.g. an image missing mid-run
        print(f"error: {e} (run folder {out_dir} left unfinished)", file=sys.stderr)
        return 2
    except Interrupted as e:
        print(f"interrupted: {e}", file=sys.stderr)
        return 130
    except RunFailed as e:  # outputs so far and a checkpoint are written: resumable
        print(f"error: {e}", file=sys.stderr)
        return 2 if isinstance(e.__cause__, ConfigError | DatasetError) else 1
    except RuntimeError as e:  # e.g. a failed tracker/mapper process: its traceback to log.txt
        logging.getLogger("neuv_slam").error("%s", e)
        lines = [ln.strip() for ln in str(e).strip().splitlines() if ln.strip()] or [repr(e)]
        cause = f" ({lines[-1]})" if len(lines) > 1 else ""
        print(
            f"error: {lines[0].rstrip(':')}{cause}; details in {out_dir / 'log.txt'}, run folder left "
            "unfinished",
            file=sys.stderr,
        )
        return 1
    finally:
        dataset.close()
        _close_log(log_handler)
    if "ate" in metrics:
        print(f"ATE RMSE {metrics['ate']['rmse_cm']:.2f} cm over {metrics['frames']} frames")
    timing = metrics["timing"]
    rate = f"{timing['fps']:.2f} FPS"
    if timing["refinement_s"] > 0:
        rate += f"; {timing['online_fps']:.2f} without the {timing['refinement_s']:.0f} s final refinement"
    print(f"finished: {out_dir} ({rate})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
