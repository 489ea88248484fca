#!/usr/bin/env bash
# A 9-minute GPU training run: one call on one GPU (an H100 in mind), no registry needed.
#   1. the machine's python and torch, and the few wheels from GPU_CHECK_WHEELS=DIR
#      (benchmarks/gpu_env.sh, as gpu_check.sh);
#   2. SynthRooms on every core at once: GPU_TRAIN_SCENES (4) scenes of 100 frames per
#      process, one process per core (seeds 101, 102, ...; 64 scenes on 16 cores, against the
#      CPU runs' 30), and the main validation set (synth_val12, seed 2) beside them;
#   3. FCAF3D single-view (configs/det_synth_sv.json) and the online detector on it
#      (configs/det_synth_online_adapters.json, adapters only) at ten times the CPU runs'
#      frames (60,000 and 64,000: batches of 16 frames and 8 clips), bf16, each cut to the
#      steps its measured speed fits in its share of the time (the JSON says which);
#      GPU_TRAIN_SEMSEG=1 adds MinkUNet single-view and online the same way;
#   4. the online benchmark of both rows on synth_val12, every column, on the GPU;
#   5. at most 8 files into GPU_TRAIN_OUT (default benchmarks/results/gpu_train): each run's
#      fp16 weights (online3d export; NAME.safetensors, a few MB), the benchmark JSON(s) and
#      gpu_train.json (GPU, torch, backend, steps, speeds, seconds, each run's config and
#      exported config: config.json + NAME.safetensors make its run folder again).
# Within GPU_TRAIN_SECONDS (540) in all. Without a GPU it stops at once with exit code 2.
#
#   GPU_CHECK_WHEELS=wheels/ bash benchmarks/gpu_train.sh
set -uo pipefail
cd "$(dirname "$0")/.."
ROOT=$(pwd)
OUT=${GPU_TRAIN_OUT:-$ROOT/benchmarks/results/gpu_train}
WORK=${GPU_TRAIN_WORK:-$(mktemp -d /tmp/online3d_gpu_train.XXXXXX)}
BUDGET=${GPU_TRAIN_SECONDS:-540}
SCENES=${GPU_TRAIN_SCENES:-4}
PY=${PYTHON:-python3}
T0=$SECONDS
mkdir -p "$WORK" "$OUT"
log() { echo "[gpu_train $((SECONDS - T0)) s] $*"; }
left() { echo $((BUDGET - (SECONDS - T0))); }

# shellcheck source=benchmarks/gpu_env.sh
source "$ROOT/benchmarks/gpu_env.sh"
OL=("$PY" -m online3d)

# --- 2. data on every core -----------------------------------------------------------------
CORES=$(nproc)
log "SynthRooms: $CORES processes of $SCENES scenes, and synth_val12"
pids=()
for k in $(seq 1 "$CORES"); do
    OMP_NUM_THREADS=1 "${OL[@]}" synth --scenes "$SCENES" --frames 100 --speed 0.05 0.2 --seed $((100 + k)) \
        --out "$WORK/parts/$k" --quiet > "$WORK/synth_$k.log" 2>&1 &
    pids+=($!)
done
OMP_NUM_THREADS=1 "${OL[@]}" synth --scenes 12 --frames 20 120 --speed 0.05 0.2 --seed 2 \
    --out "$WORK/data/synth_val12" --quiet > "$WORK/synth_val.log" 2>&1 &
pids+=($!)
for p in "${pids[@]}"; do
    wait "$p" || { log "a SynthRooms process failed:"; tail -3 "$WORK"/synth_*.log; exit 1; }
done
mkdir -p "$WORK/data/train"
for k in $(seq 1 "$CORES"); do
    mv "$WORK/parts/$k"/synth_* "$WORK/data/train/"
done
cp "$WORK/parts/1/scannetv2-labels.combined.tsv" "$WORK/data/train/"
log "data: $(ls -d "$WORK"/data/train/synth_* | wc -l) training scenes"

