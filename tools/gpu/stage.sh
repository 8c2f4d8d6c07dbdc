#!/usr/bin/env bash
# Stage a GPU session for the workplace's device tool in TWO runs instead of four, with the
# CUDA kernels already compiled (a short session should spend its minutes measuring).
#   bash tools/gpu/stage.sh [--full-shared]        # from the repository root; ~6 min on 2 cores
# Writes .devpay/ (git-excluded):
#   warpso.a           first 58 MiB of warp.so.xz (run 1)
#   warpso.b ...       the rest of it, site-packages (warp minus warp.so / warp-clang / examples,
#                      trimesh), a Warp kernel cache for sm_90 (benchmarks/precompile_cuda.py)
#                      and meshes from ../shared (run 2)
# warp-clang.so (Warp's CPU JIT) is left out: the GPU machine runs the CUDA half only.
# The Warp version is the one in .venv (the kernel cache is keyed by it).
set -euo pipefail
root=$(git rev-parse --show-toplevel); cd "$root"
py=${PYTHON:-.venv/bin/python}
ver=${WARP_VERSION:-$($py -c "import warp; print(warp.__version__)")}
grep -qxF '/.devpay/' .git/info/exclude || echo '/.devpay/' >> .git/info/exclude
tmp=$(mktemp -d); trap 'rm -rf "$tmp"' EXIT
rm -rf .devpay && mkdir -p .devpay
$py -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
  -d "$tmp/whl" "warp-lang==$ver" trimesh
mkdir -p "$tmp/site" "$tmp/so"
(cd "$tmp/site" && unzip -q "$tmp"/whl/warp_lang-*.whl -x 'warp/bin/*' 'warp/examples/*' 'warp/tests/*' \
  && unzip -q "$tmp"/whl/trimesh-*.whl)
(cd "$tmp/so" && unzip -q "$tmp"/whl/warp_lang-*.whl 'warp/bin/warp.so')
tar -C "$tmp/site" -cf - . | xz -6 -T0 > .devpay/site.tar.xz
echo "compressing warp.so (xz -9e, a few minutes) ..."
xz -9e -T0 -c "$tmp/so/warp/bin/warp.so" > "$tmp/warp.so.xz"
head -c $((58 * 1024 * 1024)) "$tmp/warp.so.xz" > .devpay/warpso.a
tail -c +$((58 * 1024 * 1024 + 1)) "$tmp/warp.so.xz" > .devpay/warpso.b
# the kernel cache must come from the same Warp that is shipped
mkdir -p "$tmp/w"; $py -m pip install -q --no-deps --target "$tmp/w" "$tmp"/whl/warp_lang-*.whl
PYTHONPATH="$tmp/w" WARP_CACHE_PATH="$tmp/cache" $py -m benchmarks.precompile_cuda
tar -C "$tmp/cache" -cf - . | xz -6 -T0 > .devpay/cache.tar.xz
if [ "${1:-}" = "--full-shared" ]; then
  tar -C ../shared -cf - meshes ovoxel | xz -9 -T0 > .devpay/shared.tar.xz
else   # the meshes run_on_gpu.sh names plus a mixed folder for the preprocess throughput
  tar -C ../shared -cf - meshes/INDEX.tsv meshes/bunny10k_textured meshes/c3d_nefertiti.obj \
    meshes/c3d_stanford-bunny.obj meshes/quat_spaceship_Bob.glb meshes/c3d_cow.obj meshes/c3d_teapot.obj \
    meshes/c3d_fandisk.obj meshes/khronos_Duck.glb meshes/quat_animal_Fox.glb meshes/igl_camelhead.off \
    meshes/tm_bunny.ply meshes/c3d_cheburashka.obj meshes/pyvista_airplane.ply meshes/tm_soup.stl \
    meshes/khronos_2CylinderEngine.glb | xz -9 -T0 > .devpay/shared.tar.xz
fi
cp tools/gpu/unpack.sh .devpay/
ls -la .devpay; du -sh .devpay
cat <<MSG
Two consecutive device runs (the machine idles out 30 s after a call):
  run 1: carry [".devpay/warpso.a"]
         command: mkdir -p /tmp/pay && cp .devpay/warpso.a /tmp/pay/
  run 2: carry [".devpay/warpso.b", ".devpay/site.tar.xz", ".devpay/cache.tar.xz", ".devpay/shared.tar.xz", ".devpay/unpack.sh"]
         command: source .devpay/unpack.sh && RESULTS_DIR=/tmp/res BUNDLE_TO=\$OUT/results.tgz T_TESTS=.. bash benchmarks/run_on_gpu.sh SECTIONS
Then give_back at once (idle time counts).
MSG
