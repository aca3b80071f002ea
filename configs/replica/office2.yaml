inherit_from: replica.yaml

data:
  root: data/Replica/office2

eval:
  gt_mesh: data/Replica/cull_replica_mesh/office2.ply