# --- 3. training, each run cut to what its measured speed fits -----------------------------
# run NAME CONFIG TARGET_STEPS BATCH LR INIT SHARE: calibrates on 30 steps, then trains
# min(TARGET, speed x SHARE x the time left) steps; records the plan in WORK/plan.tsv
: > "$WORK/plan.tsv"
run() {
    local name=$1 config=$2 target=$3 batch=$4 lr=$5 init=$6 share=$7
    "$PY" - "$ROOT/configs/$config.json" "$WORK" "$name" "$target" "$batch" "$lr" "$init" \
        "$CORES" << 'PYEOF' || return 1
import json, sys
from pathlib import Path
src, work, name, steps, batch, lr, init, cores = sys.argv[1:]
cfg = json.loads(Path(src).read_text())
cfg["name"] = name
t = cfg["train"]
t.update(steps=int(steps), batch_size=int(batch), lr=float(lr), device="cuda", amp="bf16",
         workers=max(1, min(12, int(cores) - 2)), log_every=10, checkpoint_every=10**6,
         snapshot_steps=[], init_from=None if init == "-" else f"{work}/runs/{init}")
t["image_pretrain_steps"] = min(int(t.get("image_pretrain_steps", 0)), 100)
cfg["data"].update(train_root=f"{work}/data/train", val_root=f"{work}/data/synth_val12")
Path(work, f"{name}.json").write_text(json.dumps(cfg, indent=2))
PYEOF
    timeout "$(left)" "${OL[@]}" train "$WORK/$name.json" --out "$WORK/calib_$name" \
        --stop-after 30 --quiet > "$WORK/calib_$name.log" 2>&1
    local rate
    rate=$(tail -1 "$WORK/calib_$name/log.jsonl" 2> /dev/null |
        "$PY" -c "import json, sys; print(json.loads(sys.stdin.read())['it_per_s'])") ||
        { log "$name: calibration failed:"; tail -5 "$WORK/calib_$name.log"; return 1; }
    local steps
    steps=$("$PY" -c "print(max(50, min($target, int($rate * $share * $(left) * 0.85))))")
    log "$name: $rate steps/s in calibration; training $steps of $target steps"
    "$PY" - "$WORK/$name.json" "$steps" << 'PYEOF'
import json, sys
from pathlib import Path
p = Path(sys.argv[1]); cfg = json.loads(p.read_text()); cfg["train"]["steps"] = int(sys.argv[2])
p.write_text(json.dumps(cfg, indent=2))
PYEOF
    local t=$SECONDS
    timeout "$(left)" "${OL[@]}" train "$WORK/$name.json" --out "$WORK/runs/$name" --quiet \
        > "$WORK/train_$name.log" 2>&1
    local rc=$?
    printf '%s\t%s\t%s\t%s\t%s\t%s\n' "$name" "$target" "$steps" "$rate" "$((SECONDS - t))" \
        "$rc" >> "$WORK/plan.tsv"
    [ $rc -eq 0 ] || { log "$name FAILED (rc $rc):"; tail -5 "$WORK/train_$name.log"; return 1; }
}
# shares of the time left when each starts (benchmark and export keep ~90 s)
run det_gpu_sv det_synth_sv 3750 16 0.002 - 0.45 || exit 1
run det_gpu_online det_synth_online_adapters 1000 8 0.002 det_gpu_sv 0.45 || exit 1
METHODS=(--method "FCAF3D-SV (GPU):sv=$WORK/runs/det_gpu_sv"
    --method "FCAF3D online (GPU):online=$WORK/runs/det_gpu_online")
if [ "${GPU_TRAIN_SEMSEG:-0}" = 1 ]; then
    run seg_gpu_sv semseg_synth_sv 5000 16 0.004 - 0.4 &&
        run seg_gpu_online semseg_synth_online_adapters 1000 8 0.002 seg_gpu_sv 0.5
