inherit_from: replica.yaml

data:
  root: data/Replica/room2

eval:
  gt_mesh: data/Replica/cull_replica_mesh/room2.ply
