inherit_from: scannet.yaml

data:
  root: data/scannet/scans/scene0059_00
