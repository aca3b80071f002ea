inherit_from: replica.yaml

data:
  root: data/Replica/office4

eval:
  gt_mesh: data/Replica/cull_replica_mesh/office4.ply
