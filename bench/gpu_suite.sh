#!/usr/bin/env bash
# Issue #9's GPU benchmarks as named groups, for one device call each once bench/stage_gpu.sh's
# bundles are unpacked into /tmp/site. Each command's output goes to the terminal and to
# $OUT/<group>-<n>.log (./gpu-logs without $OUT); a command past its time limit is stopped and
# logged as such, and the next one runs.
#
# usage (from the repository root):   bash bench/gpu_suite.sh GROUP [GROUP ...]
#   predict   model.predict and backbone+neck forward against spconv, scannet and synthetic_small,
#             with and without the coordinate plan, TF32, fp16 autocast (also with the inference
#             convs on the mma kernels)
#   profile   every layout's row gathers on the Warp kernel; per-stage forward, torch profiler, the
#             lines where predict waits; the fp16 training step's profile and the lines where it waits
#   gathers   the row gathers of one submanifold map: the Warp kernel (1D launch, 64- and 32-bit
#             words), its 2D launch, index_select, a contiguous copy; the mma kernels (gather + GEMM
#             in one) against the row gather + mm
#   layouts   each conv of the scannet batch-16 training step timed in every layout it can run in
#             (in fp16 the gather layout with and without the mma kernels), fp16 and fp32, against
#             the layouts functional's tables choose
#   tests     the tests marked gpu: the network's first, then the others (not the tile kernels')
#   train     training steps against spconv (scannet batch 8 in fp32 and fp16, batch 16 in fp16
#             with its phases timed apart, then without the mma kernels and with the layout rules
#             they had before MMA_MIN_FILL; batch 8 fp16 also with the earlier gather layout: 2^25-element
#             blocks, index_select; ours alone in bf16, the training loop's dtype;
#             synthetic_small batch 16); the training loop's step with its batches prepared
#             ahead against prepared in the step
set -uo pipefail
groups=("$@")
[ ${#groups[@]} -gt 0 ] || { sed -n '2,/^set -uo/p' "$0" | sed '$d'; exit 2; }
for group in "${groups[@]}"; do  # every name checked before the first (long) command runs
  case $group in
    predict|profile|gathers|layouts|tests|train) ;;
    *) echo "unknown group '$group' (predict, profile, gathers, layouts, tests, train)" >&2; exit 2 ;;
  esac
done
cd "$(dirname "$0")/.."
export PYTHONPATH=/tmp/site:$PWD WARP_CACHE_PATH=${WARP_CACHE_PATH:-/tmp/warpcache} PYTHONUNBUFFERED=1
logs=${OUT:-gpu-logs}
mkdir -p "$logs"

step=0
run() {  # run LIMIT_S GROUP COMMAND...: one timed, logged command
  local limit=$1 group=$2; shift 2
  step=$((step + 1))
  local log="$logs/$group-$step.log"
  echo "### $* (limit ${limit}s)" | tee "$log"
  timeout "$limit" "$@" 2>&1 | tee -a "$log"
  local rc=${PIPESTATUS[0]}
  if [ "$rc" -eq 124 ]; then echo "### stopped after ${limit}s" | tee -a "$log"
  elif [ "$rc" -ne 0 ]; then echo "### exit status $rc" | tee -a "$log"; fi
}

speed="python -m bench.model_speed --device cuda"
for group in "${groups[@]}"; do
  case $group in
    predict)
      nvidia-smi --query-gpu=name,driver_version --format=csv,noheader | tee "$logs/card.txt"
      # most telling first, should the call run out: the first also waits for Warp's compiles
      run 240 predict $speed --config scannet --repeats 9 --no-train
      run 60 predict $speed --config scannet --repeats 9 --no-train --amp fp16
      run 60 predict $speed --config scannet --repeats 9 --no-train --amp fp16 --mma-min-fill 0.0 0.0
      run 90 predict $speed --config synthetic_small --repeats 9 --no-train
      run 90 predict $speed --config scannet --repeats 9 --no-train --no-plan
      run 60 predict $speed --config scannet --repeats 9 --no-train --tf32 ;;
    profile)
      run 60 profile $speed --config scannet --repeats 9 --no-train --warp-gather padded,gather
      run 120 profile python -m bench.model_forward --config scannet --device cuda --repeats 3 --profile 2 --syncs
      run 150 profile $speed --config scannet --repeats 3 --batch 8 --amp fp16 --profile 1 --syncs ;;
    gathers)
      run 120 gathers python -m bench.row_gather --sizes 1e5 1e6 --repeats 5
      run 90 gathers python -m bench.mma_conv --repeats 5 ;;
    layouts)
      layouts="python -m bench.model_forward --config scannet --device cuda --convs 16 --train-layouts --time-layouts --repeats 3"
      run 200 layouts $layouts --amp fp16
      run 300 layouts $layouts ;;
    tests)
      net="tests/test_sparse.py tests/test_sparse_network.py tests/test_model_tun3d.py tests/test_nms.py tests/test_runtime.py"
      run 200 tests python -m pytest -q -m gpu $net
      # the rest, less the tile kernels (their cuBLASDx link takes minutes; run them on their own)
      run 300 tests python -m pytest -q -m gpu tests $(printf -- '--ignore=%s ' $net tests/test_sparse_tile.py) ;;
    train)
      run 200 train $speed --config scannet --repeats 3 --batch 8
      run 150 train $speed --config scannet --repeats 3 --batch 8 --amp fp16
      run 200 train $speed --config scannet --repeats 3 --batch 16 --amp fp16 --phases  # the issue's batch
      run 150 train python -m bench.prepare_ahead --device cuda --config scannet --batch 16 --steps 8 --rounds 3
      run 100 train $speed --config scannet --repeats 3 --batch 16 --amp fp16 --mma off
      run 100 train $speed --config scannet --repeats 3 --batch 16 --amp fp16 --mma-min-fill none none
      run 150 train $speed --config scannet --repeats 3 --batch 8 --amp fp16 --gather-block-elements 33554432 --warp-gather none
      run 120 train $speed --config scannet --repeats 3 --batch 8 --amp bf16
      run 150 train $speed --config synthetic_small --repeats 3 --batch 16 ;;
  esac
done
