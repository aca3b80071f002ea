inherit_from: tum.yaml

data:
  root: data/TUM/rgbd_dataset_freiburg3_long_office_household
