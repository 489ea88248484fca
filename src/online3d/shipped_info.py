"""What the shipped models were trained on and how they scored: ``online3d models`` and the
demo's saved figures, from files inside the package (so an installed wheel has them too).

``online3d/assets/benchmarks.json`` holds, per task, the main benchmark table's rows in
short (name, kind, the SHA-256 of the row's weights, the metric per column) and its protocol
(data, scenes, points, keyframe cap). ``benchmarks/ship_results.py`` writes it from
``benchmarks/results/online_{semseg,detection,instance}.json``; a test keeps the two equal.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from online3d.shipped import SHIPPED, assets_dir

METRICS = {"semseg": ("mIoU", "mAcc"), "detection": ("mAP@0.25", "mAP@0.5"),
           "instance": ("AP@0.25", "AP@0.5")}  # fmt: skip
"""The two figures of each task's benchmark table (the paper's Table 3)."""

BENCHMARKS_NAME = "benchmarks.json"


def row_weights(method: dict[str, Any]) -> list[str]:
    """The SHA-256 of every weights file a benchmark row (an entry of a table's ``methods``)
    was measured with, sorted."""
    return sorted({h for r in method["provenance"]["runs"].values() for h in r["weights"].values()})


def summarize(tables: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """The packaged summary of the main benchmark tables (``{task: table JSON}``)."""
    out: dict[str, Any] = {"schema_version": 1, "tasks": {}}
    for task, d in tables.items():
        rows = []
        for m in d["methods"]:
            hashes = row_weights(m)
            res = d["results"][m["name"]]
            rows.append({
                "name": m["name"], "kind": m["kind"], "weights": hashes,
                "commit": m["provenance"]["git"]["commit"],
                **{k: [res[c][k] for c in d["columns"]] for k in METRICS[task]},
            })  # fmt: skip
        out["tasks"][task] = {
            "data": d["data"], "scenes": len(d["scenes"]), "columns": d["columns"],
            "num_points": d["num_points"], "max_keyframes": d.get("max_keyframes"),
            "rows": rows,
        }  # fmt: skip
    return out


def load_summary(path: Path | None = None) -> dict[str, Any] | None:
    """The packaged summary (None when the package has none)."""
    p = path or assets_dir() / BENCHMARKS_NAME
    return json.loads(p.read_text()) if p.is_file() else None


def _digest(path: Path) -> str:
    import hashlib

    return hashlib.sha256(path.read_bytes()).hexdigest()


def saved_benchmark(
    checkpoint: str | Path | None, task: str, summary: dict[str, Any] | None = None
) -> dict[str, Any] | None:
    """The saved benchmark means of the run ``checkpoint`` and of its table's single-view row:
    ``{"scenes", "columns", "metric", "online": (name, mean), "single-view": (name, mean)}``,
    or None when no saved row has these weights.

    A row matches by the SHA-256 of its weights, so a retrained checkpoint never borrows the
    figures of another one.
    """
    from online3d.train.checkpoint import WEIGHTS_NAME, resolve_run

    summary = load_summary() if summary is None else summary
    if checkpoint is None or summary is None or task not in summary["tasks"]:
        return None
    try:
        weights = resolve_run(checkpoint) / WEIGHTS_NAME
    except ValueError:
        return None
    digest = _digest(weights)
    t = summary["tasks"][task]
    metric = METRICS[task][0]
    online = next((r for r in t["rows"] if r["kind"] == "online" and digest in r["weights"]), None)
    sv = next((r for r in t["rows"] if r["kind"] == "sv"), None)
    if online is None or sv is None:
        return None
    return {"scenes": t["scenes"], "columns": t["columns"], "metric": metric,
            "online": (online["name"], float(np.mean(online[metric]))),
            "single-view": (sv["name"], float(np.mean(sv[metric])))}  # fmt: skip


def print_models() -> int:
    """``online3d models``: every shipped model, what it was trained on, and its saved
    benchmark row beside its single-view model's (mean over the table's columns)."""
    from online3d.train.checkpoint import load_config

    summary = load_summary()
    for m in SHIPPED:
        path = assets_dir() / m.asset
        cfg = load_config(path)
        tc, dc = cfg.train, cfg.data
        print(f"{m.name}: {m.summary}")
        print(f"  folder {path}")
        print(f"  single-view model: {m.single_view} (load with single_view=True)")
        print(f"  trained on {dc.train_root} (generated SynthRooms scenes, not real scans), "
              f"stage {tc.stage}, {tc.steps} steps, config {cfg.name}")  # fmt: skip
        saved = saved_benchmark(path, m.task, summary)
        if saved is None:
            print("  saved benchmark: none for these weights")
            continue
        t = summary["tasks"][m.task] if summary else {}
        cols = ", ".join(saved["columns"])
        on, sv = saved["online"], saved["single-view"]
        print(f"  saved benchmark ({t.get('data')}, {saved['scenes']} scenes, mean of {cols}): "
              f"{saved['metric']} {100 * on[1]:.1f} online, {100 * sv[1]:.1f} {sv[0]}")  # fmt: skip
    print("The models are trained on generated rooms only: on real data expect labels of the "
          "wrong class; train on ScanNet for real use (docs/REPRODUCE.md).")  # fmt: skip
    return 0
