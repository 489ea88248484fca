"""End to end on the official ScanNet download layout (issue 14): generate raw-layout rooms,
``online3d prepare scannet``, a short stage-2 fine-tune on them, then the paper's Tables 1, 2
and 3 with our commands.

SynthRooms rooms are written as ScanNet ships them (``.sens`` with colour at twice the depth
resolution, unaligned world frame with ``axisAlignment`` in ``<scene>.txt``, mesh, segments,
aggregation, 2D label zips); ``prepare`` exports them. SynthRooms frames with ``--speed 0.05
0.2`` are already keyframes (what every 20th frame of a 30 Hz scan is), so prepare keeps every
frame (``--every 1``); on real ScanNet the default ``--every 20`` applies.

    .venv/bin/python benchmarks/bench_paper_protocol.py [--parts scannet scenenn]

The SceneNN part writes generated rooms in SceneNN's layout, runs ``prepare scenenn`` and
scores the run trained in the ScanNet part (else the shipped segmenter) over SceneNN's 16
classes with ``online3d eval`` and ``online3d benchmark`` (the paper trains on ScanNet and
tests on SceneNN).

Needs ``runs/semseg_synth_sv``, the 2,000-step MkNet-SV (``online3d train
configs/semseg_synth_sv.json``, or ``online3d export --single-view`` of the segmenter shipped
until December 2026: ``git checkout f98e98e --
src/online3d/assets/semseg_synth_online_adapters``). Writes
``benchmarks/results/paper_protocol_e2e.json`` (the commands, their seconds and the tables'
figures) and prints each table.
"""

from __future__ import annotations

import argparse
import json
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

from online3d.eval.provenance import provenance
from online3d.fileio import atomic_write_json
from online3d.shipped import shipped_path

ROOT = Path(__file__).resolve().parents[1]
OL = str(Path(sys.executable).with_name("online3d"))


def run(cmd: list[str], log: list[dict]) -> str:
    """Run one command (printing it), record it and its seconds; stop on failure."""
    text = " ".join(shlex.quote(c) for c in cmd)
    print(f"$ {text}", flush=True)
    t0 = time.perf_counter()
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    log.append({"command": text, "seconds": round(time.perf_counter() - t0, 1),
                "rc": res.returncode})  # fmt: skip
    if res.returncode:
        print(res.stdout[-3000:], res.stderr[-3000:])
        raise SystemExit(f"failed ({res.returncode}): {text}")
    return res.stdout


def scannet_part(args: argparse.Namespace, work: Path, log: list[dict]) -> dict:
    """Raw ScanNet layout -> prepare -> short stage 2 -> Tables 1, 2, 3."""
    raw, prep, runs = work / "raw", work / "prepared", work / "runs"
    run([OL, "synth", "--layout", "scannet-raw", "--scenes", str(args.scenes), "--frames",
         str(args.frames), "--speed", "0.05", "0.2", "--seed", "11", "--out", str(raw),
         "--quiet"], log)  # fmt: skip
    run([OL, "prepare", "scannet", "--scans", str(raw), "--out", str(prep), "--every", "1",
         "--quiet"], log)  # fmt: skip
    # a short stage 2 (adapters only) on the prepared rooms, from the shipped single-view model
    cfg = json.loads((ROOT / "configs" / "semseg_synth_online_adapters.json").read_text())
    cfg["name"] = "semseg_prepared_online"
    cfg["data"].update(train_root=str(prep), val_root=str(prep))
    cfg["train"].update(steps=args.steps, checkpoint_every=10**6, log_every=5,
                        init_from=str(ROOT / "runs" / "semseg_synth_sv"))  # fmt: skip
    work.mkdir(parents=True, exist_ok=True)
    cfg_path = work / "semseg_prepared_online.json"
    cfg_path.write_text(json.dumps(cfg, indent=2))
    online = runs / "semseg_prepared_online"
    run([OL, "train", str(cfg_path), "--out", str(online), "--overwrite", "--quiet"], log)
    tables: dict[str, str] = {}
    # Table 1: semantics on the mesh vertices (and our voxel-level scoring beside it)
    tables["Table 1"] = run([OL, "eval", str(online), "--data", str(prep), "--protocol",
                             "paper", "--quiet"], log)  # fmt: skip
    table1 = json.loads((online / "metrics.json").read_text())
    # Table 2: room-level detection, every keyframe at 5k points, all boxes (shipped detector)
    det = work / "det_online"
    shutil.rmtree(det, ignore_errors=True)  # a copy: eval writes its metrics.json beside it
    shutil.copytree(shipped_path("detection"), det)
    tables["Table 2"] = run([OL, "eval", str(det), "--data", str(prep), "--protocol", "paper",
                             "--quiet"], log)  # fmt: skip
    table2 = json.loads((det / "metrics.json").read_text())
    # Table 3: the online benchmark (memories reset per sequence), two of its columns
    bench = work / "online_semseg"
    tables["Table 3"] = run([OL, "benchmark", "--task", "semseg", "--data", str(prep),
                             "--columns", "1 seq", "len 5", "--out", str(bench), "--quiet",
                             "--method", f"MkNet-SV:sv={ROOT / 'runs' / 'semseg_synth_sv'}",
                             "--method", f"MkNet-SV + adapters ({args.steps} steps here):"
                             f"online={online}"], log)  # fmt: skip
    table3 = json.loads(bench.with_suffix(".json").read_text())
    for name, text in tables.items():
        print(f"\n== {name}\n{text}")
    return {
        "scenes": args.scenes, "frames": args.frames, "steps": args.steps,
        "table1": {k: table1[k] for k in ("mesh", "scene") if k in table1},
        "table2": {k: table2[k] for k in ("scene", "mode", "num_points") if k in table2},
        "table3": table3.get("results", table3),
    }  # fmt: skip