fi

# --- 4. the online benchmark on the GPU ----------------------------------------------------
log "benchmark (detection, synth_val12, every column)"
timeout "$(left)" "${OL[@]}" benchmark --task detection --data "$WORK/data/synth_val12" \
    "${METHODS[@]}" --device cuda --out "$WORK/online_detection_gpu" --quiet \
    > "$WORK/benchmark.log" 2>&1 || { log "benchmark FAILED:"; tail -5 "$WORK/benchmark.log"; }
cp "$WORK/online_detection_gpu.json" "$OUT/" 2> /dev/null
if [ -d "$WORK/runs/seg_gpu_online" ]; then
    timeout "$(left)" "${OL[@]}" benchmark --task semseg --data "$WORK/data/synth_val12" \
        --method "MkNet-SV (GPU):sv=$WORK/runs/seg_gpu_sv" \
        --method "MkNet online (GPU):online=$WORK/runs/seg_gpu_online" --device cuda \
        --out "$WORK/online_semseg_gpu" --quiet > "$WORK/benchmark_semseg.log" 2>&1
    cp "$WORK/online_semseg_gpu.json" "$OUT/" 2> /dev/null
fi

# --- 5. at most 8 files back -----------------------------------------------------------------
for name in det_gpu_sv det_gpu_online seg_gpu_sv seg_gpu_online; do
    [ -f "$WORK/runs/$name/model.safetensors" ] || continue
    "${OL[@]}" export "$WORK/runs/$name" "$WORK/export/$name" > /dev/null 2>&1 || continue
    cp "$WORK/export/$name/model.safetensors" "$OUT/$name.safetensors"
done
"$PY" - "$WORK" "$OUT" "$BACKEND" "$((SECONDS - T0))" << 'PYEOF'
import json, subprocess, sys
from pathlib import Path
import torch
work, out, backend, secs = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3], int(sys.argv[4])
runs = {}
for line in (work / "plan.tsv").read_text().splitlines():
    name, target, steps, rate, s, rc = line.split("\t")
    log = work / "runs" / name / "log.jsonl"
    last = json.loads(log.read_text().splitlines()[-1]) if log.is_file() else {}
    runs[name] = {"target_steps": int(target), "steps": int(steps), "calib_it_per_s": float(rate),
                  "seconds": int(s), "rc": int(rc), "it_per_s": last.get("it_per_s"),
                  "loss": last.get("loss"), "max_mem_gib": last.get("max_mem_gib"),
                  "config": json.loads((work / f"{name}.json").read_text())}
    exported = work / "export" / name / "config.json"
    if exported.is_file():  # with OUT/<name>.safetensors, a run folder again
        runs[name]["export_config"] = json.loads(exported.read_text())
bench = {}
for f in sorted(out.glob("online_*_gpu.json")):
    res = json.loads(f.read_text())
    bench[f.stem] = {m: {c: {k: v for k, v in r.items() if isinstance(v, float)}
                         for c, r in cols.items()} for m, cols in res["results"].items()}
files = sorted(p.name for p in out.iterdir())
commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True).stdout
result = {"benchmark": "gpu_train", "gpu": torch.cuda.get_device_name(0), "torch": torch.__version__,
          "sparse_backend": backend, "commit": commit.strip(), "seconds": secs,
          "training_scenes": len(list((work / "data" / "train").glob("synth_*"))),
          "runs": runs, "benchmark_means": bench, "files": files + ["gpu_train.json"]}
(out / "gpu_train.json").write_text(json.dumps(result, indent=2) + "\n")
for name, r in runs.items():
    print(f"{name:<16} {r['steps']:>5}/{r['target_steps']} steps {r['seconds']:>4} s rc {r['rc']}")
print(f"wrote {out} ({len(files) + 1} files, {secs} s)")
PYEOF
