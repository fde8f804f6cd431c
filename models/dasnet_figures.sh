#!/usr/bin/env bash
# The Dasnet card's figures for one model file, one command each:
#   models/dasnet_figures.sh MODEL.onnx OUT_DIR
# Red (AppleBBCH81) and green (AppleBBCH76) photos on the validation photos (what legs are compared on) and
# the committed test photos (services/offline/datasets/dasnet_test_split.json, which no leg selects on); synthetic
# masks, with the Kinect spheres' frames as real no-apple frames (white balls); near apples at the
# depth-guided scale. Each eval writes OUT_DIR/<name>.json and its console table to OUT_DIR/<name>.txt.
# THREADS (default 1) and NICE (default 10) for running beside other work.
set -euo pipefail
M=${1:?model file}; O=${2:?output folder}
cd "$(dirname "$0")/.."
DATA=${POMONA_DATA_DIR:-../shared/data}
D=$DATA/applebbch81; G=$DATA/applebbch76
mkdir -p "$O"
eval_() { local name=$1; shift
  nice -n "${NICE:-10}" .venv/bin/python -m services.cli eval recognition --model "$M" --threads "${THREADS:-1}" \
    "$@" --out "$O/$name.json" > "$O/$name.txt" 2>&1
  echo "$name: $(grep -m1 '^F1' "$O/$name.txt" || true)"
}
eval_ red_val --images $D/images --labels $D/labels --split val --lookalikes 3
eval_ red_test --images $D/images --labels $D/labels --split test
eval_ green_val --images $G/images --labels $G/labels --split val
eval_ green_test --images $G/images --labels $G/labels --split test
eval_ synthetic --synthetic 100 --negatives $DATA/rgbd/kinect-spheres
eval_ red_near_depth --images $D/images --labels $D/labels --split val --zoom 2,3 --scale depth
