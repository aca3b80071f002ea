#!/usr/bin/env bash
# The TUM RGB-D sequences fr1_xyz fr1_desk fr2_xyz fr3_office, N seeds each, each run evaluated
# (scripts/eval_run.py) and the tables made. Resumable: finished runs are skipped on a re-run.
# Usage: bash scripts/run_tum.sh [sweep.py options, e.g. --jobs 2 --preset fast]
# Environment (defaults in brackets):
#   TUM_ROOT [data/TUM]    sequences in $TUM_ROOT/rgbd_dataset_freiburg*_* (scripts/download_tum.sh)
#   SEEDS    [0 1 2 3 4]   one run per seed (--set seed=K)
#   OUTPUT   [outputs]     runs in $OUTPUT/tum/<scene>/seed<K>
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
TUM_ROOT="${TUM_ROOT:-data/TUM}"
SEEDS="${SEEDS:-0 1 2 3 4}"
OUTPUT="${OUTPUT:-outputs}"
declare -A folder=(
  [fr1_xyz]=rgbd_dataset_freiburg1_xyz
  [fr1_desk]=rgbd_dataset_freiburg1_desk
  [fr2_xyz]=rgbd_dataset_freiburg2_xyz
  [fr3_office]=rgbd_dataset_freiburg3_long_office_household
)
status=0
for scene in fr1_xyz fr1_desk fr2_xyz fr3_office; do
  # shellcheck disable=SC2086  # SEEDS is a list
  python "$here/sweep.py" --configs "$here/../configs/tum/$scene.yaml" --seeds $SEEDS \
    --output "$OUTPUT" --set "data.root=$TUM_ROOT/${folder[$scene]}" "$@" || status=1
done
python "$here/make_tables.py" "$OUTPUT/tum" --out "$OUTPUT/tum/tables" --skip-incomplete || status=1
exit $status
