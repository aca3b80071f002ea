#!/usr/bin/env bash
# Replica as rendered by NICE-SLAM (8 scenes x 2000 frames, ~12 GB) plus the culled GT meshes used by
# its reconstruction metrics. Result: data/Replica/{room0,...,office4}/ and data/Replica/cull_replica_mesh/*.ply,
# the paths configs/replica/*.yaml expect.  Usage: bash scripts/download_replica.sh [DATA_DIR=data]
set -euo pipefail
DATA_DIR="${1:-data}"
mkdir -p "$DATA_DIR"
cd "$DATA_DIR"
wget -c https://cvg-data.inf.ethz.ch/nice-slam/data/Replica.zip
unzip -q -n Replica.zip && rm Replica.zip
cd Replica
wget -c https://cvg-data.inf.ethz.ch/nice-slam/cull_replica_mesh.zip
unzip -q -n cull_replica_mesh.zip && rm cull_replica_mesh.zip
echo "Replica ready in $(pwd)"
