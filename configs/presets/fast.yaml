# Speed preset for CPU (--preset fast): fewer rays and iterations, mapping every 2nd frame, training rays
# sampled only near the observed surface. Measured figures: README "Presets".
tracking:
  iters: 10
  rays: 512
mapping:
  iters: 5
  rays: 1024
  every: 2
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
