"""The run folder's pictures, drawn with matplotlib's Agg canvas (no display, no pyplot state):
plots/trajectory.png and plots/render_%06d.png (names: runs/folder.py, PLOTS).

The trajectory figure shows the x-y plane in metres with equal aspect, the estimate rigidly aligned
onto ground truth as the ATE aligns it (metrics.trajectory.ate), and the position error over time
after that alignment; without ground truth, the estimate as tracked. The render figure shows input
and rendered colour and depth, one depth colour bar in metres for both, and |depth error| and
|colour error| clipped at DEPTH_ERROR_CLIP_M and COLOR_ERROR_CLIP.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import Colormap
from matplotlib.figure import Figure

from neuv_slam.runs.estimates import estimate_arrays, trajectory_metrics
from neuv_slam.slam.trajectory import Trajectory

__all__ = [
    "COLOR_ERROR_CLIP",
    "DEPTH_ERROR_CLIP_M",
    "plot_trajectory",
    "render_panels",
    "save_render_plot",
    "trajectory_plot_data",
]

DEPTH_ERROR_CLIP_M = 0.10  # |depth error| colour scale ends here (metres); larger errors saturate
COLOR_ERROR_CLIP = 0.25  # |colour error| (mean over channels, colour in [0, 1]) scale ends here


def trajectory_plot_data(
    traj: Trajectory, retime: bool, keyframes: dict[int, np.ndarray] | None = None
) -> dict:
    """What plot_trajectory draws: est_xy (N, 2) and, with ground truth for >= 3 frames, gt_xy
    (M, 2), t_s (M,) seconds since the first frame, err_cm (M,) position errors after the ATE's
    rigid alignment (the estimate drawn aligned) and ate_cm, the ATE RMSE. keyframes: as
    estimates.estimate_arrays (the trajectory of traj_est.tum)."""
    est, gt = estimate_arrays(traj, retime, keyframes)
    result = trajectory_metrics(traj, retime, keyframes)
    out: dict = {"est_xy": est[:, :2, 3], "aligned": result is not None}
    if result is None:
        return out
    T = np.asarray(result["T_align"])
    valid = np.isfinite(gt).all(axis=(1, 2))
    p_est = est[:, :3, 3] @ T[:3, :3].T + T[:3, 3]
    t = np.asarray(traj.timestamps, dtype=np.float64)
    out.update(
        est_xy=p_est[:, :2],
        gt_xy=gt[valid, :2, 3],
        t_s=t[valid] - t[0],
        err_cm=100.0 * np.linalg.norm(p_est[valid] - gt[valid, :3, 3], axis=1),
        ate_cm=float(result["rmse_cm"]),
    )
    return out


def _save(fig: Figure, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    # zlib level 1: 0.1 s less per render plot than the default 6, for files some 16 % larger.
    FigureCanvasAgg(fig).print_png(str(path), pil_kwargs={"compress_level": 1})


def plot_trajectory(
    path: Path,
    traj: Trajectory,
    retime: bool,
    size: int = 640,
    keyframes: dict[int, np.ndarray] | None = None,
) -> None:
    """plots/trajectory.png: the x-y path (start o, end x) and, with GT, the error over time.

    size: the figure's height in pixels (its width is twice that with the error panel);
    keyframes: as estimates.estimate_arrays (the trajectory of traj_est.tum).
    """
    data = trajectory_plot_data(traj, retime, keyframes)
    has_gt = "gt_xy" in data
    dpi = 100
    fig = Figure(figsize=((2 if has_gt else 1.1) * size / dpi, size / dpi), dpi=dpi)
    axes = fig.subplots(1, 2 if has_gt else 1, squeeze=False)[0]
    ax = axes[0]
    if has_gt:
        ax.plot(*data["gt_xy"].T, color="tab:green", lw=1.5, label="ground truth")
    label = "estimate (rigidly aligned to GT)" if data["aligned"] else "estimate"
    ax.plot(*data["est_xy"].T, color="tab:red", lw=1.5, label=label)
    for xy, colour in ((data["est_xy"], "tab:red"), (data.get("gt_xy"), "tab:green")):
        if xy is not None and len(xy):
            ax.plot(*xy[0], "o", color=colour, ms=7, mfc="none")
            ax.plot(*xy[-1], "x", color=colour, ms=8, mew=2)
    ax.plot([], [], "ko", mfc="none", label="start")
    ax.plot([], [], "kx", mew=2, label="end")
    ax.set(xlabel="x [m]", ylabel="y [m]", aspect="equal")
    ax.set_adjustable("datalim")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    title = f"trajectory, x-y plane ({len(data['est_xy'])} frames)"
    ax.set_title(title + (f"\nATE RMSE {data['ate_cm']:.2f} cm" if has_gt else ""))
    if has_gt:
        ax = axes[1]
        ax.plot(data["t_s"], data["err_cm"], color="tab:blue", lw=1.2)
        ax.axhline(data["ate_cm"], color="tab:gray", ls="--", lw=1, label="RMSE")
        ax.set(
            xlabel="time since the first frame [s]", ylabel="position error [cm]", ylim=(0, None)
        )
        ax.set_title("position error after the ATE's rigid alignment")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    _save(fig, path)


def render_panels(
    rgb: np.ndarray, depth: np.ndarray, rgb_ref: np.ndarray, depth_ref: np.ndarray
) -> dict:
    """The render figure's data: depth_max (m, the shared depth scale: the input's 99th
    percentile), depth_error (H, W) |rendered - input| m clipped at DEPTH_ERROR_CLIP_M, NaN where
    either depth is 0, and color_error (H, W) mean |rendered - input| clipped at COLOR_ERROR_CLIP."""
    valid_ref = depth_ref > 0
    dmax = float(np.percentile(depth_ref[valid_ref], 99)) if valid_ref.any() else 1.0
    both = valid_ref & (depth > 0)
    derr = np.where(both, np.minimum(np.abs(depth - depth_ref), DEPTH_ERROR_CLIP_M), np.nan)
    cerr = np.minimum(np.abs(np.clip(rgb, 0, 1) - rgb_ref).mean(axis=2), COLOR_ERROR_CLIP)
    return {"depth_max": dmax, "depth_error": derr, "color_error": cerr}


def save_render_plot(
    path: Path, rgb: np.ndarray, depth: np.ndarray, rgb_ref: np.ndarray, depth_ref: np.ndarray
) -> None:
    """plots/render_%06d.png: input | rendered | error, colour above depth.

    rgb, rgb_ref: (H, W, 3) in [0, 1]; depth, depth_ref: (H, W) metres, 0 = none (shown black).
    """
    data = render_panels(rgb, depth, rgb_ref, depth_ref)
    h, w = depth.shape
    fig = Figure(figsize=(3 * 3.6 + 1.5, 2 * 3.6 * h / w + 0.6), dpi=100)
    # A fixed grid, not a layout engine (constrained layout took 0.2 s more per plot):
    # panels in columns 0, 1, 4, colour bars in 2 (depth, second row) and 5, 3 keeps the depth
    # bar's labels off the error panel.
    grid = fig.add_gridspec(
        2,
        6,
        width_ratios=[1, 1, 0.05, 0.12, 1, 0.05],
        wspace=0.1,
        hspace=0.12,
        left=0.01,
        right=0.95,
        bottom=0.02,
        top=0.93,
    )
    ax = np.array([[fig.add_subplot(grid[r, c]) for c in (0, 1, 4)] for r in range(2)])
    ax[0, 0].imshow(np.clip(rgb_ref, 0, 1))
    ax[0, 1].imshow(np.clip(rgb, 0, 1))
    cerr = ax[0, 2].imshow(data["color_error"], cmap="magma", vmin=0, vmax=COLOR_ERROR_CLIP)
    depth_cmap = _masked_cmap("turbo", "black")
    for a, d in ((ax[1, 0], depth_ref), (ax[1, 1], depth)):
        shown = a.imshow(
            np.where(d > 0, d, np.nan), cmap=depth_cmap, vmin=0, vmax=data["depth_max"]
        )
    derr = ax[1, 2].imshow(
        data["depth_error"], cmap=_masked_cmap("viridis", "0.6"), vmin=0, vmax=DEPTH_ERROR_CLIP_M
    )
    titles = [
        ["input colour", "rendered colour", f"|colour error| (clipped at {COLOR_ERROR_CLIP:g})"],
        [
            "input depth",
            "rendered depth",
            f"|depth error| [m], clipped at {DEPTH_ERROR_CLIP_M * 100:g} cm",
        ],
    ]
    for a, t in zip(ax.flat, (t for row in titles for t in row), strict=True):
        a.set_title(t, fontsize=9)
        a.set_xticks([])
        a.set_yticks([])
    fig.colorbar(cerr, cax=fig.add_subplot(grid[0, 5]), extend="max")
    fig.colorbar(shown, cax=fig.add_subplot(grid[1, 2]), label="depth [m]")
    fig.colorbar(derr, cax=fig.add_subplot(grid[1, 5]), label="[m]", extend="max")
    _save(fig, path)


def _masked_cmap(name: str, bad: str) -> Colormap:
    # NaN pixels: no depth (black) or no comparison (grey).
    return colormaps[name].with_extremes(bad=bad)
