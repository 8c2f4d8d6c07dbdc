#!/usr/bin/env bash
# One GPU run: the CUDA half of the tests, then the benchmarks; results under $OUT.
# On the device machine (repo copy as cwd, warp on PYTHONPATH, ../shared copied to .devshared):
#   BDF_WARP_SHARED=$PWD/.devshared bash benchmarks/run_on_gpu.sh [SECTION ...]
# Sections (default: all, in this order): tests encode decode sssp capacity suite profile preprocess;
# encode-cuda and decode-cuda are shorter CUDA-only variants for short runs; encode-batch (not in the
# default list) times encode_batch against the per-mesh loop (PACK=<meshpack of corpus train meshes>);
# trellis (not in the default list either) builds TRELLIS.2's CPU encoder here and times it beside ours;
# decode-profile times the decode stages of low-poly assets beside a dense scan; decode-latency writes
# decode_latency.json (ms and host syncs per mesh, before / after with OLD_TREE) and checks CUDA decodes
# against the CPU identity hashes (IDENTITY_MESHES: a folder with the six shared meshes); decode-batch times
# decode_batch against the per-grid loop (PACK: the low/mid mesh pack); decode-host profiles a low-poly decode's
# host time and sweeps the fits' chunk sizes (PACK, INDEX); remesh-time times remesh on CUDA
# before and after its refinement (DATA: the packs of benchmarks/make_device_data.sh); conv checks and
# measures the fused sparse convolution (DATA: the packs of benchmarks/make_device_data.sh).
# Each section has its own time limit (T_<SECTION> seconds) so one slow part cannot eat the call.
# The device tool returns at most 8 files: RESULTS_DIR=/tmp/res BUNDLE_TO=$OUT/results.tgz writes the
# results elsewhere and re-packs them into one archive after every section (a call cut off keeps them).
set -u
out=${RESULTS_DIR:-${OUT:-/tmp/bdf_out}}; mkdir -p "$out"
# source checkout without pip install: map kernels/ and models/ into the package as setuptools does
[ -e bdf_warp/kernels ] || ln -s ../kernels bdf_warp/kernels
[ -e bdf_warp/models ] || ln -s ../models bdf_warp/models
export WARP_CACHE_PATH=/tmp/warp_cache PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader | tee "$out/gpu.txt"
sections=${*:-tests encode decode sssp capacity suite profile preprocess}
section() { echo "== $1 ($(date +%T))"; }
for s in $sections; do
  section "$s"
  case $s in
    tests)
      timeout "${T_TESTS:-200}" python3 -m pytest -p no:cacheprovider -q -k cuda \
        tests/test_encode.py tests/test_encode_vs_naive.py tests/test_decode_*.py tests/test_data.py \
        tests/test_preprocess.py tests/test_metrics.py 2>&1 | tail -40 > "$out/tests_cuda.txt"; tail -4 "$out/tests_cuda.txt" ;;
    encode)
      timeout "${T_ENCODE:-150}" python3 -m benchmarks.bench_encode --out "$out" --cpu-max-res 256 --no-bvh --name encode 2>&1 \
        | grep -E "R=|wrote" | tail -24 ;;
    decode)
      timeout "${T_DECODE:-200}" python3 -m benchmarks.bench_decode --out "$out" \
        --meshes quat_spaceship_Bob.glb bunny10k_textured/bunny10k_textured.obj c3d_nefertiti.obj \
        --res 256 512 1024 --devices cpu cuda --cpu-max-res 256 2>&1 | tail -12 ;;
    encode-cuda)   # short runs: CUDA rows only
      timeout "${T_ENCODE:-80}" python3 -m benchmarks.bench_encode --out "$out" --devices cuda --no-bvh --name encode 2>&1 \
        | grep -E "R=|wrote" | tail -24 ;;
    decode-cuda)   # short runs: the 1k/10k/100k tiers on CUDA only
      timeout "${T_DECODE:-110}" python3 -m benchmarks.bench_decode --out "$out" --devices cuda \
        --meshes fox bunny10k_textured/bunny10k_textured.obj c3d_nefertiti.obj --res 256 512 1024 2>&1 | tail -12 ;;
    encode-batch)
      timeout "${T_ENCODE_BATCH:-300}" python3 -m benchmarks.bench_encode_batch --device cuda --res 512 \
        --batches 8,32,64,128,256 --meshes 256 --repeats 3 ${PACK:+--pack "$PACK"} --out "$out" 2>&1 | tail -8 ;;
    trellis)       # TRELLIS.2's CPU encoder on this host's CPU beside encode on cpu and cuda (EIGEN_DIR: Eigen headers)
      timeout "${T_TRELLIS:-400}" python3 -m benchmarks.bench_trellis_cpu --res 512 1024 --meshes 16 --devices cpu cuda \
        ${PACK:+--pack "$PACK"} --out "$out" 2>&1 | tail -30 ;;
    decode-profile)  # per-stage decode time against nodes per vertex: low-poly assets beside Nefertiti
      timeout "${T_DECODE_PROFILE:-200}" python3 -m benchmarks.decode_stage_profile --device cuda --res 512 1024 \
        --out "$out" 2>&1 | tail -8 ;;
    decode-latency)  # ms and host syncs per decode (bundled + low/mid meshes, 512^3 and 1024^3); OLD_TREE: an
                     # unpacked `git archive REV bdf_warp kernels benchmarks/common.py benchmarks/__init__.py`
                     # (its bdf_warp/kernels linked to ../kernels) timed first, as the rows' before_ms / before_syncs
      before=()
      if [ -n "${OLD_TREE:-}" ]; then
        cp benchmarks/decode_latency.py "$OLD_TREE/benchmarks/"
        (cd "$OLD_TREE" && PYTHONPATH="${SITE:-/tmp/site}:$OLD_TREE" timeout "${T_DECODE_LATENCY:-150}" python3 -m \
          benchmarks.decode_latency --device cuda ${PACK:+--pack "$PACK"} --out "$out/decode_latency_before.json" 2>&1 | tail -2)
        before=(--before "$out/decode_latency_before.json")
      fi
      timeout "${T_DECODE_LATENCY:-150}" python3 -m benchmarks.decode_latency --device cuda ${PACK:+--pack "$PACK"} \
        "${before[@]}" --out "$out/decode_latency.json" 2>&1 | tail -2
      timeout "${T_IDENTITY:-80}" python3 -m benchmarks.decode_identity --device cuda --encode-device cuda ${IDENTITY_MESHES:+--shared "$IDENTITY_MESHES"} \
        --check benchmarks/results/decode_identity_cpu.json > "$out/decode_identity_cuda.txt" 2>&1
      tail -1 "$out/decode_identity_cuda.txt" ;;
    decode-batch)  # decode_batch against a loop of decode: 8 and 32 low/mid grids at 512^3, exact and noisy; with
                   # INDEX (an INDEX.tsv) also the 32 low-poly grids, with the pass's kernel and host profiles
      timeout "${T_DECODE_BATCH:-120}" python3 -m benchmarks.decode_batch_throughput --device cuda ${PACK:+--pack "$PACK"} \
        --res 512 --batches 8 32 --out "$out/decode_batch.json" 2>&1 | tail -4
      if [ -n "${INDEX:-}" ]; then
        timeout "${T_DECODE_BATCH:-120}" python3 -m benchmarks.decode_batch_throughput --device cuda ${PACK:+--pack "$PACK"} \
          --res 512 --batches 32 --category low --index "$INDEX" --kernels 40 --host --out "$out/decode_batch_low.json" \
          2>&1 | tail -4
      fi ;;
    decode-host)   # where a low-poly decode's host time goes (driver calls, Python, GPU busy), with and without
                   # host rounds before the device loops' captures; the flip / face fit chunk sizes and the flip
                   # fits' inside pass against each other (INDEX: the INDEX.tsv whose low meshes batch)
      timeout "${T_DECODE_HOST:-120}" python3 -m benchmarks.decode_host_profile --device cuda ${PACK:+--pack "$PACK"} \
        --meshes kenney/kenney_plat_flag.glb quat_spaceship_Bob.glb c3d_cow.obj --res 512 1024 --host-rounds 0 1 3 \
        --out "$out/decode_host_profile.json" 2>&1 | tail -18
      if [ -n "${INDEX:-}" ]; then
        timeout "${T_CHUNK_SWEEP:-150}" python3 -m benchmarks.chunk_sweep --device cuda ${PACK:+--pack "$PACK"} --index "$INDEX" \
          --configs 256:128:a 256:128:0 64:128:a 32:128:a 256:32:a 64:32:a --out "$out/chunk_sweep.json" 2>&1 | tail -6
      fi ;;
    remesh-time)   # remesh per mesh on CUDA, unrefined and refined rows (--raw): the low/mid meshes, the shipped flow;
                   # score the bundle on the CPU (model_eval score --decimate); stage times are in its rows
      timeout "${T_REMESH_TIME:-240}" python3 -m benchmarks.model_eval remesh --flow checkpoints/flow_512.safetensors \
        --pack "meshes=${DATA:-.device_data}/meshes_lowmid.npz" --density-meshes 3 --res 512 --device cuda --raw \
        --time-limit "${REMESH_TIME_LIMIT:-200}" --out "$out/remesh_lowmid_cuda.npz" 2>&1 | tail -3 ;;
    conv)          # the fused convolution: its CUDA tests, the side-by-side benchmark with the tile sweep, the VAE step
      timeout "${T_CONV_TESTS:-110}" python3 -m pytest -p no:cacheprovider -q -k cuda tests/test_sparse.py \
        tests/test_sparse_fused.py tests/test_vae.py 2>&1 | tail -30 > "$out/tests_cuda_conv.txt"; tail -3 "$out/tests_cuda_conv.txt"
      timeout "${T_CONV_BENCH:-200}" python3 -m benchmarks.bench_sparse_conv --pack "${DATA:-.device_data}/val.npz" \
        --batch-pack "${BATCH_PACK:-${DATA:-.device_data}/train.npz}" --res 512 ${CONV_SWEEP---sweep} --impls ${CONV_IMPLS:-fused scatter warp_tiles dense} \
        --out "$out/sparse_conv.json" 2>&1 | grep -E '^\{"(structure|channels)' | cut -c1-220 | tail -70
      timeout "${T_VAE_STEP:-120}" python3 -m benchmarks.profile_vae_step --pack "${BATCH_PACK:-${DATA:-.device_data}/train.npz}" \
        --val-pack "${DATA:-.device_data}/val16.npz" --checkpoint checkpoints/vae_512.safetensors --res 512 \
        --out-md "$out/train_step.md" --out-json "$out/train_step.json" 2>&1 | tail -45 ;;
    sssp)
      timeout "${T_SSSP:-150}" python3 -m benchmarks.bench_sssp --devices cuda --out "$out" 2>&1 | tail -8 ;;
    capacity)
      timeout "${T_CAPACITY:-150}" python3 -m benchmarks.bench_capacity --out "$out" 2>&1 | tail -12 ;;
    suite)
      timeout "${T_SUITE:-200}" python3 -m benchmarks --devices cuda --sections sweeps train --out "$out" 2>&1 \
        | grep -E "sweep|train|slope|finished" | tail -30 ;;
    profile)
      timeout "${T_PROFILE:-60}" python3 -m benchmarks.profile_codec --res 1024 --out "$out" 2>&1 | tail -40 ;;
    preprocess)
      timeout "${T_PREPROCESS:-120}" python3 -m bdf_warp.cli preprocess "$BDF_WARP_SHARED/meshes" bdf_warp/assets -o /tmp/pp \
        --res 512 --device cuda --no-progress 2>&1 | tail -8 | tee "$out/preprocess_cuda.txt"
      cp /tmp/pp/summary.json "$out/preprocess_cuda_summary.json" 2>/dev/null ;;
    *) echo "unknown section $s" ;;
  esac
  [ -n "${BUNDLE_TO:-}" ] && tar -czf "$BUNDLE_TO" -C "$out" .
done
section done
