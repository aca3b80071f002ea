# ScanNet (SensReader export: color/ depth/ pose/ intrinsic/, optionally under frames/ as in NICE-SLAM).
# Intrinsics from intrinsic/intrinsic_depth.txt (colour is resized to the depth resolution).
inherit_from: ../base.yaml

data:
  dataset: scannet
  depth_scale: 1000.0
  crop_edge: 10          # ScanNet's borders are unreliable (Vox-Fusion, NICE-SLAM crop them too)

render:
  truncation: 0.02       # as Vox-Fusion's ScanNet setting
