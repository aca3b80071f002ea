"""Time the same run in two source trees, interleaved, with the Open3D peer before and after.

    OMP_NUM_THREADS=1 python scripts/bench_compare.py OLD_TREE NEW_TREE --out DIR [--rounds 3] -- \
        configs/tum/fr1_xyz.yaml --preset fast --set data.root=../shared/data/tum_fr1_xyz_first150

A tree is a checkout holding neuv_slam/, configs/ and scripts/ (for a commit: `git worktree add
TREE COMMIT`, or `git archive COMMIT | tar x -C TREE`). The arguments after `--` go to
`python -m neuv_slam.run` in each tree, and to `scripts/peer_open3d.py --method model` in NEW_TREE
(paths in them are relative to the tree, so give data roots as absolute paths). The order is
peer, (old, new) x rounds, peer: each pair runs back to back, so a drift of the machine's speed
falls on both. This machine's speed swings by up to 40 % between runs of the same code, so read
the per-round ratios, not single FPS.

Printed and written to DIR/summary.json: each run's FPS and ATE, the new / old FPS ratio of each
round and their median, FPS / peer FPS (the mean of the two peer runs) of each tree, and whether
the two trees wrote identical trajectories in each round (`traj_est.txt` compared byte by byte:
what a change meant only for speed must show).
"""

from __future__ import annotations

import argparse
import filecmp
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

TREES = ("old", "new")


def schedule(rounds: int) -> list[tuple[str, int]]:
    """The runs in order, (who, round): the peer, then old and new per round, then the peer."""
    if rounds < 1:
        raise ValueError(f"bench_compare: rounds must be >= 1, got {rounds}")
    runs = [(tree, r) for r in range(1, rounds + 1) for tree in TREES]
    return [("peer", 0), *runs, ("peer", rounds + 1)]


def run_name(who: str, rnd: int) -> str:
    return f"{who}{rnd}"


def read_run(folder: Path) -> dict:
    """FPS and ATE [cm] of a finished run folder (its metrics.json)."""
    path = folder / "metrics.json"
    if not path.is_file():
        raise FileNotFoundError(f"{folder}: no metrics.json (the run did not finish; see its log)")
    m = json.loads(path.read_text())
    fps = m.get("timing", {}).get("fps")
    if fps is None:
        raise ValueError(f"{path}: no timing.fps")
    ate = m.get("ate", {}).get("rmse_cm")
    return {"fps": float(fps), "ate_cm": None if ate is None else float(ate)}


def summarise(out: Path, rounds: int) -> dict:
    """The figures of the runs of `schedule(rounds)` under out (see the module docstring)."""
    runs = {run_name(w, r): read_run(out / run_name(w, r)) for w, r in schedule(rounds)}
    peer = statistics.mean(runs[run_name("peer", r)]["fps"] for r in (0, rounds + 1))
    per_round = []
    for r in range(1, rounds + 1):
        old, new = (out / run_name(t, r) / "traj_est.txt" for t in TREES)
        same = old.is_file() and new.is_file() and filecmp.cmp(old, new, shallow=False)
        ratio = runs[run_name("new", r)]["fps"] / runs[run_name("old", r)]["fps"]
        per_round.append({"round": r, "new_over_old": ratio, "identical_trajectory": same})
    trees = {
        t: {
            "fps_median": statistics.median(
                runs[run_name(t, r)]["fps"] for r in range(1, rounds + 1)
            ),
            "over_peer": statistics.median(
                runs[run_name(t, r)]["fps"] / peer for r in range(1, rounds + 1)
            ),
        }
        for t in TREES
    }
    return {
        "runs": runs,
        "peer_fps_mean": peer,
        "rounds": per_round,
        "new_over_old_median": statistics.median(p["new_over_old"] for p in per_round),
        "trees": trees,
    }


def _command(who: str, args: list[str], folder: Path) -> list[str]:
    if who == "peer":
        return [
            sys.executable,
            "scripts/peer_open3d.py",
            *args,
            "--method",
            "model",
            "--output",
            str(folder),
        ]
    return [sys.executable, "-m", "neuv_slam.run", *args, "--output", str(folder)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("old", type=Path, help="source tree of the code to compare against")
    parser.add_argument("new", type=Path, help="source tree of the code measured (runs the peer)")
    parser.add_argument("--out", type=Path, required=True, help="folder for the run folders")
    parser.add_argument("--rounds", type=int, default=3)
    argv = sys.argv[1:]
    if "--" not in argv or argv.index("--") == len(argv) - 1:
        parser.error("give the run's arguments after --")
    cut = argv.index("--")
    args = parser.parse_args(argv[:cut])
    run_args = argv[cut + 1 :]
    trees = {"old": args.old.resolve(), "new": args.new.resolve(), "peer": args.new.resolve()}
    for t in TREES:
        if not (trees[t] / "neuv_slam").is_dir():
            parser.error(f"{trees[t]}: not a source tree (no neuv_slam/)")
    out = args.out.resolve()
    taken = [run_name(w, r) for w, r in schedule(args.rounds) if (out / run_name(w, r)).exists()]
    if taken:
        parser.error(f"{out}: already holds {', '.join(taken)}; give a new --out")
    out.mkdir(parents=True, exist_ok=True)
    for who, rnd in schedule(args.rounds):
        folder = out / run_name(who, rnd)
        cmd = _command(who, run_args, folder)
        # The tree's own package, whatever is installed.
        env = {**os.environ, "PYTHONPATH": str(trees[who])}
        log = out / f"{run_name(who, rnd)}.log"
        with log.open("w") as f:
            done = subprocess.run(cmd, cwd=trees[who], env=env, stdout=f, stderr=subprocess.STDOUT)
        if done.returncode != 0:
            sys.exit(f"bench_compare: {run_name(who, rnd)} failed ({done.returncode}), see {log}")
        print(f"{run_name(who, rnd)}: {read_run(folder)}", flush=True)
    summary = summarise(out, args.rounds)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(f"peer FPS (mean of before and after): {summary['peer_fps_mean']:.3f}")
    for p in summary["rounds"]:
        print(
            f"round {p['round']}: new / old {p['new_over_old']:.3f}, identical trajectory: "
            f"{p['identical_trajectory']}"
        )
    print(f"new / old, median of the rounds: {summary['new_over_old_median']:.3f}")
    for t, s in summary["trees"].items():
        print(f"{t}: median FPS {s['fps_median']:.3f}, {s['over_peer']:.3f} x the peer")


if __name__ == "__main__":
    main()
