# TUM RGB-D (scripts/download_tum.sh SEQUENCE). Intrinsics and distortion of freiburg 1/2/3 are chosen from
# the folder name (rgbd_dataset_freiburgN_... or frN_...); data.fx/fy/cx/cy/distortion override them.
inherit_from: ../base.yaml

data:
  dataset: tum
  depth_scale: 5000.0
  max_time_diff: 0.02    # as TUM's associate.py
  undistort: true        # freiburg1/2 images are distorted; freiburg3 has zero coefficients (no-op)
  # Kinect v1 depth noise grows with z^2 (several cm beyond 3 m); ElasticFusion and the Open3D peer of
  # issue 4 cut at 3 m too. fr1_xyz, fast preset: ATE 4.42 cm with all depth, 3.93 at 4 m, 2.66 at 3 m.
  max_depth: 3.0

map:
  # The paper has no TUM setting. Its 0.2 / 0.1 m lattice (Replica, ScanNet) is coarse for TUM's desks
  # seen from 0.5-3 m: on fr1_xyz (excerpt, seeds 0 / 1 / 2) 0.1 / 0.05 m voxels, the fine preset's,
  # give ATE 1.75 / 1.78 / 1.78 cm against 2.15 / 1.93 / 2.32 (fast preset: 1.87 / 1.87 / 1.90 against
  # 2.22 / 2.19 / 2.13) for 3.6x the vertex memory; docs/results.md, "Voxel size on TUM".
  voxel_size: 0.1

output:
  mesh_spacing: 0.025    # a divisor of the 0.05 m dense voxel edge

loss:
  # Within the 3 m the noise still grows 9x from 1 m: depth and SDF terms of a ray weighted by
  # 1 / depth^2 (render/losses.depth_noise_weights). fr1_xyz, fast preset, seeds 0 / 1 / 2, measured
  # with the dense vertex optimiser: ATE 2.66 / 2.75 / 2.94 cm without, 2.19 / 2.25 / 2.17 cm with
  # (power 1: 2.41, seed 0); docs/results.md has the figures of the current defaults.
  depth_noise_power: 2.0
