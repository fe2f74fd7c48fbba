#!/usr/bin/env bash
# Reproduce the bundled demo model (speechact/model/assets/default) from the two BEAT2 takes:
#   bash scripts/train_bundled.sh DATA_DIR [RUN_DIR [EXPORT_DIR]]
# DATA_DIR: the folder holding the two BEAT2 takes 2_scott_0_1_1 and 2_scott_0_2_2 as
# <take>.npz + <take>.wav pairs (or any folder of such pairs, or the public BEAT2 layout).
# With full BEAT2 and a GPU, use config/train/paper.yaml and --device cuda instead (see the
# README, "Training"). EXPORT_DIR (default model/assets/default, the bundled model itself): where
# the ONNX export goes; give a scratch folder to compare a new model with the bundled one first.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ $# -lt 1 ]; then
  echo "usage: bash scripts/train_bundled.sh DATA_DIR [RUN_DIR [EXPORT_DIR]]  (DATA_DIR: BEAT2 takes as <take>.npz + <take>.wav)" >&2
  exit 2
fi
data=$1
run=${2:-runs/bundled}
export_dir=${3:-model/assets/default}
cfg=config/train/bundled.yaml
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
speechact train vqvae      --data "$data" --out "$run" --config "$cfg"
speechact train translator --data "$data" --out "$run" --config "$cfg"
speechact train face       --data "$data" --out "$run" --config "$cfg"
# the code hold the bundled model ships with (model card, "Code hold")
speechact export --checkpoint "$run" --out "$export_dir" --fp16 --hold-bias 6 --hold-repeats 2
