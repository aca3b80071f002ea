# Finer lattice (--preset fine): 0.1 m sparse / 0.05 m dense voxels instead of the paper's 0.2 / 0.1 m,
# for rooms and desks whose detail or texture is finer than a 0.1 m voxel. The TUM configs use this
# lattice by default. On the Replica room0 excerpt: 4x the vertex memory (1.78 MB against 0.45 MB),
# about the same time per iteration. Not better everywhere: the built-in scene tracks and reconstructs
# worse with it. Measured figures in README "Presets".
map:
  voxel_size: 0.1
output:
  mesh_spacing: 0.025    # a divisor of the 0.05 m dense voxel edge
