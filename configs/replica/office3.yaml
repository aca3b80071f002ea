inherit_from: replica.yaml

data:
  root: data/Replica/office3

eval:
  gt_mesh: data/Replica/cull_replica_mesh/office3.ply
