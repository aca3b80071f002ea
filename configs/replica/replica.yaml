# Replica as rendered by NICE-SLAM (scripts/download_replica.sh): results/frame*.jpg, results/depth*.png, traj.txt.
inherit_from: ../base.yaml

data:
  dataset: replica
  fx: 600.0
  fy: 600.0
  cx: 599.5
  cy: 339.5
  depth_scale: 6553.5

mapping:
  # The final refinement (not in the paper) fits the keyframes' kept pixels; at 1200x680 it needs
  # more steps than base's 1500. Room0 excerpt with 3000 steps (before mapping.final_share bounded a
  # 20-frame run to 300), seeds 0 / 1: 28.30 / 28.16 dB against 28.02 / 27.80 with 1500
  # (docs/results.md, "Colour term of mapping"); about 6 min on a 2-core CPU, 0 gives the paper's system.
  final_iters: 3000
