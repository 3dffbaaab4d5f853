#!/usr/bin/env bash
# Call 1: Warp's first half to /tmp/warp, carried wheels to /tmp/pylib, machine check.
source "$(dirname "$0")/common.sh"
mkdir -p /tmp/warp /tmp/pylib
[ -d .warp-a ] && cp .warp-a/* /tmp/warp/
# Every carried wheel folder: .wheels-a, and .wheels-b (lxml) / .wheels-m (matplotlib) when they fit.
for w in .wheels-*/; do
  [ -d "$w" ] && python3 -m pip install -q --no-deps --no-index --no-compile --target /tmp/pylib "$w"*.whl
done
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
python3 -c "import sys, torch, numpy, scipy; print(sys.version.split()[0], 'torch', torch.__version__, 'numpy', numpy.__version__, 'scipy', scipy.__version__, torch.cuda.get_device_name())"
python3 -c "import gymnasium, pytest, trimesh, potpourri3d, tqdm; print('gymnasium', gymnasium.__version__, 'pytest', pytest.__version__)"
nproc
log done
