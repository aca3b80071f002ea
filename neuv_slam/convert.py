"""Command line: `python -m neuv_slam.convert SRC OUT [--set KEY=VALUE ...] [--preset NAME]`.

SRC is a config (as for neuv_slam.run) naming any supported dataset; its frames, as the run would
read them (sliced, undistorted, cropped, downscaled), are written to the folder OUT in the
own-folder layout (README "Your own data"; neuv_slam/datasets/folder_write.py), which
`data.dataset: folder` reads back frame for frame. OUT must be new or empty. On bad input one
`error:` line and exit status 2, with nothing written.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from tqdm import tqdm

from neuv_slam.config import ConfigError, load_config
from neuv_slam.datasets import DatasetError, make_dataset
from neuv_slam.datasets.folder_write import write_folder
from neuv_slam.run import add_config_options

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m neuv_slam.convert",
        description="Write the frames of any supported dataset as an own-data folder.",
        epilog="Example: python -m neuv_slam.convert configs/tum/fr1_xyz.yaml my_sequence "
        "--set data.dataset=rosbag --set data.root=recording.bag",
    )
    parser.add_argument("config", help="YAML config naming the source (data.dataset, data.root)")
    parser.add_argument("out", help="folder to write (new or empty)")
    add_config_options(parser)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the process exit code (0 ok, 2 bad input)."""
    args = build_parser().parse_args(list(sys.argv[1:] if argv is None else argv))
    out = Path(args.out)
    try:
        cfg = load_config(args.config, args.overrides, args.preset)
        if out.exists() and not (out.is_dir() and not any(out.iterdir())):
            raise ConfigError(f"output folder {out} exists and is not an empty folder")
        dataset = make_dataset(cfg.data)
        if len(dataset) == 0:
            raise DatasetError(f"{cfg.data.dataset} at {cfg.data.root!r}: no frames after slicing")
        dataset[0]  # a first frame that loads, before anything is written
    except (ConfigError, DatasetError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    with tqdm(total=len(dataset), desc="convert", unit="frame") as bar:
        try:
            dropped = write_folder(dataset, out, lambda _: bar.update(1))
        except DatasetError as e:  # e.g. an image unreadable mid-sequence
            print(f"error: {e} ({out} left incomplete)", file=sys.stderr)
            return 2
    if dropped:
        print(f"warning: {dropped} depth pixels beyond 65535 / depth_scale m written as 0")
    print(f"{len(dataset)} frames of {dataset.name} {dataset.sequence} -> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
