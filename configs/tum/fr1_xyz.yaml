inherit_from: tum.yaml

data:
  root: data/TUM/rgbd_dataset_freiburg1_xyz
