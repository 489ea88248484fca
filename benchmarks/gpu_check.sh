#!/usr/bin/env bash
# One-call GPU check: on a machine with a CUDA (or ROCm) GPU and its own torch, in at most
# GPU_CHECK_SECONDS (480) seconds, and with no registry needed,
#   1. takes the machine's python and torch as they are (never installs torch), and installs
#      into a folder of its own (WORK/site, put on PYTHONPATH with the repo's src/) only the
#      wheels the core lacks there: spconv-triton (the GPU sparse backend where spconv's CUDA
#      build is not installed), plyfile, tqdm, safetensors; from GPU_CHECK_WHEELS=DIR
#      (made beforehand by benchmarks/gpu_wheels.sh DIR where a registry is reachable), else
#      downloaded by gpu_wheels.sh now;
#   2. runs the GPU tests (tests/sparse/test_cuda_parity.py: every layer type, forward and
#      backward, against the CPU path, under the active backend and under spconv-triton);
#   3. trains GPU_CHECK_STEPS (100) steps of each SynthRooms config, stage 1 and stage 2 of
#      every task, on the GPU with bf16 autocast, on a small generated SynthRooms set;
#   4. runs a 1-GPU torchrun job (stage 1, 20 steps) and evaluates its run folder;
#   5. times the online step and the single-view step of every task at 20k points
#      (benchmarks/bench_device_step.py: frames per second and their ratio);
# and writes everything to one JSON (GPU_CHECK_OUT, default benchmarks/results/gpu_check.json):
# the GPU, torch, the sparse backend, each step's seconds and exit code. A step is cut at the
# time left (exit code 124) so that the JSON always comes. Without a GPU it stops at once with
# exit code 2 and says so.
#
#   GPU_CHECK_WHEELS=DIR bash benchmarks/gpu_check.sh        (offline)
#   bash benchmarks/gpu_check.sh                             (downloads the few wheels)
set -uo pipefail
cd "$(dirname "$0")/.."
ROOT=$(pwd)
OUT=${GPU_CHECK_OUT:-$ROOT/benchmarks/results/gpu_check.json}
WORK=${GPU_CHECK_WORK:-$(mktemp -d /tmp/online3d_gpu_check.XXXXXX)}
STEPS=${GPU_CHECK_STEPS:-100}
BUDGET=${GPU_CHECK_SECONDS:-480}
PY=${PYTHON:-python3}
T0=$SECONDS
mkdir -p "$WORK"
STEPS_TSV="$WORK/steps.tsv"
: > "$STEPS_TSV"

log() { echo "[gpu_check $((SECONDS - T0)) s] $*"; }

# --- 1. the machine's torch and the few wheels it lacks (benchmarks/gpu_env.sh) -----------
# shellcheck source=benchmarks/gpu_env.sh
source "$ROOT/benchmarks/gpu_env.sh"


# each step: name, seconds, exit code, log file; cut at the time left (rc 124)
step() {
    local name=$1
    shift
    local t=$SECONDS
    local left=$((BUDGET - 25 - (SECONDS - T0)))
    if [ $left -lt 10 ]; then
        log "$name skipped: the time is spent"
        printf '%s\t0\t124\t%s\n' "$name" "$WORK/$name.log" >> "$STEPS_TSV"
        echo "skipped: no time left" > "$WORK/$name.log"
        return 0
    fi
    log "$name ..."
    timeout "$left" "$@" > "$WORK/$name.log" 2>&1
    local rc=$?
    printf '%s\t%s\t%s\t%s\n' "$name" "$((SECONDS - t))" "$rc" "$WORK/$name.log" >> "$STEPS_TSV"
    [ $rc -eq 0 ] || { log "$name FAILED (rc $rc), last lines:"; tail -5 "$WORK/$name.log"; }
    return 0
}

# --- 2. CUDA tests -----------------------------------------------------------------------
step cuda_tests "$PY" -m pytest -q -p no:cacheprovider -m gpu tests/sparse/test_cuda_parity.py

# --- 3. training on the GPU --------------------------------------------------------------
OL=("$PY" -m online3d)
step synth_data bash -c "'$PY' -m online3d synth --scenes 4 --frames 40 --speed 0.05 0.2 --seed 1 \
    --out '$WORK/data/train' && '$PY' -m online3d synth --scenes 1 --frames 40 --speed 0.05 0.2 --seed 2 \
    --out '$WORK/data/val'"
