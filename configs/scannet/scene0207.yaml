inherit_from: scannet.yaml

data:
  root: data/scannet/scans/scene0207_00
