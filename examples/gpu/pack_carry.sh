#!/usr/bin/env bash
# Once per checkout, on the CPU machine, from the project's root: the ignored folders that calls
# 1 and 2 carry to the GPU machine (Python 3.12, no package index). `.warp-a`/`.warp-b` come from
# ../shared/device/pack-warp (Warp 1.19.0's CUDA library in two halves); this adds `.warp-c`
# (warp-clang.so, which CPU kernels need, xz-compressed: about 10 minutes on 2 cores at nice
# 15), `.wheels-a` and `.wheels-b` (the cp312 wheels that machine lacks), and lists the folders
# in .git/info/exclude. WARP_VERSION (default 1.19.0) must match the one pack-warp packed.
set -euo pipefail
cd "$(git rev-parse --show-toplevel)"
version=${WARP_VERSION:-1.19.0}
[ -d .warp-a ] && [ -d .warp-b ] || ../shared/device/pack-warp "$version"
plat=(--only-binary=:all: --python-version 3.12 --implementation cp --no-deps
  --platform manylinux2014_x86_64 --platform manylinux_2_17_x86_64
  --platform manylinux_2_28_x86_64 --platform manylinux_2_34_x86_64 --platform any)
mkdir -p .wheels-a .wheels-b
python3 -m pip download -q "${plat[@]}" -d .wheels-a potpourri3d trimesh tqdm gymnasium \
  cloudpickle farama-notifications pytest pluggy iniconfig pytorch-kinematics absl-py \
  pytorch-seed arm-pytorch-utilities
python3 -m pip download -q "${plat[@]}" -d .wheels-b lxml
if [ ! -f .warp-c/warp-clang.so.xz ]; then
  work=$(mktemp -d)
  trap 'rm -rf "$work"' EXIT
  python3 -m pip download -q "${plat[@]}" -d "$work" "warp-lang==$version"
  (cd "$work" && unzip -q warp_lang-*.whl 'warp/bin/warp-clang.so')
  mkdir -p .warp-c
  nice -n 15 xz -9e -T1 -c "$work/warp/bin/warp-clang.so" > .warp-c/warp-clang.so.xz.tmp
  mv .warp-c/warp-clang.so.xz.tmp .warp-c/warp-clang.so.xz
fi
for d in .warp-a .warp-b .warp-c .wheels-a .wheels-b .wheels-m .snap .pack .resume out; do
  grep -qx "/$d/" .git/info/exclude 2>/dev/null || echo "/$d/" >> .git/info/exclude
done
du -sh .warp-a .warp-b .warp-c .wheels-a .wheels-b
