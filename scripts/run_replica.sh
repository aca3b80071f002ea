#!/usr/bin/env bash
# Every Replica scene of the paper's tables (room0-2, office0-4), N seeds each, each run evaluated
# (scripts/eval_run.py) and the tables made. Resumable: finished runs are skipped on a re-run.
# Usage: bash scripts/run_replica.sh [sweep.py options, e.g. --jobs 2 --set device=cuda]
# Environment (defaults in brackets):
#   REPLICA_ROOT   [data/Replica]   scenes in $REPLICA_ROOT/<scene> (NICE-SLAM layout)
#   REPLICA_MESHES [$REPLICA_ROOT/cull_replica_mesh]  culled GT meshes <scene>.ply
#   SEEDS          [0 1 2 3 4]      one run per seed (--set seed=K), as the paper's five runs
#   OUTPUT         [outputs]        runs in $OUTPUT/replica/<scene>/seed<K>
# Reconstruction follows NICE-SLAM: GT meshes are culled already, the reconstruction by the frusta.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
REPLICA_ROOT="${REPLICA_ROOT:-data/Replica}"
REPLICA_MESHES="${REPLICA_MESHES:-$REPLICA_ROOT/cull_replica_mesh}"
SEEDS="${SEEDS:-0 1 2 3 4}"
OUTPUT="${OUTPUT:-outputs}"
status=0
# eval.same_volume_every=10: the same-training-volume PSNR of the paper's Table 5 (off by default).
for scene in room0 room1 room2 office0 office1 office2 office3 office4; do
  # shellcheck disable=SC2086  # SEEDS is a list
  python "$here/sweep.py" --configs "$here/../configs/replica/$scene.yaml" --seeds $SEEDS \
    --output "$OUTPUT" --set "data.root=$REPLICA_ROOT/$scene" \
    --set "eval.gt_mesh=$REPLICA_MESHES/$scene.ply" --set eval.same_volume_every=10 \
    --eval-args "--cull frustum --no-cull-gt" "$@" || status=1
done
python "$here/make_tables.py" "$OUTPUT/replica" --out "$OUTPUT/replica/tables" --skip-incomplete \
  || status=1
exit $status
