"""Forward + backward time of rendering rays from hashMV maps of growing size (issue 3's benchmark).

The 1x map is built from a few frames of the built-in synthetic scene (seed 0), rendered in memory: depth
back-projected with the GT poses, Canny edge points first, as the mapper allocates. The 10x and 100x maps add
9 and 99 copies of exactly the same voxels, 1 km apart, so the rays (random pixels of a frame of the
original room) meet the same local structure and only the size of the hash tables and parameter tensors
grows. One step = sample_rays + render_samples (field query, compositing) + total_loss, then backward; the median of
``--iters`` timed steps after ``--warmup`` is reported per map and ray count, with the time of each stage
(sampling; field query, rendering and loss; backward), plus the per-ray cost ratio largest / smallest map
(target <= 1.5) for the whole step and for each stage. The optimiser step the mapper takes after it
(``--vertex-optimizer``, as ``mapping.vertex_optimizer``) is timed apart, as ``opt_step_ms``. Configurations are timed round robin with the same
rays, so load from other processes on a shared machine spreads over all of them.

    python scripts/bench_render.py --out bench_render.json
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from neuv_slam.config import MappingConfig
from neuv_slam.datasets.synthetic import make_scene, synthetic_intrinsics
from neuv_slam.datasets.synthetic.scene import render_view
from neuv_slam.field.vdf import VoxelField, sdf_from_depth
from neuv_slam.geometry import backproject_depth, pixel_rays, transform_points
from neuv_slam.map import HashMV, edge_mask
from neuv_slam.metrics.timing import cpu_model
from neuv_slam.render import LossWeights, render_samples, sample_rays, total_loss
from neuv_slam.slam.mapper import field_optimizers

TILE_SPACING = 1000.0  # metres between copies: a multiple of every voxel edge, far beyond any ray
TRUNCATION = 0.05
FAR_MARGIN = 0.1  # metres beyond the observed depth, as tracking and mapping sample
STAGES = ("sample_ms", "field_render_loss_ms", "backward_ms", "opt_step_ms")


def scene_frames(indices: list[int], width: int, height: int):
    """(depth (H, W) metres, rgb (H, W, 3), c2w (4, 4)) float32 tensors of the frames at these indices."""
    scene, path = make_scene(0)
    k = synthetic_intrinsics(width, height, 70.0)
    poses = path.poses(max(indices) + 1)
    frames = []
    for c2w in poses[indices]:
        depth, rgb = render_view(scene, c2w, k)
        frames.append(
            (
                torch.from_numpy(depth).float(),
                torch.from_numpy(rgb).float(),
                torch.from_numpy(c2w).float(),
            )
        )
    return frames, k


def build_tile(frames, k) -> HashMV:
    m = HashMV(0.2)
    for depth, rgb, c2w in frames:
        pts = transform_points(c2w, backproject_depth(depth, k.fx, k.fy, k.cx, k.cy)).reshape(-1, 3)
        edge = torch.as_tensor(edge_mask(rgb.numpy().astype(np.float64))).reshape(-1)
        ok = depth.reshape(-1) > 0
        m.allocate(pts[ok].double(), edge[ok])
    return m


def representative_points(m: HashMV) -> tuple[torch.Tensor, torch.Tensor]:
    """Points whose allocation into an empty map recreates exactly m's voxels: every dense voxel's centre
    as an edge point, then for every sparse voxel the centre of a sub-cell no dense voxel covers."""
    dense = (m.dense_keys.double() + 0.5) * m.dense_size
    sub = 2 * m.sparse_keys[:, None, :] + torch.tensor(
        [[i, j, l] for i in (0, 1) for j in (0, 1) for l in (0, 1)]
    )
    free = m.lookup_voxels(1, sub.reshape(-1, 3)).reshape(-1, 8) < 0
    first = torch.argmax(free.to(torch.int8), dim=1)
    sparse = (sub[torch.arange(sub.shape[0]), first].double() + 0.5) * m.dense_size
    pts = torch.cat([dense, sparse])
    edge = torch.cat(
        [torch.ones(len(dense), dtype=torch.bool), torch.zeros(len(sparse), dtype=torch.bool)]
    )
    return pts, edge


def tiled_map(pts: torch.Tensor, edge: torch.Tensor, copies: int) -> HashMV:
    side = int(np.ceil(np.sqrt(copies)))
    offsets = torch.tensor([[i % side, i // side, 0] for i in range(copies)], dtype=torch.float64)
    all_pts = (pts[None] + TILE_SPACING * offsets[:, None]).reshape(-1, 3)
    m = HashMV(0.2, initial_capacity=max(4096, 2 * len(all_pts)))
    m.allocate(all_pts, edge.repeat(copies))
    return m


def make_field(m: HashMV, frame, k, vertex_optimizer: str):
    """The field (SDF from the frame's depth) and the mapper's optimisers for it."""
    sparse = vertex_optimizer == "sparse_adam"
    field = VoxelField(initial_capacity=max(1, m.num_vertices), sparse_grad=sparse)
    ids = torch.arange(m.num_vertices)
    depth, _, c2w = frame
    xyz = m.vertex_positions(ids)
    field.set_sdf(ids, sdf_from_depth(xyz, depth, k.fx, k.fy, k.cx, k.cy, c2w, TRUNCATION))
    # Learning rate 0: the step costs what it does in the mapper, and every configuration keeps
    # the same field.
    still = MappingConfig(lr_field=0.0, lr_feature=0.0, lr_decoder=0.0)
    return field, field_optimizers(field, still)


def one_step(m, field, optimizers, frame, k, n_rays: int, g: torch.Generator) -> dict:
    """One forward + backward on n_rays random pixels, then the optimiser step: milliseconds in total
    (forward + backward) and per stage, rays kept, valid samples."""
    depth, rgb, c2w = frame
    pix = torch.randint(0, k.width * k.height, (n_rays,), generator=g)
    u, v = pix % k.width, pix // k.width
    rays_o, rays_d, z_per_t = pixel_rays(u, v, k.fx, k.fy, k.cx, k.cy, c2w)
    t_gt = depth[v, u] / z_per_t
    near = torch.full_like(t_gt, 0.1)
    start = time.perf_counter()
    s = sample_rays(m, rays_o, rays_d, near, t_gt + FAR_MARGIN, jitter=g)
    sampled = time.perf_counter()
    out, sdf, at = render_samples(m, field, s, rays_o, rays_d, TRUNCATION)
    loss, _ = total_loss(
        out,
        sdf,
        s.t[at],
        at[0],
        rgb[v, u][s.ray_index],
        t_gt[s.ray_index],
        TRUNCATION,
        LossWeights(),
    )
    forward = time.perf_counter()
    loss.backward()
    end = time.perf_counter()
    for opt in optimizers:
        opt.step()
    stepped = time.perf_counter()
    for opt in optimizers:
        opt.zero_grad(set_to_none=True)
    return {
        "ms": (end - start) * 1e3,
        "sample_ms": (sampled - start) * 1e3,
        "field_render_loss_ms": (forward - sampled) * 1e3,
        "backward_ms": (end - forward) * 1e3,
        "opt_step_ms": (stepped - end) * 1e3,
        "kept": s.ray_index.numel(),
        "samples": int(s.valid.sum()),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--frames", type=int, default=12, help="frames allocated into the 1x map")
    ap.add_argument("--stride", type=int, default=30, help="path frames between allocated frames")
    ap.add_argument("--width", type=int, default=160)
    ap.add_argument("--height", type=int, default=120)
    ap.add_argument("--rays", type=int, nargs="+", default=[1024, 2048])
    ap.add_argument("--copies", type=int, nargs="+", default=[1, 10, 100])
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--iters", type=int, default=9)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (0 = torch's default)")
    ap.add_argument(
        "--vertex-optimizer",
        choices=("sparse_adam", "adam"),
        default=MappingConfig().vertex_optimizer,
        help="as mapping.vertex_optimizer (default: the config's default)",
    )
    ap.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    # Allocation frames every `stride` along the path; the rays come from one in between (not allocated).
    alloc = [args.stride * i for i in range(args.frames)]
    between = args.stride * (args.frames // 2) + args.stride // 2
    frames, k = scene_frames([*alloc, between], args.width, args.height)
    tile = build_tile(frames[:-1], k)
    pts, edge = representative_points(tile)
    test_frame = frames[-1]
    maps = {}
    for copies in args.copies:
        m = tiled_map(pts, edge, copies)
        assert m.num_sparse == copies * tile.num_sparse and m.num_dense == copies * tile.num_dense
        maps[copies] = (m, *make_field(m, test_frame, k, args.vertex_optimizer))
    # Round robin over the configurations, so that load from other processes hits all of them alike.
    configs = [(c, n) for c in args.copies for n in args.rays]
    runs = {cfg: [] for cfg in configs}
    for it in range(args.warmup + args.iters):
        for copies, n in configs:
            m, field, optimizers = maps[copies]
            # The same pixels and jitter for every map at one iteration.
            step = one_step(
                m, field, optimizers, test_frame, k, n, torch.Generator().manual_seed(it)
            )
            if it >= args.warmup:
                runs[(copies, n)].append(step)
    results = []
    for (copies, n), steps in runs.items():
        stats = maps[copies][0].memory_stats()
        ms = statistics.median(s["ms"] for s in steps)
        kept = statistics.mean(s["kept"] for s in steps)
        row = {
            "copies": copies,
            **{key: stats[key] for key in ("sparse_voxels", "dense_voxels", "vertices")},
            "rays": n,
            "ms_fwd_bwd_median": round(ms, 2),
            "ms_fwd_bwd_min": round(min(s["ms"] for s in steps), 2),
            "ms_per_1k_rays": round(ms / n * 1e3, 2),
            **{
                f"{stage}_median": round(statistics.median(s[stage] for s in steps), 2)
                for stage in STAGES
            },
            "rays_kept_mean": round(kept, 1),
            "samples_per_kept_ray": round(statistics.mean(s["samples"] for s in steps) / kept, 1),
        }
        results.append(row)
    lo, hi = min(args.copies), max(args.copies)
    ratio, stage_ratio = {}, {}
    for n in args.rays:
        small, big = (
            next(r for r in results if r["rays"] == n and r["copies"] == c) for c in (lo, hi)
        )
        ratio[str(n)] = round(big["ms_per_1k_rays"] / small["ms_per_1k_rays"], 3)
        stage_ratio[str(n)] = {
            stage: round(big[f"{stage}_median"] / small[f"{stage}_median"], 3) for stage in STAGES
        }
    report = {
        "cpu": cpu_model(),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "device": "cpu",
        "vertex_optimizer": args.vertex_optimizer,
        "scene": f"synthetic seed 0, frames {alloc} at {args.width}x{args.height}",
        "ray_frame": between,
        "iters": args.iters,
        "far": f"observed depth + {FAR_MARGIN} m",
        "results": results,
        f"per_ray_ratio_{hi}x_over_{lo}x": ratio,
        f"stage_ratio_{hi}x_over_{lo}x": stage_ratio,
    }
    text = json.dumps(report, indent=2)
    print(text)
    if args.out is not None:
        args.out.write_text(text + "\n")
    print(f"CPU: {report['cpu']}, {report['threads']} torch thread(s)")
    for n, r in ratio.items():
        print(
            f"{n} rays: per-ray cost {hi}x / {lo}x = {r} (target <= 1.5), stages {stage_ratio[n]}"
        )


if __name__ == "__main__":
    main()
