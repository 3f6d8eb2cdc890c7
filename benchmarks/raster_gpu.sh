#!/usr/bin/env bash
# One GPU call (issue 25): gsplat 1.5.3 and our rasteriser (capacity, sort, pallas) on the same card, scenes
# and poses, then the Pallas tests compiled for the GPU.  Carry .whl (gsplat-1.5.3-py3-none-any.whl; the
# image has torch, ninja, rich, jaxtyping; gsplat builds its CUDA on first use, about 80 s).  Writes to $OUT:
# raster_gpu_gsplat.json, raster_gpu.json (rows, ratios to gsplat, PSNR), gsplat.log, ours.log, tests.log.
set -u
# SKIP_INSTALL=1: the caller installed the wheels into /tmp/site already (e.g. beside device_session.sh)
[ "${SKIP_INSTALL:-0}" = 1 ] || python3 -m pip install -q --no-index --no-deps --target /tmp/site .whl/gsplat-1.5.3-py3-none-any.whl || exit 1
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false OUT=${OUT:-/tmp/raster_out}
mkdir -p "$OUT"; nvidia-smi -L; T0=$SECONDS
JAX_PLATFORMS=cpu timeout 200 python3 benchmarks/bench_raster_gpu.py --phase gsplat --budget-s 120 --out-dir "$OUT" \
  > "$OUT/gsplat.log" 2>&1; echo "gsplat rc $? at $((SECONDS - T0)) s"
JAX_PLATFORMS=cuda timeout 230 python3 benchmarks/bench_raster_gpu.py --phase ours --budget-s 180 --out-dir "$OUT" \
  > "$OUT/ours.log" 2>&1; echo "ours rc $? at $((SECONDS - T0)) s"
JAX_PLATFORMS=cuda timeout 80 python3 -m pytest -q -p no:xdist -p no:cacheprovider -o addopts="" \
  tests/test_kernels_pallas.py > "$OUT/tests.log" 2>&1; echo "tests rc $? at $((SECONDS - T0)) s"
tail -n 4 "$OUT/tests.log"; tail -n 40 "$OUT/gsplat.log" | grep -v "^ " | tail -n 8; tail -n 30 "$OUT/ours.log"
