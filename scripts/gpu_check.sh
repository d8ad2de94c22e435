#!/usr/bin/env bash
# The GPU checks in one script, sized for <= 8 minutes on one H100/H200:
#   1. the CUDA-only tests: the camera front end (tests/models/perception/test_perception_cuda.py:
#      aggregation on CUDA == the naive loop, autocast fp16/bf16 forward close to fp32 with fp32
#      state, a training step under autocast, 3 steps of the perception stage under bf16 and
#      fp16 on the bundled images) and the Mamba block on CUDA (tests/models/test_ssm.py: CUDA
#      == CPU; against mamba_ssm where it is installed);
#   2. the main job on CUDA (tests/reproduce/test_reproduce_cuda.py, issue #25): a tiny
#      `reproduce --device cuda` writes the CPU run's files from the same first loss; with two or
#      more GPUs also torchrun with one nccl rank per GPU against the one-process run;
#   3. bench_perception.py on the GPU: batch-1 forward of ResNet-18 @ 352x128 and ResNet-50 @
#      704x256 + the full detector at fp32, fp16 and bf16 (latency and FLOPs per part);
#   4. training-step throughput (forward, matching, losses, backward, AdamW) at batch 2 under
#      bf16 and fp16 autocast.
# Every part has its own time limit (120 + 150 + 100 + 110 s), so the script ends within 8
# minutes whatever happens; the first failing part stops it (set -e).
#
#   bash scripts/gpu_check.sh            # from anywhere; PYTHON=... to pick the interpreter
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON="${PYTHON:-python}"
export PYTHONPATH="$PWD/src${PYTHONPATH:+:$PYTHONPATH}"
"$PYTHON" -c "import torch, torchvision; assert torch.cuda.is_available(), 'no CUDA device'; \
print('gpu_check:', torch.cuda.get_device_name(0), 'torch', torch.__version__, \
'torchvision', torchvision.__version__)"
echo "== 1/4 CUDA-only tests"
timeout 120 "$PYTHON" -m pytest -q -rs -p no:cacheprovider tests/models/perception/test_perception_cuda.py \
  tests/models/test_ssm.py::test_cuda_matches_cpu tests/models/test_ssm.py::test_against_real_mamba_ssm
echo "== 2/4 the main job on CUDA (one process; nccl ranks where there are 2+ GPUs)"
timeout 150 "$PYTHON" -m pytest -q -rs -p no:cacheprovider tests/reproduce/test_reproduce_cuda.py
echo "== 3/4 forward benchmark (fp32, fp16, bf16)"
timeout 100 "$PYTHON" benchmarks/bench_perception.py --device cuda --dtypes fp32,fp16,bf16 \
  --repeats 10 --threads 0 --parts forward
echo "== 4/4 training-step throughput (batch 2, bf16 and fp16 autocast)"
timeout 110 "$PYTHON" benchmarks/bench_perception.py --device cuda --dtypes bf16,fp16 \
  --threads 0 --parts train --train-steps 10 --train-batch 2
echo "gpu_check: all parts passed"
