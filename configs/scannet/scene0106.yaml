inherit_from: scannet.yaml

data:
  root: data/scannet/scans/scene0106_00
