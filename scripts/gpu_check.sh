#!/usr/bin/env bash
# The GPU check (docs/benchmarks.md, "GPU"): every stage on CUDA at toy size (the tests marked gpu),
# then a timed 200-step train_block on the demo city that prints samples/s and gathers/s, the cost
# model's GPU constant. One short run on a GPU machine, from the repository root:
#   bash scripts/gpu_check.sh            (set-up first where torch is missing: bash scripts/setup.sh)
set -uo pipefail
cd "$(dirname "$0")/.."
export PYTHONUNBUFFERED=1
python -c "import torch, sys; print('torch', torch.__version__, 'cuda', torch.cuda.is_available(), torch.cuda.get_device_name() if torch.cuda.is_available() else ''); sys.exit(0 if torch.cuda.is_available() else 3)" || { echo "no CUDA device: nothing to check"; exit 3; }
python -m pytest -q -m gpu -p no:cacheprovider; tests=$?
python bench/gpu_check.py --steps "${GPU_CHECK_STEPS:-200}"; timed=$?
echo "gpu tests exit $tests, timed train_block exit $timed"
exit $(( tests != 0 || timed != 0 ))
