#!/usr/bin/env bash
# One GPU job of a training window: several runs share the card, each resumes its own exact state
# from an earlier job on the same machine ($RUNS/<run>/state.safetensors) or starts as its spec says.
# Every run ends within WALL seconds (setup and final saves included; training stops WALL_RESERVE
# seconds before); releases and logs go to $OUT.
#   WALL=540 RUNS=/tmp/runs DATA=/tmp/data bash benchmarks/train_window.sh \
#     "vae w_base warm=checkpoints/vae_512.safetensors optim.lr=5e-4" \
#     "vae s_wide model.enc_channels=[32,64,64,96,96] optim.lr=1e-3" \
#     "flow flow vae=checkpoints/vae_512.safetensors"
# A spec: KIND NAME [config=NAME] [warm=CHECKPOINT | grow=RELEASE] [vae=CHECKPOINT] [SECTION.KEY=VALUE ...]; KIND is vae or flow;
# config= picks a shipped config (models/configs/) for this run, e.g. config=vae_512_big; grow= starts a
# deeper config from a smaller model's release (train_vae --grow).
set -u
DATA=${DATA:-.device_data}; RUNS=${RUNS:-/tmp/runs}; OUT=${OUT:-/tmp/out}; WALL=${WALL:-540}
mkdir -p "$RUNS" "$OUT"
[ -e bdf_warp/kernels ] || ln -s ../kernels bdf_warp/kernels
[ -e bdf_warp/models ] || ln -s ../models bdf_warp/models
export PYTORCH_CUDA_ALLOC_CONF=expandable_segments:True
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader > "$RUNS/card.txt"   # in logs.tgz
names=()
for spec in "$@"; do
  read -ra w <<< "$spec"; kind=${w[0]}; name=${w[1]}; names+=("$name")
  args=(--set train.ckpt_every=${CKPT_EVERY:-400}); vae=()
  state="$RUNS/$name/state.safetensors"; resume=(); own_cfg=
  for s in "${w[@]:2}"; do
    case $s in warm=*) resume=(--resume "${s#warm=}") ;; grow=*) resume=(--grow "${s#grow=}") ;; vae=*) vae=(--vae "${s#vae=}") ;; config=*) own_cfg=${s#config=} ;;
      *) args+=(--set "$s") ;; esac
  done
  [ -f "$state" ] && resume=(--resume "$state")      # an exact resume beats the warm start
  if [ "$kind" = vae ]; then
    args+=(--set data.max_voxels=${MAX_VOXELS:-1500000} --set train.val_every=0)
    mod=bdf_warp.models.train_vae; cfg=${own_cfg:-${VAE_CONFIG:-vae_512}}; vae=()
  else
    args+=(--set data.max_voxels=${FLOW_MAX_VOXELS:-2000000})
    mod=bdf_warp.models.train_flow; cfg=${own_cfg:-${FLOW_CONFIG:-flow_512}}
  fi
  python3 -m $mod --config "$cfg" --out "$RUNS/$name" --train-pack "$DATA/train.npz" --val-pack "$DATA/val16.npz" \
    --time-limit 100000 --wall-limit "$WALL" --wall-reserve "${WALL_RESERVE:-45}" --no-progress "${vae[@]}" "${args[@]}" "${resume[@]}" \
    >> "$RUNS/$name.txt" 2>&1 &
done
wait
# RETURN="NAME ...": only these runs' releases come back (a call brings back at most 64 MiB in all)
for n in ${RETURN:-${names[@]}}; do cp "$RUNS/$n/release.safetensors" "$OUT/$n.safetensors" 2>/dev/null; done
# a run brings back files of at most 16 MiB: larger releases (a flow carries its VAE) come in parts,
# joined here with `cat NAME.safetensors.part.* > NAME.safetensors`
for f in "$OUT"/*.safetensors; do
  [ -f "$f" ] && [ "$(stat -c %s "$f")" -gt 15728640 ] && split -b 15M "$f" "$f.part." && rm "$f"
done
(cd "$RUNS" && tar -czf "$OUT/logs.tgz" *.txt */log.jsonl)
for n in "${names[@]}"; do echo "== $n"; grep -E "resumed|stopped|Error|error" "$RUNS/$n.txt" | tail -n 3; done
