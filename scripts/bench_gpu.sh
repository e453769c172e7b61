#!/usr/bin/env bash
# GTAO on a CUDA machine in one call, from a checkout, with nothing to install: the machine's own
# python with a CUDA build of torch (Triton for compile=True) runs the scripts from the source tree.
#
#   bash scripts/bench_gpu.sh [OUT]        # writes OUT/bench_speed.{json,md} (default out/gpu)
#
# What it measures (scripts/bench_speed.py --device cuda): 1920x1080 and 3840x2160, "high" with the
# scan kernel (backend="kernel": the same Dr.Jit source as on the CPU, traced for CUDA), the torch path
# eager and with compile=True, the bitmask model, the paper's half-resolution slice (1 x 6 steps at
# 960x540), the gather floors, the cold compiles and the peak memory. Expect 3-5 minutes, most of it
# compiling. The kernel rows need the 'kernel' extra (drjit) in that python; without it they are
# skipped with the reason printed. Before the timings, scripts/check_kernels.py holds every kernel's
# CUDA build to its torch path (the scan, the 4x4 filter, the shading's lookup; float64).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT_DIR=${1:-${OUT:-out/gpu}}
PY=${PYTHON:-python3}
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1
"$PY" - <<'PYEOF'
import torch
assert torch.cuda.is_available(), "bench_gpu.sh: torch sees no CUDA device"
print("torch", torch.__version__, "on", torch.cuda.get_device_name())
try:
    import drjit
    print("drjit", drjit.__version__, "CUDA back end:", bool(drjit.has_backend(drjit.JitBackend.CUDA)))
except ImportError:
    print("drjit is not installed: the kernel rows will be skipped (pip install 'torchocc[kernel]')")
PYEOF
# the kernels' CUDA build against the torch path first (written beside the timings; a failure is
# reported and the timings still run)
mkdir -p "$OUT_DIR"
"$PY" scripts/check_kernels.py --device cuda | tee "$OUT_DIR/check_kernels.txt" \
    || echo "bench_gpu.sh: a kernel differs from its torch path on CUDA (above, and $OUT_DIR/check_kernels.txt)"
"$PY" scripts/bench_speed.py --device cuda --sizes 1920x1080,960x540,3840x2160 --out "$OUT_DIR"
