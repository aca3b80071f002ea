inherit_from: scannet.yaml

data:
  root: data/scannet/scans/scene0181_00
