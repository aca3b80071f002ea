inherit_from: replica.yaml

data:
  root: data/Replica/office1

eval:
  gt_mesh: data/Replica/cull_replica_mesh/office1.ply
