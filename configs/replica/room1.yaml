inherit_from: replica.yaml

data:
  root: data/Replica/room1

eval:
  gt_mesh: data/Replica/cull_replica_mesh/room1.ply