def scenenn_part(args: argparse.Namespace, work: Path, log: list[dict]) -> dict:
    """SceneNN layout -> prepare scenenn -> the ScanNet-trained run of :func:`scannet_part`
    (or the shipped segmenter) scored over SceneNN's 16 classes (eval and benchmark)."""
    from online3d.data.synth.scenenn_raw import scenenn_intrinsics

    raw, prep = work / "scenenn_raw", work / "scenenn_prepared"
    w, h = 320, 240
    k = scenenn_intrinsics(w, h)
    run([OL, "synth", "--layout", "scenenn", "--scenes", "2", "--frames", str(args.frames),
         "--width", str(w), "--height", str(h), "--speed", "0.05", "0.2", "--seed", "12",
         "--out", str(raw), "--quiet"], log)  # fmt: skip
    run([OL, "prepare", "scenenn", "--scenes-dir", str(raw), "--out", str(prep), "--every",
         "1", "--intrinsics", *(f"{x:.6f}" for x in (k[0, 0], k[1, 1], k[0, 2], k[1, 2])),
         "--quiet"], log)  # fmt: skip
    online = work / "runs" / "semseg_prepared_online"
    if not (online / "model.safetensors").is_file():
        online = work / "semseg_shipped"
        shutil.rmtree(online, ignore_errors=True)
        shutil.copytree(shipped_path("semantic"), online)
    text = run([OL, "eval", str(online), "--data", str(prep), "--classes", "scenenn16",
                "--quiet"], log)  # fmt: skip
    metrics = json.loads((online / "metrics.json").read_text())
    bench = work / "online_semseg_scenenn"
    text3 = run([OL, "benchmark", "--task", "semseg", "--data", str(prep), "--classes",
                 "scenenn16", "--columns", "1 seq", "--out", str(bench), "--quiet",
                 "--method", f"MkNet-SV:sv={ROOT / 'runs' / 'semseg_synth_sv'}",
                 "--method", f"MkNet-SV + adapters:online={online}"], log)  # fmt: skip
    print(f"\n== SceneNN (16 classes)\n{text}\n{text3}")
    table = json.loads(bench.with_suffix(".json").read_text())
    return {"scenes": 2, "frames": args.frames, "run": str(online),
            "eval": metrics.get("scene_scenenn16"), "benchmark": table.get("results")}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", default=str(ROOT / "out" / "paper_protocol"))
    ap.add_argument("--scenes", type=int, default=3)
    ap.add_argument("--frames", type=int, default=80)
    ap.add_argument("--steps", type=int, default=30, help="stage-2 fine-tune steps")
    ap.add_argument("--parts", nargs="+", choices=("scannet", "scenenn"),
                    default=["scannet", "scenenn"])  # fmt: skip
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/paper_protocol_e2e.json"))
    args = ap.parse_args()
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    out = Path(args.out)
    result = json.loads(out.read_text()) if out.is_file() else {}  # the other part kept
    result["benchmark"] = "paper_protocol_e2e"
    for part in args.parts:
        log: list[dict] = []
        body = scannet_part(args, work, log) if part == "scannet" else scenenn_part(args, work, log)
        result[part] = {**body, "commands": log}
    runs = [str(p) for p in (work / "runs" / "semseg_prepared_online", work / "det_online")
            if p.is_dir()]  # fmt: skip
    result["provenance"] = provenance(runs, None, data_seeds={
        "generator": "synthrooms (scannet-raw seed 11, scenenn seed 12)"})  # fmt: skip
    atomic_write_json(out, result, indent=2)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
