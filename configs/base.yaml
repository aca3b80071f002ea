# The paper's settings (NeuV-SLAM on top of Vox-Fusion's defaults). Every other config inherits this file.
# The schema with units is neuv_slam/config.py; tests check this file equals its defaults.
device: cpu
seed: 0

data:
  dataset: synthetic
  start: 0
  stride: 1
  max_frames: -1
  downscale: 1
  max_depth: 0.0
  crop_edge: 0
  # Frames decoded in a background thread while the last one is processed (never for a live
  # camera): the same frames, 1-6 % more FPS on TUM fast (docs/results.md, "2026-12-18 (fourth session)").
  prefetch: 2

map:
  voxel_size: 0.2        # sparse voxels 0.2 m, dense voxels 0.1 m
  multires: true
  canny_low: 30
  canny_high: 60
  point_stride: 4
  initial_capacity: 4096
  max_new_voxels: 20000   # per frame; more: the frame is not integrated (config.py)

field:
  feature_dim: 16
  decoder_hidden: 32
  decoder_layers: 3
  sdf_activation: post   # tanh after trilinear interpolation (DVGO post-activation)
  sdf_init: depth

render:
  step_size: 0.1         # x voxel edge = 2 cm
  truncation: 0.05
  max_samples: 96
  max_depth: 10.0
  sharpness: 0.0          # 0 = truncation, as the paper's o_i
  surface_band: 1.0       # x truncation around the first surface crossing
  near_margin: 0.0        # training rays from the camera (the paper)

loss:
  rgb: 0.5
  depth: 1.0
  sdf: 5000.0
  free_space: 10.0
  depth_noise_power: 0.0   # 2 = weight rays by 1 / depth^2 (structured-light noise), see configs/tum

tracking:
  method: gauss_newton   # paper: Adam on the pose from the last pose, as in the paper
  iters: 30
  rays: 1024
  lr: 0.01
  lr_rot: 0.01
  lr_final: 0.1
  beta1: 0.5
  damping: 1.0
  border: 20
  motion: auto           # gauss_newton: odometry and the last pose; paper: the last pose
  outlier_factor: 10.0
  early_stop: 1.0e-5
  stall_tol: 0.0          # gauss_newton: stop at a kept step gaining less (config.py)
  resample_m: 0.0         # gauss_newton: samples drawn anew after this move (config.py)
  sdf_iters: 0            # point-to-SDF steps before rendering (config.py)
  sdf_points: 4096
  model_start: off        # frame-to-model RGB-D odometry start: off, retry, always (config.py)

mapping:
  iters: 15
  rays: 2048
  lr_field: 0.01         # twice Vox-Fusion's 0.005 / 0.02, for lazy Adam (see config.py)
  lr_feature: 0.04
  lr_decoder: 0.01
  lr_pose: 0.001
  color_loss: mse        # l1: Vox-Fusion's colour term (tracking keeps l1); see config.py
  first_iters: 100
  final_iters: 1500     # global refinement over all keyframes after the last frame (not in the paper),
  final_visits: 76      # at most, and fewer for few keyframes (config.py)
  final_share: 1.0      # and at most mapping.iters steps per mapped frame (config.py)
  every: 1
  window: 4
  keyframe_policy: overlap
  keyframe_interval: 10
  keyframe_overlap: 0.7
  refine_poses: true
  keyframe_pixel_fraction: 0.05
  vertex_optimizer: sparse_adam   # lazy Adam on the touched rows (adam: dense, as Vox-Fusion)

slam:
  mode: sequential
  max_lag: 2

output:
  mesh_spacing: 0.02
  render_frames: 3
  save_checkpoint: true
  retime_trajectory: false  # true: TUM poses moved from the depth to the colour timestamps

eval:
  render_every: 5
  same_volume_every: 0     # Table 5: 10 renders each 10th frame after its mapping step (slow on CPU)
