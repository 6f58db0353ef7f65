#!/usr/bin/env bash
# The CUDA check, in one go (issue 24): on a machine with an NVIDIA GPU, from the project root,
#   bash benchmarks/gpu_check.sh            # never run yet; each step has a time limit (12 min in all)
# 1. the CUDA tests (every test parametrised over devices, spconv's CUDA backend if installed),
# 2. the OpenPCDet equivalence tests with the model on the GPU (PARTA2_TEST_DEVICE=cuda),
# 3. CUDA vs CPU on the paper's KITTI models (benchmarks/gpu_equivalence.py),
# 4. GPU benchmarks: bench_detector at KITTI scale (inference ms/frame, training s/frame,
#    peak memory), the OpenPCDet architecture, and the sparse UNet,
# then writes the figures between the gpu-check markers of benchmarks/RESULTS.md
# (benchmarks/gpu_report.py). Logs: $OUT (default benchmarks/gpu_check/). Exit status:
# non-zero when a step failed; the report says which.
set -u
PY=${PY:-.venv/bin/python}
OUT=${OUT:-benchmarks/gpu_check}
mkdir -p "$OUT"
if ! $PY -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 1)"; then
  echo "gpu_check: torch sees no CUDA device (pip install a CUDA build of torch)" >&2
  exit 2
fi
status=0
step() {  # step NAME TIMEOUT_S COMMAND...
  local name=$1 limit=$2; shift 2
  local t0=$(date +%s)
  timeout "$limit" "$@" > "$OUT/$name.log" 2>&1
  local rc=$?
  echo "$name rc=$rc seconds=$(( $(date +%s) - t0 ))" | tee -a "$OUT/steps.txt"
  [ $rc -eq 0 ] || status=1
}
: > "$OUT/steps.txt"
{ nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null
  $PY -c "import torch; print('torch', torch.__version__, 'cuda', torch.version.cuda, torch.cuda.get_device_name(0))"
} > "$OUT/device.txt"
step cuda_tests 180 $PY -m pytest -q -x -k "cuda or spconv" tests/geometry tests/ops tests/sparse
step openpcdet_on_cuda 150 env PARTA2_TEST_DEVICE=cuda $PY -m pytest -q -x tests/openpcdet/test_openpcdet_equivalence.py
step cuda_vs_cpu 150 $PY benchmarks/gpu_equivalence.py --device cuda --frames 3 --json "$OUT/cuda_vs_cpu.json"
step bench_detector 150 $PY benchmarks/bench_detector.py --device cuda --threads 2 --frames 10 --steps 5
step bench_openpcdet 90 $PY benchmarks/bench_detector.py --device cuda --threads 2 --frames 10 --steps 0 --config configs/openpcdet_parta2_kitti.yaml
$PY benchmarks/gpu_report.py "$OUT" benchmarks/RESULTS.md || status=1
exit $status
