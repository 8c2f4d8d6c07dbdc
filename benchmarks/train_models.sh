#!/usr/bin/env bash
# Train and evaluate the learned models on one GPU, in three phases that each fit a 10-minute job:
#   bash benchmarks/train_models.sh vae     # BCE at two learning rates and the MSE ablation, side by side
#   bash benchmarks/train_models.sh flow    # the flow model on the best BCE VAE; VAE reconstructions
#   bash benchmarks/train_models.sh vae-eval  # the VAE table's generations and the conv throughput
#   bash benchmarks/train_models.sh eval    # remesh outputs, conv/model speed, the models' CUDA tests
# Inputs: mesh packs in $DATA (train.npz, val.npz, val16.npz, meshes_lowmid.npz; `bdf-warp pack`).
# Run folders go to $RUNS; what to keep (checkpoints, logs, bundles, JSON) is copied to $OUT.
# Time limits per phase: VAE_SECONDS, FLOW_SECONDS (training seconds); VAE_WALL / FLOW_WALL end each training
# process within that many seconds of its start, setup and the final saves included (use it under a call's limit); batch voxel budget MAX_VOXELS; warm-up WARMUP. Resume: VAE_RESUME / FLOW_RESUME = a checkpoint.
# VAE_CONFIG / FLOW_CONFIG / RES choose other configs (a dry run: vae_tiny, flow_tiny, RES=32).
set -u
DATA=${DATA:-.device_data}; RUNS=${RUNS:-runs}; OUT=${OUT:-out/models}
VAE_CONFIG=${VAE_CONFIG:-vae_512}; FLOW_CONFIG=${FLOW_CONFIG:-flow_512}; RES=${RES:-512}
mkdir -p "$RUNS" "$OUT"
# a source checkout without pip install: map kernels/ and models/ into the package as setuptools does
[ -e bdf_warp/kernels ] || ln -s ../kernels bdf_warp/kernels
[ -e bdf_warp/models ] || ln -s ../models bdf_warp/models
export PYTORCH_CUDA_ALLOC_CONF=expandable_segments:True
card() { nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader; python3 -c "import torch, warp; print('torch', torch.__version__, 'warp', warp.__version__)"; }
best_vae() {  # the BCE run whose last validation has the best mean of F@0.5V and F@1V
  python3 - "$RUNS" <<'PY'
import glob, json, os, sys
best = None
for log in sorted(glob.glob(os.path.join(sys.argv[1], "vae_bce*", "log.jsonl"))):
    vals = [json.loads(l) for l in open(log) if '"val"' in l]
    if not vals:
        continue
    v = vals[-1]
    score = ((v.get("val_f@0.5v") or 0) + (v.get("val_f@1v") or 0), -(v.get("val_field") or 9))
    if best is None or score > best[0]:
        best = (score, os.path.basename(os.path.dirname(log)))
print(best[1] if best else "vae_bce_lr5e-4")
PY
}
case "${1:-}" in
vae)
  card | tee "$OUT/card.txt"
  T=${VAE_SECONDS:-420}
  # side by side on one card (each process fills the other's launch gaps); VAE_RUNS picks others
  # VAE_RUNS: space-separated "name:set;set;..." (sets as --set takes them; "resume=PATH" or "resume=none"
  # overrides VAE_RESUME for that run)
  for spec in ${VAE_RUNS:-bce_lr5e-4:optim.lr=5e-4 mse_lr5e-4:optim.lr=5e-4;loss.kind=\"mse\"}; do
    name=${spec%%:*}; args=(); IFS=';' read -ra sets <<< "${spec#*:}"
    resume=(); [ -n "${VAE_RESUME:-}" ] && resume=(--resume "$VAE_RESUME")     # every run from the same start
    for s in "${sets[@]}"; do
      case $s in resume=none) resume=() ;; resume=*) resume=(--resume "${s#resume=}") ;; *) args+=(--set "$s") ;; esac
    done
    python3 -m bdf_warp.models.train_vae --config "$VAE_CONFIG" --out "$RUNS/vae_$name" --train-pack "$DATA/train.npz" \
      --val-pack "$DATA/val16.npz" --time-limit "$T" ${VAE_WALL:+--wall-limit "$VAE_WALL"} --no-progress \
      --set data.max_voxels=${MAX_VOXELS:-1500000} \
      --set optim.warmup_steps=${WARMUP:-50} "${args[@]}" \
      "${resume[@]}" > "$RUNS/vae_$name.txt" 2>&1 &
  done
  wait
  for d in "$RUNS"/vae_*/; do n=$(basename "$d"); cp "$d/release.safetensors" "$OUT/$n.safetensors"; done
  tar -czf "$OUT/vae_logs.tgz" "$RUNS"/vae_*.txt "$RUNS"/vae_*/log.jsonl
  tail -n 2 "$RUNS"/vae_*.txt
  if [ -n "${VAL16_EVAL:-}" ]; then   # val16 generations of every run's release (scored on the CPU: model_eval score)
    ck=(); for d in "$RUNS"/vae_*/; do ck+=(--checkpoint "$(basename "$d")=$d/release.safetensors"); done
    timeout "${VAL16_EVAL}" python3 -m benchmarks.model_eval vae "${ck[@]}" --pack "val16=$DATA/val16.npz" --res "$RES" \
      --out "$OUT/vae_val16_eval.npz" > "$RUNS/vae_val16_eval.txt" 2>&1; tail -n 1 "$RUNS/vae_val16_eval.txt"
  fi ;;
