# The built-in synthetic room: generated on first use (seconds), cached, with exact GT poses and mesh.
inherit_from: base.yaml

data:
  dataset: synthetic
  synthetic:
    seed: 0
    n_frames: 120
    width: 320
    height: 240
    fov_deg: 70.0
