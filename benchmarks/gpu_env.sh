# Sourced by gpu_check.sh and gpu_train.sh (not run alone): the GPU, the machine's own python
# and torch, and the few wheels the core lacks there, installed into WORK/site.
# Needs: PY (the python), WORK (a folder), ROOT (the repo), log(); GPU_CHECK_WHEELS=DIR (from
# benchmarks/gpu_wheels.sh) for a machine without a registry. Sets: PYTHONPATH (WORK/site and
# ROOT/src), BACKEND (the sparse backend), INSTALLED (the wheels it installed). Without a GPU
# it exits with code 2 before anything else.
if nvidia-smi -L > /dev/null 2>&1; then
    log "GPU: $(nvidia-smi -L | head -1)"
elif rocm-smi --showproductname > /dev/null 2>&1; then
    log "GPU: $(rocm-smi --showproductname | grep -m1 -i 'card series' || echo ROCm)"
else
    echo "gpu_check: no NVIDIA GPU here (nvidia-smi is missing or lists no device) and no" \
        "ROCm one (rocm-smi); run this on a machine with a CUDA or ROCm GPU and its driver" >&2
    exit 2
fi

# --- 1. the machine's torch and the few wheels it lacks ------------------------------------
if ! "$PY" -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 1)" 2> /dev/null
then
    echo "gpu_check: $PY has no torch that sees the GPU; install a CUDA or ROCm build of" \
        "torch for it (or point PYTHON= at the python that has one)" >&2
    exit 1
fi
MISSING=$("$PY" -c "
import importlib.util as u
print(' '.join(m for m in ('numpy', 'scipy', 'PIL', 'pytest') if u.find_spec(m) is None))")
if [ -n "$MISSING" ]; then
    echo "gpu_check: $PY lacks $MISSING (the core needs numpy, scipy and pillow, the check" \
        "pytest); install them there first" >&2
    exit 1
fi
WHEELS=${GPU_CHECK_WHEELS:-}
if [ -z "$WHEELS" ]; then
    WHEELS="$WORK/wheels"
    PYV=$("$PY" -c 'import sys; print(f"{sys.version_info[0]}.{sys.version_info[1]}")')
    log "no GPU_CHECK_WHEELS: downloading the wheels (benchmarks/gpu_wheels.sh)"
    PYTHON="$PY" bash benchmarks/gpu_wheels.sh "$WHEELS" "$PYV" > "$WORK/wheels.log" 2>&1 || {
        echo "gpu_check: could not download the wheels (no registry here?); make them" \
            "elsewhere with benchmarks/gpu_wheels.sh DIR and pass GPU_CHECK_WHEELS=DIR" >&2
        tail -3 "$WORK/wheels.log" >&2
        exit 1
    }
fi
SITE="$WORK/site"
mkdir -p "$SITE"
INSTALLED=()
for pair in spconv_triton:spconv_triton plyfile:plyfile tqdm:tqdm safetensors:safetensors; do
    mod=${pair%%:*}
    whl=${pair##*:}
    "$PY" -c "import $mod" 2> /dev/null && continue
    files=("$WHEELS"/"$whl"-*.whl)
    if [ ! -f "${files[0]}" ]; then
        echo "gpu_check: $PY lacks $mod and $WHEELS has no $whl wheel" \
            "(make DIR with benchmarks/gpu_wheels.sh DIR)" >&2
        exit 1
    fi
    "$PY" -m pip install --quiet --disable-pip-version-check --no-index --no-deps --no-compile \
        --target "$SITE" "${files[0]}" || exit 1
    INSTALLED+=("$(basename "${files[0]}")")
done
export PYTHONPATH="$SITE:$ROOT/src${PYTHONPATH:+:$PYTHONPATH}"
BACKEND=$("$PY" -c "from online3d.sparse.conv import BACKEND; print(BACKEND)") || {
    echo "gpu_check: online3d's sparse backend did not load (see above)" >&2
    exit 1
}
log "ready: torch $("$PY" -c 'import torch; print(torch.__version__)'), sparse backend" \
    "$BACKEND, installed: ${INSTALLED[*]:-nothing}"
