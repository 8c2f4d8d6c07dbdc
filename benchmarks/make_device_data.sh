#!/usr/bin/env bash
# The mesh packs that benchmarks/train_models.sh reads (DATA=.device_data), rebuilt from ../shared:
#   bash benchmarks/make_device_data.sh [DIR]
# train.npz / val.npz: the corpus splits (<= 10k faces); val16.npz: every 6th of the val meshes, the first 16
# (the in-training validation); meshes_lowmid.npz: the low/mid meshes of ../shared/meshes (never
# trained on). Deterministic: the same ../shared gives the same packs.
set -eu
dir=${1:-.device_data}; shared=${BDF_WARP_SHARED:-../shared}
index=$shared/corpus/quaternius/INDEX.tsv
mkdir -p "$dir"
bdf-warp pack "$index" --split train --max-faces 10000 -o "$dir/train.npz"
bdf-warp pack "$index" --split val --max-faces 10000 -o "$dir/val.npz"
bdf-warp pack "$index" --split val --max-faces 10000 --every 6 --limit 16 -o "$dir/val16.npz"
bdf-warp pack "$shared/meshes/INDEX.tsv" --category low mid -o "$dir/meshes_lowmid.npz"
