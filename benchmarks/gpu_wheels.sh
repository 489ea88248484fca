#!/usr/bin/env bash
# The wheels a CUDA (or ROCm) torch machine lacks for online3d's core and the GPU check, for a
# machine that reaches no registry: run this where the registry is reachable, carry DIR there,
# then  GPU_CHECK_WHEELS=DIR bash benchmarks/gpu_check.sh  installs only from DIR.
#
#   bash benchmarks/gpu_wheels.sh DIR [PYTHON_VERSION]     (default 3.12, the GPU machine's)
#
# Downloads spconv-triton (the GPU sparse backend, pure Python over the Triton that every CUDA
# and ROCm torch brings) and the small libraries the core or the check may miss there: plyfile,
# tqdm, safetensors (manylinux x86_64). numpy, scipy, pillow, pytest and torch itself are taken
# from the machine (gpu_check.sh says which one is missing). Stops if DIR passes 5 MB.
set -euo pipefail
DIR=${1:?usage: bash benchmarks/gpu_wheels.sh DIR [PYTHON_VERSION]}
PYV=${2:-3.12}
PY=${PYTHON:-python3}
WANT=("spconv-triton==1.0.0" "plyfile>=1.0" "tqdm>=4.66" "safetensors>=0.4")
mkdir -p "$DIR"
"$PY" -m pip download --quiet --disable-pip-version-check --no-deps --only-binary=:all: \
    --python-version "$PYV" --implementation cp --platform manylinux_2_28_x86_64 \
    --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 -d "$DIR" "${WANT[@]}"
KB=$(du -sk "$DIR" | cut -f1)
ls -l "$DIR"
if [ "$KB" -gt 5120 ]; then
    echo "gpu_wheels: $DIR holds $KB KiB, more than the 5 MB a GPU check may carry" >&2
    exit 1
fi
echo "gpu_wheels: $DIR holds $KB KiB for Python $PYV; on the GPU machine:" \
    "GPU_CHECK_WHEELS=$DIR bash benchmarks/gpu_check.sh"
