# Replica as rendered by NICE-SLAM (scripts/download_replica.sh): results/frame*.jpg, results/depth*.png, traj.txt.
inherit_from: ../base.yaml

data:
  dataset: replica
  fx: 600.0
  fy: 600.0
  cx: 599.5
  cy: 339.5
  depth_scale: 6553.5
