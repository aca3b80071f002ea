"""The run configuration's schema: one typed dataclass per section, defaults and units in the
comments (loaded by neuv_slam.config, checked by neuv_slam.config_checks)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Literal

__all__ = [
    "Config",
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
]


@dataclass
class SyntheticConfig:
    seed: int = 0  # scene generator seed (layout, textures, camera path)
    n_frames: int = 120  # frames rendered along the camera path
    width: int = 320  # image width, pixels
    height: int = 240  # image height, pixels
    fov_deg: float = 70.0  # horizontal field of view, degrees
    depth_noise: float = 0.0  # std of Gaussian depth noise, metres
    hole_fraction: float = 0.0  # fraction of depth pixels set invalid (0 = none)
    cache_dir: str = "~/.cache/neuv_slam/synthetic"  # where generated scenes are kept and reused


@dataclass
class RosbagConfig:
    # Topics of a ROS 1 .bag or ROS 2 bag folder; "" = the one topic of its kind (colour: rgb8, bgr8,
    # mono8 or compressed colour; depth: 16UC1 or 32FC1, raw or compressedDepth).
    color_topic: str = ""  # sensor_msgs Image or CompressedImage of the colour camera
    depth_topic: str = ""  # depth registered to the colour camera (e.g. aligned_depth_to_color)
    camera_info_topic: str = ""  # sensor_msgs CameraInfo of the colour camera ("" = auto)
    # Optional ground truth: a PoseStamped or TransformStamped topic of the colour camera's optical
    # frame in the world, or a TUM trajectory file (timestamp tx ty tz qx qy qz qw); not both.
    pose_topic: str = ""
    gt_file: str = ""


@dataclass
class DataConfig:
    dataset: Literal["replica", "scannet", "tum", "folder", "synthetic", "rosbag", "realsense"] = (
        "synthetic"  # loader name
    )
    # dataset folder (unused by synthetic); rosbag: a ROS 1 .bag or ROS 2 bag folder; realsense: a
    # RealSense Viewer .bag, "live" or a camera's serial number
    root: str = ""
    start: int = 0  # first frame of the sequence used (index into the full sequence)
    stride: int = 1  # use every stride-th frame
    max_frames: int = -1  # number of frames used after slicing (-1 = all)
    downscale: int = 1  # integer image shrink factor; intrinsics scaled as floats
    fx: float | None = (
        None  # focal length override, pixels (full resolution, before crop/downscale)
    )
    fy: float | None = None  # focal length override, pixels
    cx: float | None = None  # principal point override, pixels
    cy: float | None = None  # principal point override, pixels
    depth_scale: float | None = None  # raw depth units per metre override (None = dataset default)
    max_depth: float = 0.0  # depth beyond this is set invalid, metres (0 = keep all)
    crop_edge: int = 0  # pixels cropped at each border before downscaling (intrinsics shifted)
    max_time_diff: float = 0.02  # TUM / ROS bag rgb/depth/GT association tolerance, seconds
    undistort: bool = False  # undistort rgb and depth with the lens distortion before use
    distortion: list[float] | None = None  # OpenCV coefficients k1 k2 p1 p2 [k3] (None = dataset's)
    prefetch: int = 2  # frames loaded ahead in a background thread (0 = off; live sources: off)
    synthetic: SyntheticConfig = dataclasses.field(
        default_factory=SyntheticConfig
    )  # built-in scene options
    rosbag: RosbagConfig = dataclasses.field(default_factory=RosbagConfig)  # ROS bag options


@dataclass
class MapConfig:
    voxel_size: float = 0.2  # sparse voxel edge, metres (dense voxels have half this edge)
    multires: bool = True  # allocate dense voxels at Canny edge points (False = sparse only)
    canny_low: float = 30  # Canny lower hysteresis threshold, 8-bit grey levels
    canny_high: float = 60  # Canny upper hysteresis threshold, 8-bit grey levels
    point_stride: int = 4  # pixel subsampling when allocating voxels from a frame
    initial_capacity: int = 4096  # initial voxel/vertex table capacity (grows by doubling)
    # A frame that would allocate more new voxels than this is not integrated nor mapped (with a
    # warning; 0 = no cap). A frame can allocate at most 3 voxels per sampled point whatever its
    # pose; the fast preset's first frames allocated 2.0-3.1k and later frames at most 1.0k on
    # the excerpts (docs/results.md). A wrong pose that passed the guard, or garbage depth, must
    # not grow the map by a room.
    max_new_voxels: int = 20000


@dataclass
class FieldConfig:
    feature_dim: int = 16  # colour feature channels per vertex
    # Hidden width of the colour MLP; 192 (the paper's 0.15 MB) was measured: docs/results.md.
    decoder_hidden: int = 32
    decoder_layers: int = 3  # layers of the colour MLP
    sdf_activation: Literal["post", "pre", "none"] = (
        "post"  # tanh after/before interpolation, or none
    )
    sdf_init: Literal["depth", "zero"] = "depth"  # new vertex SDF from the observed depth, or zero


@dataclass
class RenderConfig:
    step_size: float = 0.1  # ray sampling step, fraction of the voxel edge of each level
    truncation: float = 0.05  # SDF truncation distance, metres
    max_samples: int = 96  # samples per ray at most
    max_depth: float = 10.0  # far bound where depth is unknown, metres
    # sigma of the render weight sigm(s/sigma) sigm(-s/sigma), metres (0 = truncation, the paper's)
    sharpness: float = 0.0
    # weight only samples within this many truncations of the first surface crossing (0 = all):
    # the paper's exclusion of points between the surface and the camera
    surface_band: float = 1.0
    # training rays (known depth) start this many metres in front of the observed surface (0 = camera)
    near_margin: float = 0.0


@dataclass
class LossConfig:
    rgb: float = 0.5  # weight of the colour term (L1 in tracking, mapping.color_loss in mapping)
    depth: float = 1.0  # weight of the depth L1 loss
    sdf: float = 5000.0  # weight of the SDF loss inside the truncation band
    free_space: float = 10.0  # weight of the free-space loss in front of the band
    # Depth and SDF terms of a ray weighted by (observed distance)^-p, mean 1 over the batch
    # (render/losses.depth_noise_weights); 2 matches structured-light noise (sigma ~ z^2); 0 = off.
    depth_noise_power: float = 0.0


@dataclass
class TrackingConfig:
    # paper: Adam on the pose twist, as the paper (lr, lr_rot, lr_final, beta1 below);
    # gauss_newton: Levenberg-Marquardt steps on the per-ray losses (slam.gauss_newton; damping)
    method: Literal["paper", "gauss_newton"] = "gauss_newton"
    iters: int = 30  # optimisation iterations per frame
    rays: int = 1024  # rays sampled per iteration
    lr: float = 0.01  # Adam learning rate of the pose's translation update (metres)
    lr_rot: float = 0.01  # Adam learning rate of the pose's rotation update (radians)
    lr_final: float = 0.1  # the rate decays exponentially to lr x lr_final at the last iteration
    beta1: float = 0.5  # Adam's momentum (0.9 overshoots within 10-30 iterations)
    # gauss_newton: Marquardt's initial lambda (x diag of J^T J). 1 rather than 0.01: the per-ray
    # model overshoots, and from 0.01 most first steps were undone (TUM excerpt: 37 % of first
    # steps kept, against 81 %); better on 5 of 6 rows of docs/results.md, "2026-12-17 (evening)".
    damping: float = 1.0
    border: int = 20  # pixels ignored at each image border when sampling rays
    # Initial pose guesses: zero, the last pose (the paper); constant_velocity, the last motion
    # repeated, then the last pose; odometry, the last tracked frame's pose moved by depth-to-depth
    # ICP (slam.odometry), then the last pose; auto, the method's own: zero for paper, odometry for
    # gauss_newton. The tracker starts from the guess that fits the frame best.
    motion: Literal["auto", "zero", "constant_velocity", "odometry"] = "auto"
    outlier_factor: float = 10.0  # rays with depth error above factor x median are ignored
    # stop when an iteration moves the pose by less than this in every se(3) coordinate
    # (metres of translation, radians of rotation)
    early_stop: float = 1e-5
    # gauss_newton: also stop at a kept step that lowers the loss by less than this fraction (0 =
    # off). 1e-3 on the fast preset: 7-8 iterations instead of 10 at the same ATE on slow motion,
    # but worse under fast motion (docs/results.md, "2026-12-17 (evening)"), so off by default.
    stall_tol: float = 0.0
    # gauss_newton: the rays' samples are drawn anew (render.sampling.sample_rays) only once the
    # pose is this far (metres: translation + rotation x median depth) from where they were
    # drawn; until then they move with the camera (relocate_samples), which costs a fraction of
    # drawing them. 0 = drawn at every iteration.
    resample_m: float = 0.0
    # Point-to-SDF Gauss-Newton steps (slam.sdf_align) on sdf_points of the frame's depth pixels
    # before the rendering iterations, kept when they lower the tracking loss; 0 = off (the paper).
    sdf_iters: int = 0
    sdf_points: int = 4096
    # Frame-to-model RGB-D odometry (slam.model_odometry: the map rendered at the guess, at most
    # 160 px wide, and Open3D's multi-scale hybrid odometry aligning the frame to it) as one more
    # start: "retry", for the guard's retries of an implausible frame; "always", at every frame
    # (a render a frame: ~0.1 s at 80x60, ~0.5 s at 160x120 on CPU); "off". Needs open3d. From 6
    # cm / 6 degree starts on the tracker test's map, 11 of 12 converge with it and 5 of 12
    # without (docs/results.md, "2026-12-17 (small hours, later)"). No run of the six rows there
    # has a retry, so "retry" would change none of them; "off" stays the default until a
    # sequence with lost frames is measured.
    model_start: Literal["off", "retry", "always"] = "off"
    # Loss of tracking (slam.guard): a frame is implausible when its final loss and its median
    # depth residual exceed these many times their running medians (0 = off), when fewer than
    # min_hits of its rays hit the map, or when it is more than max_step_m / max_step_deg from
    # the last frame's pose; it is retried from the other start candidates, then kept at the
    # motion model's prediction and neither mapped nor made a keyframe.
    lost_loss_factor: float = 5.0
    lost_resid_factor: float = 5.0
    min_hits: float = 0.2
    max_step_m: float = 0.5
    max_step_deg: float = 45.0
    device: str | None = None  # tracker device (None = top-level device)


@dataclass
class MappingConfig:
    iters: int = 15  # optimisation iterations per mapping step
    rays: int = 2048  # rays sampled per iteration over the window
    # Vertex rates are twice Vox-Fusion's (0.005, 0.02), for lazy Adam (vertex_optimizer below): a
    # vertex moves only on the steps that touch it, where dense Adam keeps moving it on momentum.
    # With vertex_optimizer: adam, use Vox-Fusion's rates.
    lr_field: float = 0.01  # learning rate of the voxel SDF values
    lr_feature: float = 0.04  # learning rate of the voxel colour features
    lr_decoder: float = 0.01  # Adam learning rate of the colour decoder
    lr_pose: float = 0.001  # Adam learning rate of keyframe pose updates
    # Colour term of the mapping loss: mse, mean squared error (what PSNR measures), or l1, as
    # Vox-Fusion (tracking always uses l1, robust to what the map cannot explain). Measured with mse
    # against l1: Replica room0 excerpt 26.84 against 25.93 dB (ATE 0.09 against 0.08 cm; both with
    # 300 fixed-rate refinement steps), the fitting test's held-out frames 20.3 against 18.7 dB;
    # docs/results.md, "Colour term of mapping".
    color_loss: Literal["mse", "l1"] = "mse"
    first_iters: int = 100  # iterations on the first frame
    # Global refinement after the last frame: at most this many iterations over all keyframes,
    # their poses (but the first) refined with the map, rates decaying (Mapper.refine_keyframes;
    # not in the paper, 0 = off). It over-fits the keyframes' kept pixels on small images: lower it
    # there (docs/results.md).
    final_iters: int = 1500
    # ... and only as many as draw each kept keyframe pixel this many times on average, so a short
    # run (few keyframes) refines briefly (Mapper.refinement_steps; 0 = always final_iters). 76
    # leaves the runs of docs/results.md at their cap (built-in scene, Replica and TUM excerpts).
    final_visits: float = 76.0
    # ... and at most this many times mapping.iters per mapped frame, so that a short run's
    # refinement is short too (0 = no such bound; Mapper.refinement_steps).
    final_share: float = 1.0
    every: int = 1  # map every n-th tracked frame
    window: int = 4  # keyframes optimised with the current frame
    keyframe_policy: Literal["interval", "overlap"] = "overlap"  # how keyframes are chosen
    keyframe_interval: int = 10  # frames between keyframes (interval policy)
    keyframe_overlap: float = 0.7  # new keyframe when overlap with the last drops below (overlap)
    refine_poses: bool = True  # optimise keyframe poses (all but the first) while mapping
    keyframe_pixel_fraction: float = 0.05  # share of a keyframe's valid pixels kept for mapping
    # Optimiser of the vertex SDF values and features. sparse_adam: torch.optim.SparseAdam's update
    # (slam.row_adam, the same values) on the rows a batch touched (lazy Adam: unseen vertices keep their values and moments; cost follows
    # the batch, so a mapping step costs the same in a room and in a building). adam: dense Adam over
    # every allocated vertex, as Vox-Fusion (cost follows the map).
    vertex_optimizer: Literal["sparse_adam", "adam"] = "sparse_adam"
    device: str | None = None  # mapper device (None = top-level device)


@dataclass
class SlamConfig:
    mode: Literal["sequential", "multiprocess"] = "sequential"  # one process, or tracker + mapper
    max_lag: int = 2  # frames the tracker may run ahead of the mapper (multiprocess)


@dataclass
class OutputConfig:
    dir: str = ""  # run folder ("" = outputs/<name>/<YYYYmmdd-HHMMSS>)
    mesh_spacing: float = 0.02  # marching-cubes grid spacing, metres
    render_frames: int = 3  # rendered-vs-real pictures saved
    save_checkpoint: bool = True  # write the map checkpoint at the end
    # true: the trajectory files and ATE hold the tracked poses (the camera's at the depth images'
    # times) interpolated to the colour timestamps; false: the poses as tracked, stamped with the
    # colour timestamps, as NICE-SLAM, Vox-Fusion and the paper report TUM. Changes only datasets
    # whose two images have different timestamps (TUM); slam/outputs.estimate_arrays.
    retime_trajectory: bool = False
    # Live view with rerun (pip install 'neuv-slam[viewer]'; sequential mode): "rerun" spawns the
    # viewer (also `--viewer`); rerun_file saves a recording (.rrd, relative to the run folder).
    viewer: Literal["off", "rerun"] = "off"
    rerun_file: str = ""
    viewer_render_every: int = (
        25  # frames between rendered views logged (0 = none; ~1 s each on CPU)
    )
    viewer_voxels_every: int = 10  # frames between voxel centres logged (0 = none)


@dataclass
class EvalConfig:
    gt_mesh: str = ""  # ground-truth mesh for reconstruction metrics ("" = none)
    render_every: int = 5  # rendering metrics on every n-th frame
    convergence_every_s: float = 0.0  # render a fixed view every this many seconds (0 = off)
    # Same-training-volume rendering (paper Table 5): right after mapping every n-th processed
    # frame, render it at its pose (0 = off). Off by default: on CPU one 320x240 render takes ~4 s,
    # which nearly doubles a fast-preset demo run (docs/ablations.md); 10 = the paper's interval.
    same_volume_every: int = 0


@dataclass
class Config:
    device: str = "cpu"  # torch device: cpu, cuda, cuda:N
    seed: int = 0  # random seed of the run
    name: str = ""  # run name ("" = the config file's stem)
    data: DataConfig = dataclasses.field(default_factory=DataConfig)
    map: MapConfig = dataclasses.field(default_factory=MapConfig)
    field: FieldConfig = dataclasses.field(default_factory=FieldConfig)
    render: RenderConfig = dataclasses.field(default_factory=RenderConfig)
    loss: LossConfig = dataclasses.field(default_factory=LossConfig)
    tracking: TrackingConfig = dataclasses.field(default_factory=TrackingConfig)
    mapping: MappingConfig = dataclasses.field(default_factory=MappingConfig)
    slam: SlamConfig = dataclasses.field(default_factory=SlamConfig)
    output: OutputConfig = dataclasses.field(default_factory=OutputConfig)
    eval: EvalConfig = dataclasses.field(default_factory=EvalConfig)
