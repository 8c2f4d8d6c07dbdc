#!/usr/bin/env bash
# Re-cut ../shared/device/stage.sh's two parts into three that fit beside this project's tree, whose
# checkpoints (~43 MB) leave too little of the 64 MiB a device call carries for part a (58 MiB):
#   bash ../shared/device/stage.sh && bash benchmarks/stage_parts.sh
# then, the checkpoints moved out of the tree for the first two calls (they are tracked, so they travel):
#   mv checkpoints/*.safetensors /tmp/ck/      call 1: carry .device/p1   mkdir -p /tmp/pay && cp .device/p1/a1 /tmp/pay/
#   call 2: carry .device/p2   cat /tmp/pay/a1 .device/p2/a2 > /tmp/pay/warpso.a && cp .device/p2/cache.tar.xz /tmp/pay/
#   mv /tmp/ck/*.safetensors checkpoints/      call 3 on: carry .device/p3 + data   source .device/p3/setup.sh && ...
# Calls back to back: the machine goes back 30 s after a call ends.
set -euo pipefail
cd "$(git rev-parse --show-toplevel)/.device"
[ -f a/warpso.a ] && [ -f b/warpso.b ] || { echo "run ../shared/device/stage.sh first"; exit 1; }
rm -rf p1 p2 p3 && mkdir -p p1 p2 p3
cat a/warpso.a b/warpso.b > full.xz
head -c $((54 * 1024 * 1024)) full.xz > p1/a1
tail -c +$((54 * 1024 * 1024 + 1)) full.xz > p2/a2
rm full.xz
[ -f b/cache.tar.xz ] && cp b/cache.tar.xz p2/
cp b/site.tar.xz p3/ && : > p3/warpso.b        # setup.sh reads part a from /tmp/pay, the (empty) rest here
sed 's#c = os.path.join(b, "cache.tar.xz")#c = "/tmp/pay/cache.tar.xz"#' b/setup.sh > p3/setup.sh
grep -q '/tmp/pay/cache.tar.xz' p3/setup.sh || { echo "setup.sh changed: edit the cache path by hand"; exit 1; }
du -sh p1 p2 p3
