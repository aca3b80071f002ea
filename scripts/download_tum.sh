#!/usr/bin/env bash
# One TUM RGB-D sequence into data/TUM/rgbd_dataset_<SEQUENCE>/ (the path configs/tum/*.yaml expect).
# Usage: bash scripts/download_tum.sh SEQUENCE [DATA_DIR=data/TUM]
#   SEQUENCE as on the TUM site, with or without the prefix: freiburg1_xyz, fr1_desk,
#   rgbd_dataset_freiburg3_long_office_household, ...
set -euo pipefail
if [ $# -lt 1 ]; then
  sed -n 2,5p "$0" | sed 's/^# \{0,1\}//'
  exit 2
fi
seq="${1#rgbd_dataset_}"
seq="$(echo "$seq" | sed -E 's/^fr([123])_/freiburg\1_/')"
if [[ ! "$seq" =~ ^freiburg([123])_ ]]; then
  echo "error: cannot tell freiburg 1/2/3 from '$1' (expected e.g. freiburg1_xyz or fr1_xyz)" >&2
  exit 2
fi
DATA_DIR="${2:-data/TUM}"
name="rgbd_dataset_${seq}"
mkdir -p "$DATA_DIR"
cd "$DATA_DIR"
wget -c "https://cvg.cit.tum.de/rgbd/dataset/freiburg${BASH_REMATCH[1]}/${name}.tgz"
tar -xzf "${name}.tgz" && rm "${name}.tgz"
echo "TUM sequence ready in $(pwd)/${name}"
