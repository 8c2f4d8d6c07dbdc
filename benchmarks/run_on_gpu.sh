#!/usr/bin/env bash
# One GPU session: the CUDA half of the tests, then the benchmarks; results under $OUT.
# On the device machine (repo copy as cwd, warp on PYTHONPATH, ../shared copied to .devshared):
#   BDF_WARP_SHARED=$PWD/.devshared bash benchmarks/run_on_gpu.sh
set -u
out=${OUT:-/tmp/bdf_out}; mkdir -p "$out"
# source checkout without pip install: map kernels/ and models/ into the package as setuptools does
[ -e bdf_warp/kernels ] || ln -s ../kernels bdf_warp/kernels
[ -e bdf_warp/models ] || ln -s ../models bdf_warp/models
export WARP_CACHE_PATH=/tmp/warp_cache PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader | tee "$out/gpu.txt"
section() { echo "== $1 ($(date +%T))"; }
section tests
timeout "${T_TESTS:-150}" python3 -m pytest -p no:cacheprovider -q -k cuda \
  tests/test_encode.py tests/test_encode_vs_naive.py tests/test_decode_*.py tests/test_data.py 2>&1 \
  | tail -30 > "$out/tests_cuda.txt"; tail -3 "$out/tests_cuda.txt"
section encode-bench
timeout "${T_ENC:-150}" python3 -m benchmarks.bench_encode --out "$out" --cpu-max-res 256 --name encode 2>&1 | grep -E "R=|wrote" | tail -20
section decode-bench
timeout "${T_DEC:-100}" python3 -m benchmarks.bench_decode --devices cpu cuda --out "$out" 2>&1 | tail -25
section profile
timeout "${T_PROF:-40}" python3 -m benchmarks.profile_codec --res 1024 --out "$out" 2>&1 | tail -40
section preprocess
timeout "${T_PRE:-40}" python3 -m bdf_warp.cli preprocess .devshared/meshes bdf_warp/assets -o /tmp/pp --res 512 \
  --device cuda --no-progress 2>&1 | tail -8 | tee "$out/preprocess_cuda.txt"
cp /tmp/pp/summary.json "$out/preprocess_cuda_summary.json" 2>/dev/null
section done
