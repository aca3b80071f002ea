inherit_from: replica.yaml

data:
  root: data/Replica/office0

eval:
  gt_mesh: data/Replica/cull_replica_mesh/office0.ply