flow)
  T=${FLOW_SECONDS:-400}
  best=$(best_vae); echo "best VAE: $best" | tee "$OUT/best_vae.txt"
  resume=(); [ -n "${FLOW_RESUME:-}" ] && resume=(--resume "$FLOW_RESUME")
  python3 -m bdf_warp.models.train_flow --config "$FLOW_CONFIG" --out "$RUNS/flow" --vae "$RUNS/$best/release.safetensors" \
    --train-pack "$DATA/train.npz" --val-pack "$DATA/val16.npz" --time-limit "$T" ${FLOW_WALL:+--wall-limit "$FLOW_WALL"} --no-progress \
    --set data.max_voxels=2000000 "${resume[@]}" > "$RUNS/flow.txt" 2>&1 &
  python3 -m benchmarks.model_eval vae --checkpoint "bce=$RUNS/$best/release.safetensors" \
    --checkpoint "mse=$RUNS/vae_mse_lr5e-4/release.safetensors" --pack "val=$DATA/val.npz" \
    --pack "meshes=$DATA/meshes_lowmid.npz" --res "$RES" --out "$OUT/vae_eval.npz" > "$RUNS/vae_eval.txt" 2>&1
  wait
  cp "$RUNS/flow/release.safetensors" "$OUT/flow.safetensors"
  tar -czf "$OUT/flow_logs.tgz" "$RUNS/flow.txt" "$RUNS/flow/log.jsonl" "$RUNS/vae_eval.txt"
  tail -n 3 "$RUNS/flow.txt" "$RUNS/vae_eval.txt" ;;
vae-eval)  # the VAE table's generations (VAE_EVAL: label=checkpoint ...) and the conv throughput
  ck=(); for c in ${VAE_EVAL:-bce=$RUNS/vae_bce_lr5e-4/release.safetensors}; do ck+=(--checkpoint "$c"); done
  card > "$OUT/card.txt"
  timeout 240 python3 -m benchmarks.model_eval vae "${ck[@]}" --pack "val=$DATA/val.npz" \
    --pack "meshes=$DATA/meshes_lowmid.npz" --res "$RES" --out "$OUT/vae_eval.npz" > "$RUNS/vae_eval.txt" 2>&1
  tail -n 1 "$RUNS/vae_eval.txt"
  timeout 90 python3 -m benchmarks.bench_sparse_conv --pack "$DATA/val.npz" --res "$RES" --out "$OUT/sparse_conv.json" \
    > "$RUNS/sparse_conv.txt" 2>&1; tail -n 12 "$RUNS/sparse_conv.txt" ;;
eval)
  best=$(cat "$OUT/best_vae.txt" 2>/dev/null | awk '{print $3}'); best=${best:-$(best_vae)}
  V="$RUNS/$best/release.safetensors"; F="$RUNS/flow/release.safetensors"
  card > "$OUT/card.txt"
  timeout 150 python3 -m pytest -p no:cacheprovider -q -k cuda tests/test_sparse.py tests/test_vae.py tests/test_flow.py \
    > "$OUT/tests_cuda_models.txt" 2>&1; tail -n 2 "$OUT/tests_cuda_models.txt"
  timeout 90 python3 -m benchmarks.bench_sparse_conv --pack "$DATA/val.npz" --res "$RES" --out "$OUT/sparse_conv.json" > /dev/null
  timeout 90 python3 -m benchmarks.bench_models --vae "$V" --flow "$F" --pack "$DATA/val16.npz" --meshes 6 \
    --res "$RES" --out "$OUT/model_speed.json" > /dev/null
  timeout 280 python3 -m benchmarks.model_eval remesh --flow "$F" --pack "val=$DATA/val.npz" \
    --pack "meshes=$DATA/meshes_lowmid.npz" --res "$RES" --out "$OUT/remesh_eval.npz" > "$RUNS/remesh_eval.txt" 2>&1
  tail -n 2 "$RUNS/remesh_eval.txt" ;;
*) echo "usage: $0 vae|flow|vae-eval|eval"; exit 2 ;;
esac
