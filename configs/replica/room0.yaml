inherit_from: replica.yaml

data:
  root: data/Replica/room0

eval:
  gt_mesh: data/Replica/cull_replica_mesh/room0.ply
