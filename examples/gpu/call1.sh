#!/usr/bin/env bash
# Call 1: Warp's first half to /tmp/warp, carried wheels, machine check, torch-only benchmarks.
source "$(dirname "$0")/common.sh"
mkdir -p /tmp/warp /tmp/pylib
[ -d .warp-a ] && cp .warp-a/* /tmp/warp/
[ -d .wheels-a ] && python3 -m pip install -q --no-deps --no-index --no-compile --target /tmp/pylib .wheels-a/*.whl
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
python3 -c "import sys, torch, numpy, scipy; print(sys.version.split()[0], 'torch', torch.__version__, 'numpy', numpy.__version__, 'scipy', scipy.__version__, torch.cuda.get_device_name())"
python3 -c "import matplotlib, gymnasium, pytest, trimesh, potpourri3d, tqdm; print('matplotlib', matplotlib.__version__, 'gymnasium', gymnasium.__version__, 'pytest', pytest.__version__)"
nproc
log "BA-Net inference latency (CUDA, with host-device copies)"
timeout 90 python3 examples/bench_banet.py --device cuda --configs w8x2 --paths eager fp32 fp16 bf16 --repeats 50 --warmup 10 2>&1 | tee "$OUT/bench_banet_cuda.txt"
log "BA-Net training throughput"
timeout 60 python3 examples/bench_banet.py --device cuda --mode train --batch 32 --configs w8x2 --paths bf16 fp32 --repeats 5 --warmup 2 2>&1 | tee "$OUT/bench_banet_train.txt"
log done
