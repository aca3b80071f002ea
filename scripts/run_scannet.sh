#!/usr/bin/env bash
# Every ScanNet scene of the paper's tracking table (0000 0059 0106 0169 0181 0207), N seeds each,
# each run evaluated (scripts/eval_run.py) and the tables made. Resumable: finished runs skipped.
# Usage: bash scripts/run_scannet.sh [sweep.py options, e.g. --jobs 2 --set device=cuda]
# Environment (defaults in brackets):
#   SCANNET_ROOT [data/scannet/scans]  scenes in $SCANNET_ROOT/scene<id>_00 (SensReader export)
#   SEEDS        [0 1 2 3 4]           one run per seed (--set seed=K)
#   OUTPUT       [outputs]             runs in $OUTPUT/scannet/scene<id>/seed<K>
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
SCANNET_ROOT="${SCANNET_ROOT:-data/scannet/scans}"
SEEDS="${SEEDS:-0 1 2 3 4}"
OUTPUT="${OUTPUT:-outputs}"
status=0
for id in 0000 0059 0106 0169 0181 0207; do
  # shellcheck disable=SC2086  # SEEDS is a list
  python "$here/sweep.py" --configs "$here/../configs/scannet/scene$id.yaml" --seeds $SEEDS \
    --output "$OUTPUT" --set "data.root=$SCANNET_ROOT/scene${id}_00" "$@" || status=1
done
python "$here/make_tables.py" "$OUTPUT/scannet" --out "$OUTPUT/scannet/tables" --skip-incomplete \
  || status=1
exit $status
