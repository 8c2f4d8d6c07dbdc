# Device side of tools/gpu/stage.sh (second run): rebuild warp.so from its two parts, unpack
# site-packages, the CUDA kernel cache and the meshes; `source` it (sets PYTHONPATH and friends).
t0=$(date +%s)
mkdir -p /tmp/site/warp/bin /tmp/warp_cache /tmp/devshared
python3 - <<'PY'
import lzma, os, shutil, tarfile
with open('/tmp/site/warp.so.xz', 'wb') as f:
    for p in ('/tmp/pay/warpso.a', '.devpay/warpso.b'):
        with open(p, 'rb') as g:
            shutil.copyfileobj(g, f, 1 << 24)
tarfile.open('.devpay/site.tar.xz').extractall('/tmp/site')
os.makedirs('/tmp/site/warp/bin', exist_ok=True)
with lzma.open('/tmp/site/warp.so.xz') as g, open('/tmp/site/warp/bin/warp.so', 'wb') as f:
    shutil.copyfileobj(g, f, 1 << 24)
os.remove('/tmp/site/warp.so.xz')
for p, d in (('.devpay/cache.tar.xz', '/tmp/warp_cache'), ('.devpay/shared.tar.xz', '/tmp/devshared')):
    if os.path.exists(p):
        tarfile.open(p).extractall(d)
PY
export PYTHONPATH=/tmp/site WARP_CACHE_PATH=/tmp/warp_cache BDF_WARP_SHARED=/tmp/devshared PYTHONUNBUFFERED=1
python3 -c "import warp as wp; wp.init(); print('warp', wp.__version__, wp.get_cuda_devices())"
echo "unpack took $(( $(date +%s) - t0 )) s"
