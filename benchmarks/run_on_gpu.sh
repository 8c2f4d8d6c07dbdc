#!/usr/bin/env bash
# One GPU session: the test suite on CUDA, then the benchmarks, results under $OUT.
# Usage on the device machine (repo copy as cwd, warp on PYTHONPATH):
#   BDF_WARP_SHARED=$PWD/.devshared bash benchmarks/run_on_gpu.sh [tests|bench|all]
set -u
what=${1:-all}
out=${OUT:-/tmp/bdf_out}; mkdir -p "$out"
# source checkout without pip install: map kernels/ and models/ into the package as setuptools does
[ -e bdf_warp/kernels ] || ln -s ../kernels bdf_warp/kernels
[ -e bdf_warp/models ] || ln -s ../models bdf_warp/models
export WARP_CACHE_PATH=/tmp/warp_cache PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader | tee "$out/gpu.txt"
if [ "$what" = tests ] || [ "$what" = all ]; then
  python3 -m pytest -p no:cacheprovider tests/test_encode.py -q -x 2>&1 | tail -25 | tee "$out/tests_cuda.txt"
fi
if [ "$what" = bench ] || [ "$what" = all ]; then
  python3 -m benchmarks.bench_encode --out "$out" 2>&1 | tail -40
fi