# the SynthRooms configs, shortened, on the GPU, bf16, on the small set; stage 2 (and the
# instance stage 1) start from the runs made just before
"$PY" - "$ROOT" "$WORK" "$STEPS" << 'EOF' || exit 1
import json, sys
from pathlib import Path
root, work, steps = Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3])
init = {"semseg_synth_online_adapters": "semseg_synth_sv", "det_synth_sv": None,
        "det_synth_online_adapters": "det_synth_sv", "inst_synth_sv": "det_synth_sv",
        "inst_synth_online_adapters": "inst_synth_sv", "semseg_synth_sv": None}
(work / "configs").mkdir(exist_ok=True)
for name, parent in init.items():
    cfg = json.loads((root / "configs" / f"{name}.json").read_text())
    t = cfg["train"]
    t.update(steps=steps, device="cuda", amp="bf16", workers=2, checkpoint_every=10**6,
             init_from=str(work / "runs" / parent) if parent else None)
    t["image_pretrain_steps"] = min(t.get("image_pretrain_steps", 0), 10)
    cfg["data"].update(train_root=str(work / "data" / "train"), val_root=str(work / "data" / "val"))
    (work / "configs" / f"{name}.json").write_text(json.dumps(cfg, indent=2))
EOF
for name in semseg_synth_sv semseg_synth_online_adapters det_synth_sv det_synth_online_adapters \
    inst_synth_sv inst_synth_online_adapters; do
    step "train_$name" "${OL[@]}" train "$WORK/configs/$name.json" --out "$WORK/runs/$name" --quiet
done

# --- 4. torchrun on one GPU, then evaluation of its run folder -----------------------------
step torchrun_1gpu "$PY" -m torch.distributed.run --standalone --nproc_per_node=1 -m online3d train \
    "$WORK/configs/semseg_synth_sv.json" --out "$WORK/runs/torchrun" --stop-after 20 --quiet
step eval_torchrun_run "${OL[@]}" eval "$WORK/runs/torchrun" --data "$WORK/data/val" --device cuda \
    --quiet

# --- 5. online vs single-view step at 20k points -------------------------------------------
step step_timing "$PY" benchmarks/bench_device_step.py --device cuda --points 20000 \
    --out "$WORK/step_timing.json"

# --- the JSON ------------------------------------------------------------------------------
"$PY" - "$WORK" "$OUT" "$BACKEND" "$((SECONDS - T0))" "${INSTALLED[*]:-}" << 'EOF'
import json, subprocess, sys
from pathlib import Path
import torch
work, out, backend, secs = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3], int(sys.argv[4])
installed = sys.argv[5].split()
steps = {}
for line in (work / "steps.tsv").read_text().splitlines():
    name, s, rc, logf = line.split("\t")
    tail = Path(logf).read_text(errors="replace").splitlines()[-3:]
    steps[name] = {"seconds": int(s), "rc": int(rc), "last_lines": tail}
for name, row in steps.items():
    if name.startswith("train_"):
        log = work / "runs" / name[len("train_"):] / "log.jsonl"
        if log.is_file():
            last = json.loads(log.read_text().splitlines()[-1])
            row.update(steps_done=last["step"], it_per_s=last["it_per_s"], loss=last["loss"],
                       max_mem_gib=last.get("max_mem_gib"))
timing = work / "step_timing.json"
commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True).stdout
result = {
    "benchmark": "gpu_check", "gpu": torch.cuda.get_device_name(0),
    "torch": torch.__version__, "cuda": torch.version.cuda,
    "hip": getattr(torch.version, "hip", None), "sparse_backend": backend,
    "wheels_installed": installed,
    "commit": commit.strip(), "seconds": secs, "all_passed": all(r["rc"] == 0 for r in steps.values()),
    "steps": steps,
    "step_timing": json.loads(timing.read_text()) if timing.is_file() else None,
}
out.parent.mkdir(parents=True, exist_ok=True)
out.write_text(json.dumps(result, indent=2) + "\n")
print(f"{'step':<36}{'s':>6}{'rc':>4}  it/s, peak GiB")
for name, r in steps.items():
    print(f"{name:<36}{r['seconds']:>6}{r['rc']:>4}  {r.get('it_per_s', '')} {r.get('max_mem_gib', '')}")
if result["step_timing"]:
    for task, r in result["step_timing"]["tasks"].items():
        print(f"{task:<11} online {r['online_fps']:.1f} fps, SV {r['sv_fps']:.1f} fps, "
              f"online/SV {r['online_over_sv']:.2f}")
print(f"wrote {out} ({secs} s)")
sys.exit(0 if result["all_passed"] else 1)
EOF
