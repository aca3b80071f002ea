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
map:
  point_stride: 8
render:
  near_margin: 0.15
  max_samples: 48
