#!/usr/bin/env bash
# The GPU check in one command, for a machine with an NVIDIA GPU and driver (docs/gpu.md): a venv,
# onnxruntime-gpu and tensorrt from the package index, this checkout (no torch), then
# scripts/gpu_check.py (engines fp32/fp16 through onnxruntime's TensorRT provider and TensorRT's
# builder, parity with the CPU provider, latency per K). Bounded at 5 minutes in all on an
# H100-class machine: the Python part gets what the install left of it.
#
#   scripts/gpu_check.sh                      # report in results/gpu-check/
#   scripts/gpu_check.sh --out DIR --iters 500   # arguments go to scripts/gpu_check.py
#   GPU_CHECK_VENV=DIR scripts/gpu_check.sh   # another venv (default .cache/gpu-venv, reused)
#
# The pins agree on CUDA: onnxruntime-gpu 1.32.0 is built with CUDA 13 and its TensorRT provider
# links TensorRT 10 (libnvinfer.so.10, libcudart.so.13, libcudnn.so.9), so TensorRT is
# tensorrt-cu13 10.16 (TensorRT 11 has another soname). A driver older than CUDA 13's (< 580)
# gets the CUDA 12 pair: onnxruntime-gpu 1.26.0 (the last CUDA 12 build on the index) and
# tensorrt-cu12 10.16. The TensorRT libraries' wheels live on NVIDIA's package index only (PyPI's
# tensorrt-cu*-libs is a stub that fetches them from there at build time), so pip is given it as an
# extra index (GPU_CHECK_NVIDIA_INDEX; empty: none). Offline: PIP_NO_INDEX=1 PIP_FIND_LINKS=WHEELDIR.
# Exit status: gpu_check.py's (0 pass, 1 a parity check or a build failed), 2 no GPU, 3 install failed.
set -euo pipefail
BOUND_S=300
start=$SECONDS
cd "$(dirname "$0")/.."

if ! command -v nvidia-smi >/dev/null 2>&1 || ! nvidia-smi -L >/dev/null 2>&1; then
    echo "gpu_check.sh: no NVIDIA GPU or driver here (nvidia-smi missing or failing): nothing to check." >&2
    echo "  The CPU part alone: python scripts/gpu_check.py --cpu-only" >&2
    exit 2
fi
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader
cuda_major=$(nvidia-smi | sed -n 's/.*CUDA Version: *\([0-9]*\).*/\1/p' | head -n 1)
if [ "${cuda_major:-0}" -ge 13 ]; then
    pins=("onnxruntime-gpu[cuda,cudnn]==1.32.0" "tensorrt-cu13==10.16.1.11")
else
    pins=("onnxruntime-gpu[cuda,cudnn]==1.26.0" "tensorrt-cu12==10.16.1.11")
fi
echo "driver's CUDA: ${cuda_major:-unknown}; installing ${pins[*]}"

VENV=${GPU_CHECK_VENV:-.cache/gpu-venv}
PYTHON=${PYTHON:-python3}
if [ ! -x "$VENV/bin/python" ]; then
    "$PYTHON" -m venv "$VENV"
fi
NVIDIA_INDEX=${GPU_CHECK_NVIDIA_INDEX-https://pypi.nvidia.com}
pip_install() { "$VENV/bin/python" -m pip install --quiet --disable-pip-version-check ${NVIDIA_INDEX:+--extra-index-url "$NVIDIA_INDEX"} "$@"; }
# The CPU onnxruntime would shadow the GPU build (both are the module onnxruntime).
"$VENV/bin/python" -m pip uninstall --quiet --yes onnxruntime >/dev/null 2>&1 || true
if ! pip_install "${pins[@]}" || ! pip_install -e .; then
    echo "gpu_check.sh: installing ${pins[*]} and this checkout into $VENV failed (pip's message above)." >&2
    exit 3
fi
echo "installed in $((SECONDS - start)) s"

# The TensorRT provider opens libnvinfer.so.10 and the CUDA libraries by name: point the loader at
# the wheels' folders (gpu_check.py also preloads them; this covers the provider's own dlopen).
site=$("$VENV/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
libs=$(find "$site/tensorrt_libs" "$site/nvidia" -name 'lib*.so*' -printf '%h\n' 2>/dev/null | sort -u | paste -sd: -)
export LD_LIBRARY_PATH="${libs}${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"

# What is left of the bound, less a minute for the last build, its timing and the report.
budget=$((BOUND_S - (SECONDS - start) - 60))
[ "$budget" -lt 30 ] && budget=30
exec "$VENV/bin/python" scripts/gpu_check.py --budget-s "$budget" "$@"
