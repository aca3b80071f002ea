# Speed preset for CPU (--preset fast): fewer rays and iterations, training rays sampled only near
# the observed surface at twice the base step, and a cheap point-to-SDF first stage of tracking.
# Measured figures: README "Presets".
tracking:
  # 8 point-to-SDF steps (slam.sdf_align), then 5 rendering iterations instead of 10: the same time
  # as 10 rendering iterations with mapping every 2nd frame (the preset until 2026-12-17), and the
  # time saved pays for mapping every frame; better on 5 of 6 sequences, most under fast motion
  # (docs/results.md, "2026-12-17 (night)").
  iters: 5
  rays: 512
  sdf_iters: 8
mapping:
  # 7 iterations instead of 5: the time the coarser step saves, spent where fast motion needs it
  # (built-in scene at every 3rd frame, mean of 3 seeds, 5.84 -> 1.20 cm; tracking iterations
  # instead gave nothing; docs/results.md, "2026-12-17 (late night)").
  iters: 7
  rays: 512
  every: 1
  first_iters: 100
  final_iters: 0     # no global refinement at the end (base: 1500); the trajectory does not change
  # Keyframe poses are not refined in the mapping windows: with this few iterations it made every
  # run here worse (TUM excerpt 1.98 -> 1.88 cm, stride 3 6.01 -> 5.14, built-in scene 60 frames
  # 2.92 -> 2.30, Replica excerpt stride 4 1.74 -> 1.54; docs/results.md, "2026-12-17").
  refine_poses: false
map:
  point_stride: 8
render:
  near_margin: 0.15
  max_samples: 48
  # Samples every 0.2 voxel edges (TUM's 0.1 / 0.05 m lattice: 2 / 1 cm; the paper's: 4 / 2 cm)
  # instead of 0.1: about half the samples of a training ray, about 1.4x the FPS, at the same ATE
  # within the seeds' spread on the six rows of docs/results.md, "2026-12-17 (late night)".
  step_size: 0.2
